//! `generate --fill-holes push-pull` (docs/FORMAT.md, "Filled holes"): the same views, masks,
//! coverage and poses as without it, the seen pixels unchanged and the holes filled from them;
//! the config and `inspect` say so, `verify` accepts the bank, and the bytes do not depend on
//! the thread count.
#![allow(clippy::unwrap_used, clippy::expect_used)]
mod common;

use common::{
    Shard, assert_same_bank, assert_verifies, fixtures, generate_ok, shard_names, viewbank,
};
use std::path::Path;

fn bank(out: &Path, extra: &[&str]) {
    let mut args = vec!["--views", "3", "--resize", "64x48", "-q"];
    args.extend_from_slice(extra);
    generate_ok(&fixtures(), out, &args);
}

#[test]
fn holes_are_filled_from_the_seen_pixels_and_the_masks_still_mark_them() {
    let tmp = tempfile::tempdir().unwrap();
    let (black, filled) = (tmp.path().join("black"), tmp.path().join("filled"));
    bank(&black, &[]);
    bank(&filled, &["--fill-holes", "push-pull"]);
    assert_verifies(&filled);
    let names = shard_names(&black);
    assert_eq!(names, shard_names(&filled));
    let (mut holes, mut lit) = (0usize, 0usize);
    for name in &names {
        let (a, b) = (
            Shard::open(&black.join(name)),
            Shard::open(&filled.join(name)),
        );
        for t in [
            "masks",
            "coverage",
            "cam_k_from_robot",
            "cam_k_from_cam",
            "source_image",
        ] {
            assert!(a.raw(t) == b.raw(t), "{name}: {t} differs");
        }
        let (va, vb, m) = (a.raw("views"), b.raw("views"), a.raw("masks"));
        for (p, &mv) in m.iter().enumerate() {
            let (pa, pb) = (&va[3 * p..3 * p + 3], &vb[3 * p..3 * p + 3]);
            if mv != 0 {
                assert_eq!(pa, pb, "{name}: a seen pixel changed");
            } else {
                assert_eq!(pa, [0, 0, 0]);
                holes += 1;
                lit += usize::from(pb != [0, 0, 0]);
            }
        }
    }
    assert!(holes > 100, "the fixture's views have holes ({holes})");
    // The tabletop is never black, so every filled hole has a colour.
    assert_eq!(lit, holes, "{lit} of {holes} holes filled");
    let index = common::read_index(&filled);
    assert_eq!(index["config"]["fill_holes"], "push-pull");
    assert!(
        common::read_index(&black)["config"]
            .get("fill_holes")
            .is_none()
    );
    let inspect = viewbank(["inspect", filled.to_str().unwrap()]);
    inspect.expect_code(0);
    assert!(
        inspect.stdout.contains("holes         filled (push-pull"),
        "{}",
        inspect.stdout
    );
    // Threads do not change a byte.
    let one = tmp.path().join("one");
    bank(&one, &["--fill-holes", "push-pull", "--threads", "1"]);
    assert_same_bank(&filled, &one);
}

//! `viewbank replace-views` (docs/FORMAT.md, "Replaced views"): a copy of a bank whose views
//! are given images — resized as `--resize` resizes source images when larger — with masks all
//! 1, coverage 1.0, every other tensor byte-identical, the config recording the files'
//! digest; `verify` accepts it; refusals are one line with nothing written.
#![allow(clippy::unwrap_used, clippy::expect_used)]
mod common;

use common::{Shard, assert_verifies, fixtures, generate_ok, read_manifest, shard_names, viewbank};
use std::path::{Path, PathBuf};

const VIEWS: usize = 2;

/// A 64×48 bank of the fixtures with 2 views, `FROM` for it (view 0: the frame's own 96×72
/// image, so it is resized; view 1: a 64×48 image of one colour per frame, stored as is), and
/// the frame ids in bank order.
fn setup(tmp: &Path) -> (PathBuf, PathBuf, Vec<String>) {
    let bank = tmp.join("bank");
    generate_ok(
        &fixtures(),
        &bank,
        &["--views", "2", "--resize", "64x48", "-q"],
    );
    let from = tmp.join("from");
    let images: std::collections::HashMap<String, String> = read_manifest(&fixtures())
        .into_iter()
        .map(|f| {
            (
                f["id"].as_str().unwrap().to_string(),
                f["image"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    let mut ids = Vec::new();
    for name in shard_names(&bank) {
        ids.extend(Shard::open(&bank.join(name)).frame_ids());
    }
    for (i, id) in ids.iter().enumerate() {
        let dir = from.join(id);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::copy(fixtures().join(&images[id]), dir.join("view-0.png")).unwrap();
        let c = [40 + 30 * i as u8, 200 - 20 * i as u8, 7];
        image::RgbImage::from_pixel(64, 48, image::Rgb(c))
            .save(dir.join("view-1.png"))
            .unwrap();
    }
    (bank, from, ids)
}

fn replace(bank: &Path, from: &Path, out: &Path) -> common::Run {
    viewbank([
        "replace-views",
        bank.to_str().unwrap(),
        "--from",
        from.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--json",
    ])
}

#[test]
fn the_views_are_the_given_images_and_everything_else_is_kept() {
    let tmp = tempfile::tempdir().unwrap();
    let (bank, from, ids) = setup(tmp.path());
    let before = common::bank_bytes(&bank);
    let out = tmp.path().join("replaced");
    let run = replace(&bank, &from, &out);
    run.expect_code(0);
    let summary = run.json();
    assert_eq!(summary["frames"], ids.len());
    assert_eq!(summary["views"], ids.len() * VIEWS);
    assert_eq!(
        summary["resized"],
        ids.len(),
        "view 0 of every frame is 96x72"
    );
    assert_verifies(&out);
    assert_eq!(common::bank_bytes(&bank), before, "the source bank changed");
    let mut i = 0;
    for name in shard_names(&bank) {
        let (a, b) = (
            Shard::open(&bank.join(&name)),
            Shard::open(&out.join(&name)),
        );
        for t in a
            .header
            .order
            .iter()
            .filter(|t| !matches!(t.as_str(), "views" | "masks" | "coverage"))
        {
            assert!(a.raw(t) == b.raw(t), "{name}: {t} differs");
        }
        assert!(b.raw("masks").iter().all(|&m| m == 1));
        assert!(b.f32s("coverage").iter().all(|&c| c == 1.0));
        let px = 64 * 48 * 3;
        for f in 0..b.frame_ids().len() {
            let views = b.frame_raw("views", f);
            // Resized by the same filter as the source image, from the same file.
            assert!(
                views[..px] == *b.frame_raw("source_image", f),
                "{name} frame {f}: view 0 is not the resized image"
            );
            let c = [40 + 30 * i as u8, 200 - 20 * i as u8, 7];
            assert!(
                views[px..].chunks(3).all(|p| p == c),
                "{name} frame {f}: view 1"
            );
            i += 1;
        }
    }
    assert_eq!(i, ids.len());
    let config = &common::read_index(&out)["config"];
    let digest = config["replaced_views"]["blake3"].as_str().unwrap();
    assert_eq!(digest.len(), 64);
    // The config differs from the source's only by replaced_views.
    let mut source_config = common::read_index(&bank)["config"].clone();
    source_config["replaced_views"] = config["replaced_views"].clone();
    assert_eq!(&source_config, config);
    let inspect = viewbank(["inspect", out.to_str().unwrap()]);
    inspect.expect_code(0);
    assert!(
        inspect
            .stdout
            .contains("views         replaced by images rendered elsewhere")
    );
    // Deterministic: a second copy is byte-identical; another image changes the digest.
    let again = tmp.path().join("again");
    replace(&bank, &from, &again).expect_code(0);
    assert_eq!(common::bank_bytes(&out), common::bank_bytes(&again));
    image::RgbImage::from_pixel(64, 48, image::Rgb([1, 2, 3]))
        .save(from.join(&ids[0]).join("view-1.png"))
        .unwrap();
    let changed = tmp.path().join("changed");
    replace(&bank, &from, &changed).expect_code(0);
    let other = common::read_index(&changed)["config"]["replaced_views"]["blake3"].clone();
    assert_ne!(other.as_str().unwrap(), digest);
}

/// Exit `code`, one stderr line containing every one of `words`, and neither `out` nor any
/// temporary directory next to it.
fn assert_refused(run: &common::Run, code: i32, words: &[&str], out: &Path) {
    run.expect_code(code);
    let lines = run.stderr_lines();
    assert_eq!(lines.len(), 1, "{lines:?}");
    for w in words {
        assert!(lines[0].contains(w), "{w:?} not in {}", lines[0]);
    }
    let parent = out.parent().unwrap();
    let leftovers: Vec<String> = common::file_names(parent)
        .into_iter()
        .filter(|n| n.contains("replace-views"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    assert!(!out.exists() || common::file_names(out).is_empty());
}

#[test]
fn bad_replacements_are_refused_in_one_line_with_nothing_written() {
    let tmp = tempfile::tempdir().unwrap();
    let (bank, from, ids) = setup(tmp.path());
    let out = tmp.path().join("out");
    // A missing image names the frame and the file.
    let missing = from.join(&ids[2]).join("view-1.png");
    let kept = std::fs::read(&missing).unwrap();
    std::fs::remove_file(&missing).unwrap();
    let run = replace(&bank, &from, &out);
    assert_refused(
        &run,
        1,
        &[&format!("frame {}", ids[2]), "view 1", "view-1.png"],
        &out,
    );
    std::fs::write(&missing, kept).unwrap();
    // Smaller than the bank, or another aspect ratio.
    for (w, h) in [(32, 24), (100, 48)] {
        let p = from.join(&ids[1]).join("view-0.png");
        image::RgbImage::new(w, h).save(&p).unwrap();
        let run = replace(&bank, &from, &out);
        assert_refused(
            &run,
            1,
            &[&format!("frame {}", ids[1]), &format!("{w}x{h}"), "64x48"],
            &out,
        );
    }
    std::fs::copy(
        fixtures().join("rgb/ep0_001.png"),
        from.join(&ids[1]).join("view-0.png"),
    )
    .unwrap();
    // Not an image.
    std::fs::write(from.join(&ids[3]).join("view-0.png"), b"not a png").unwrap();
    let run = replace(&bank, &from, &out);
    assert_refused(&run, 1, &[&format!("frame {}", ids[3])], &out);
    std::fs::copy(
        fixtures().join("rgb/ep0_001.png"),
        from.join(&ids[3]).join("view-0.png"),
    )
    .unwrap();
    // --out holding something is a usage error.
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("keep.txt"), b"mine").unwrap();
    let run = replace(&bank, &from, &out);
    run.expect_code(2);
    assert_eq!(std::fs::read(out.join("keep.txt")).unwrap(), b"mine");
    std::fs::remove_dir_all(&out).unwrap();
    // A replaced bank is not replaced again (its poses came from the bank it was made from).
    replace(&bank, &from, &out).expect_code(0);
    let twice = tmp.path().join("twice");
    let run = replace(&out, &from, &twice);
    assert_refused(&run, 1, &["already replaced"], &twice);
}

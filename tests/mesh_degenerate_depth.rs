//! Issue #22, bad input: degenerate depth (all invalid, a single valid pixel, NaN runs, a
//! depth map of 1×1 through a model) gives mesh views with zero or low coverage that the
//! coverage filter handles as before (the frame is recorded as failed, exit 3) — never a
//! panic, never a hang — with both renderers.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;

/// Replaces frame ep1/000's `.npy` depth (72×96, metres) with `depth`.
fn set_depth(ds: &std::path::Path, depth: &[f32]) {
    let bytes = viewbank::npy::write_f32_2d(FIXTURE_H, FIXTURE_W, depth);
    std::fs::write(ds.join("depth/ep1_000.npy"), bytes).unwrap();
}

#[test]
fn degenerate_depth_fails_the_frame_cleanly_with_either_renderer() {
    let n = FIXTURE_W * FIXTURE_H;
    let one_pixel: Vec<f32> = (0..n).map(|i| if i == n / 2 { 1.0 } else { 0.0 }).collect();
    let nan_runs: Vec<f32> = (0..n)
        .map(|i| if (i / 7) % 2 == 0 { f32::NAN } else { 1.0 })
        .collect();
    let huge: Vec<f32> = (0..n)
        .map(|i| if i % 3 == 0 { 1e30 } else { 0.9 })
        .collect();
    // (case, depth, the failure it must give; None: the frame may pass or fail on coverage).
    let cases: [(&str, Vec<f32>, Option<&str>); 4] = [
        ("all invalid", vec![0.0; n], Some("no geometry")),
        ("one valid pixel", one_pixel, Some("coverage")),
        ("NaN runs", nan_runs, None),
        ("huge values", huge, None),
    ];
    for (what, depth, reason) in cases {
        for render in ["mesh", "points"] {
            let dir = tempfile::tempdir().unwrap();
            let ds = copy_fixtures(dir.path());
            set_depth(&ds, &depth);
            let bank = dir.path().join("bank");
            let run = generate(&ds, &bank, &["--render", render, "--json", "--quiet"]);
            let failed = run.json()["failed"].clone();
            match reason {
                Some(reason) => {
                    run.expect_code(3);
                    assert_eq!(failed[0]["id"], "ep1/000", "{what}/{render}: {failed}");
                    assert_eq!(failed[0]["reason"], reason, "{what}/{render}: {failed}");
                }
                None => {
                    assert!(
                        run.code == 0 || run.code == 3,
                        "{what}/{render}: {}",
                        run.stderr
                    );
                    let others = failed
                        .as_array()
                        .unwrap()
                        .iter()
                        .any(|f| f["id"] != "ep1/000");
                    assert!(!others, "{what}/{render}: {failed}");
                    if run.code == 3 {
                        assert_eq!(failed[0]["reason"], "coverage", "{what}/{render}");
                    }
                }
            }
            assert_verifies(&bank);
        }
    }
}

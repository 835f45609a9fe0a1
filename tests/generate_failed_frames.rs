//! Frames that fail (coverage, no geometry): recorded and skipped with exit 3, or `--fail-fast`
//! (exit 1, no shard).
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use serde_json::{Value, json};
use std::ffi::OsStr;
use std::path::Path;

#[test]
fn coverage_failures_exit_3_and_are_recorded() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    let run = generate(
        &fixtures(),
        &bank,
        &["--min-coverage", "0.99", "--max-attempts", "10", "--json"],
    );
    run.expect_code(3);
    assert_no_temp_files(&bank);
    let s = run.json();
    assert_eq!(s["status"], "some_failed");
    assert_eq!(s["frames_failed"], 6);
    assert_eq!(s["frames_written"], 0);
    let ids: Vec<&str> = [
        "ep0/000", "ep0/001", "ep0/002", "ep1/000", "ep1/001", "ep1/002",
    ]
    .into();
    let expected: Vec<Value> = ids
        .iter()
        .enumerate()
        .map(|(i, id)| json!({"id": id, "frame_index": i, "reason": "coverage"}))
        .collect();
    assert_eq!(s["failed"], Value::Array(expected.clone()));
    let index = read_index(&bank);
    assert_eq!(index["failed"], Value::Array(expected));
    assert_eq!(index["frames_written"], 0);
    assert_eq!(index["coverage"], Value::Null);
    // Each failure is reported on stderr, and the run went on to the summary.
    for id in ids {
        assert!(
            run.stderr.contains(&format!("frame {id} failed: coverage")),
            "{}",
            run.stderr
        );
    }
    assert!(run.stderr_lines().last().unwrap().contains("6 failed"));
    assert_verifies(&bank);
    let text = viewbank([OsStr::new("inspect"), bank.as_os_str()]);
    assert!(text.stdout.contains("failures      6"));
    assert!(text.stdout.contains("  ep1/002 (frame 5): coverage"));
}

/// Keeps only the left third of a 16-bit depth PNG valid (zero elsewhere).
fn keep_left_third(path: &Path) {
    let depth = read_depth_png(path);
    let (w, h) = depth.dimensions();
    write_depth_png(path, w, h, |x, y| {
        if x < w / 3 {
            depth.get_pixel(x, y)[0]
        } else {
            0
        }
    });
}

#[test]
fn a_frame_short_of_coverage_is_skipped_and_the_run_goes_on() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_fixtures(tmp.path());
    keep_left_third(&ds.join("depth/ep0_001.png"));
    let bank = tmp.path().join("bank");
    let run = generate(&ds, &bank, &["--json"]);
    run.expect_code(3);
    assert_no_temp_files(&bank);
    let failed = json!([{"id": "ep0/001", "frame_index": 1, "reason": "coverage"}]);
    assert_eq!(run.json()["failed"], failed);
    let index = read_index(&bank);
    assert_eq!(index["failed"], failed);
    assert_eq!(index["frames_written"], 5);
    assert_eq!(index["shards"][0]["frames"], 5);
    let shard = Shard::of(&bank, 0);
    assert_eq!(shard.i64s("frame_index"), vec![0, 2, 3, 4, 5]);
    assert_eq!(
        shard.frame_ids(),
        vec!["ep0/000", "ep0/002", "ep1/000", "ep1/001", "ep1/002"]
    );
    assert_eq!(shard.meta_json("episodes").as_array().unwrap().len(), 5);
    assert_eq!(shard.shape("actions")[0], 5);
    assert_eq!(shard.shape("views"), vec![5, 10, 72, 96, 3]);
    assert_verifies(&bank);
    // ep0/000's views went to disk before ep0/001 failed; the shard was then rewritten with
    // five frames. Every frame holds what a run without the failure gives it.
    let clean = tmp.path().join("clean");
    generate_ok(&fixtures(), &clean, &["--quiet"]);
    let clean = Shard::of(&clean, 0);
    for name in [
        "views",
        "masks",
        "source_image",
        "coverage",
        "cam_k_from_cam",
    ] {
        for (i, j) in [(0, 0), (1, 2), (4, 5)] {
            assert!(
                shard.frame_raw(name, i) == clean.frame_raw(name, j),
                "{name} of frame {j} differs"
            );
        }
    }
}

#[test]
fn fail_fast_aborts_with_exit_1_and_writes_no_shard() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    let run = generate(
        &fixtures(),
        &bank,
        &[
            "--min-coverage",
            "0.99",
            "--max-attempts",
            "10",
            "--fail-fast",
            "--quiet",
        ],
    );
    run.expect_code(1);
    let lines = run.stderr_lines();
    assert_eq!(lines.len(), 1, "{lines:?}");
    assert!(
        lines[0].contains("--fail-fast") && lines[0].contains("coverage"),
        "{}",
        lines[0]
    );
    assert!(
        lines[0].contains("ep0/000"),
        "the first failed frame is named: {}",
        lines[0]
    );
    assert_eq!(shard_names(&bank), Vec::<String>::new());
    assert!(!bank.join("index.json").exists());
    assert_no_temp_files(&bank);

    // A failure in a later shard keeps the shards made before it, and no later ones.
    let tmp2 = tempfile::tempdir().unwrap();
    let ds = copy_fixtures(tmp2.path());
    keep_left_third(&ds.join("depth/ep1_001.png"));
    let bank = tmp2.path().join("bank");
    let run = generate(
        &ds,
        &bank,
        &["--fail-fast", "--frames-per-shard", "2", "--quiet"],
    );
    run.expect_code(1);
    assert!(run.stderr.contains("ep1/001"), "{}", run.stderr);
    for name in shard_names(&bank) {
        assert_ne!(
            name, "shard-00002.safetensors",
            "shard of the failed frame was written"
        );
    }
    assert_no_temp_files(&bank);
    // Without --fail-fast the same input finishes with exit 3.
    generate(&ds, &bank, &["--frames-per-shard", "2", "--quiet"]).expect_code(3);
    assert_eq!(shard_names(&bank).len(), 3);
    assert_verifies(&bank);
}

#[test]
fn a_frame_without_valid_depth_fails_with_no_geometry() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_fixtures(tmp.path());
    // 16-bit PNG of zeros for ep0/001; .npy of NaN, ±inf, negatives and zeros for ep1/000.
    write_depth_png(&ds.join("depth/ep0_001.png"), 96, 72, |_, _| 0);
    let bad = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -1.0, 0.0, -0.0];
    let data: Vec<f32> = (0..96 * 72).map(|i| bad[i % bad.len()]).collect();
    std::fs::write(
        ds.join("depth/ep1_000.npy"),
        viewbank::npy::write_f32_2d(72, 96, &data),
    )
    .unwrap();
    let bank = tmp.path().join("bank");
    let run = generate(&ds, &bank, &["--json"]);
    run.expect_code(3);
    assert_no_temp_files(&bank);
    let failed = json!([
        {"id": "ep0/001", "frame_index": 1, "reason": "no geometry"},
        {"id": "ep1/000", "frame_index": 3, "reason": "no geometry"},
    ]);
    assert_eq!(run.json()["failed"], failed);
    assert_eq!(read_index(&bank)["failed"], failed);
    assert_eq!(read_index(&bank)["frames_written"], 4);
    assert!(
        run.stderr.contains("frame ep0/001 failed: no geometry"),
        "{}",
        run.stderr
    );
    assert_eq!(Shard::of(&bank, 0).i64s("frame_index"), vec![0, 2, 4, 5]);
    assert_verifies(&bank);
    let text = viewbank([OsStr::new("inspect"), bank.as_os_str()]);
    assert!(
        text.stdout.contains("  ep1/000 (frame 3): no geometry"),
        "{}",
        text.stdout
    );
}

//! Issue #23 items 12 and 13: arguments are checked before any work (`preview`), sizes are
//! named one way everywhere (W×H, and a `.npy`'s shape as (H, W)), and `verify` reports an
//! unreadable shard once instead of adding the problems that follow from it.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use std::ffi::OsStr;
use std::path::Path;

/// A small bank of the tabletop fixture (2 frames a shard, 2 views).
fn bank(dir: &Path) -> std::path::PathBuf {
    let bank = dir.join("bank");
    generate_ok(
        &fixtures(),
        &bank,
        &["--frames-per-shard", "2", "--views", "2", "--quiet"],
    );
    bank
}

fn preview(bank: &Path, out: &Path, extra: &[&str]) -> Run {
    let mut args: Vec<&OsStr> = vec![
        OsStr::new("preview"),
        bank.as_os_str(),
        OsStr::new("--out"),
        out.as_os_str(),
    ];
    args.extend(extra.iter().map(OsStr::new));
    viewbank(args)
}

/// Exit 2, one stderr line holding every needle.
fn usage_error(run: &Run, needles: &[&str]) {
    run.expect_code(2);
    let lines = run.stderr_lines();
    assert_eq!(lines.len(), 1, "{}", run.stderr);
    for n in needles {
        assert!(lines[0].contains(n), "`{n}` missing from: {}", lines[0]);
    }
}

#[test]
fn preview_checks_its_arguments_before_rendering() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = bank(tmp.path());
    // --frames 0 rendered one frame before.
    let sheet = tmp.path().join("sheet.png");
    usage_error(
        &preview(&bank, &sheet, &["--frames", "0"]),
        &["--frames", "at least 1"],
    );
    assert!(!sheet.exists());
    // An existing directory, and a path ending in `/`: "Not a directory" after rendering before.
    let dir = tmp.path().join("sheets");
    std::fs::create_dir(&dir).unwrap();
    usage_error(&preview(&bank, &dir, &[]), &["--out", "is a directory"]);
    assert!(file_names(&dir).is_empty(), "{:?}", file_names(&dir));
    let slash = tmp.path().join("new/");
    usage_error(&preview(&bank, &slash, &[]), &["--out", "is a directory"]);
    assert!(!tmp.path().join("new").exists());
    // A directory that does not exist.
    let nowhere = tmp.path().join("nowhere/sheet.png");
    usage_error(&preview(&bank, &nowhere, &[]), &["--out", "does not exist"]);
    // And a good one still works.
    preview(&bank, &sheet, &["--quiet"]).expect_code(0);
    assert!(sheet.is_file());
}

/// A `.npy` of float32 zeros of `shape` (rows, cols).
fn npy(rows: usize, cols: usize) -> Vec<u8> {
    viewbank::npy::write_f32_2d(rows, cols, &vec![0.0; rows * cols])
}

#[test]
fn a_depth_npy_of_transposed_shape_is_named_as_h_w_against_the_cameras_w_x_h() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_fixtures(tmp.path());
    // The camera is 96x72 (W×H): its depth .npy must have shape (72, 96); (96, 72) is wrong.
    std::fs::write(ds.join("depth/ep1_000.npy"), npy(96, 72)).unwrap();
    let out = tmp.path().join("bank");
    let run = generate(&ds, &out, &["--quiet"]);
    run.expect_code(1);
    let lines = run.stderr_lines();
    assert_eq!(lines.len(), 1, "{}", run.stderr);
    for needle in [
        "shape (96, 72)",
        "72x96 (WxH)",
        "its camera's 96x72",
        "(H, W)",
        "(72, 96)",
        "depth/ep1_000.npy",
    ] {
        assert!(
            lines[0].contains(needle),
            "`{needle}` missing: {}",
            lines[0]
        );
    }
    assert!(shard_names(&out).is_empty());
}

#[test]
fn verify_reports_an_unreadable_shard_once_without_its_consequences() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = bank(tmp.path());
    // Shard 1 cut to its first 1000 bytes: unreadable.
    let shard = bank.join("shard-00001.safetensors");
    let bytes = std::fs::read(&shard).unwrap();
    std::fs::write(&shard, &bytes[..1000]).unwrap();
    let run = viewbank([OsStr::new("verify"), bank.as_os_str(), OsStr::new("--json")]);
    run.expect_code(1);
    let problems: Vec<String> = run.json()["problems"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p.as_str().unwrap().to_string())
        .collect();
    assert!(
        problems
            .iter()
            .all(|p| p.starts_with("shard-00001.safetensors: ")),
        "only the unreadable shard is reported: {problems:#?}"
    );
    assert!(
        problems.iter().any(
            |p| p.contains("not valid safetensors") && p.contains("its frames are not checked")
        ),
        "{problems:#?}"
    );
    // A frame really missing elsewhere is still found.
    let index_path = bank.join("index.json");
    let mut index: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&index_path).unwrap()).unwrap();
    index["shards"].as_array_mut().unwrap().remove(2);
    std::fs::write(&index_path, index.to_string()).unwrap();
    let run = viewbank([OsStr::new("verify"), bank.as_os_str(), OsStr::new("--json")]);
    let problems = run.json()["problems"].to_string();
    assert!(
        problems.contains("manifest frame 4 is neither written nor recorded as failed"),
        "{problems}"
    );
}

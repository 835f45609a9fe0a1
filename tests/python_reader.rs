//! A bank is readable with the Python `safetensors` package (numpy): `tests/python/read_shard.py`
//! (whose first part is the snippet of docs/FORMAT.md) loads shard-00000 with
//! `safetensors.numpy.load_file`, reads `__metadata__` with `safe_open(..., "np").metadata()`,
//! and checks names, dtypes (uint8, bool, float32, float64, int64), shapes and a few invariants;
//! this test checks its summary against the fixtures.
//!
//! Needs the project's Python environment: `bash scripts/setup-venv.sh` (the test fails, with
//! that hint, when `.venv/bin/python` is missing).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn python() -> PathBuf {
    let py = root().join(".venv/bin/python");
    assert!(
        py.is_file(),
        "{} is missing: run `bash scripts/setup-venv.sh` to create the project's Python \
         environment (numpy, safetensors)",
        py.display()
    );
    py
}

/// Runs the reader in `dir` (which holds `bank/`) and returns its JSON summary.
fn read_with_python(dir: &Path) -> Value {
    let out = Command::new(python())
        .arg(root().join("tests/python/read_shard.py"))
        .current_dir(dir)
        .output()
        .expect("running python");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "read_shard.py failed ({}):\n{stdout}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_str(stdout.lines().last().unwrap_or_default())
        .unwrap_or_else(|e| panic!("bad summary ({e}):\n{stdout}"))
}

#[test]
fn python_safetensors_reads_a_shard() {
    let tmp = tempfile::tempdir().unwrap();
    generate_ok(&fixtures(), &tmp.path().join("bank"), &["--quiet"]);
    let summary = read_with_python(tmp.path());
    let (f, k, h, w) = (6, 10, 72, 96);
    assert_eq!(
        summary["tensors"],
        json!({
            "action_valid": ["bool", [f, 8]],
            "actions": ["float32", [f, 8, 8]],
            "cam_from_robot": ["float64", [f, 4, 4]],
            "cam_k_from_cam": ["float64", [f, k, 4, 4]],
            "cam_k_from_robot": ["float64", [f, k, 4, 4]],
            "coverage": ["float32", [f, k]],
            "frame_index": ["int64", [f]],
            "intrinsics": ["float64", [f, 3, 3]],
            "masks": ["bool", [f, k, h, w]],
            "source_image": ["uint8", [f, h, w, 3]],
            "state": ["float32", [f, 8]],
            "views": ["uint8", [f, k, h, w, 3]],
        })
    );
    assert_eq!(
        summary["frame_ids"],
        json!([
            "ep0/000", "ep0/001", "ep0/002", "ep1/000", "ep1/001", "ep1/002"
        ])
    );
    assert_eq!(summary["frame_index"], json!([0, 1, 2, 3, 4, 5]));
    assert_eq!(
        summary["config"],
        read_index(&tmp.path().join("bank"))["config"]
    );
    for key in ["format", "frame_ids", "episodes", "instructions", "config"] {
        assert!(
            summary["metadata_keys"]
                .as_array()
                .unwrap()
                .contains(&json!(key)),
            "metadata lacks {key}: {}",
            summary["metadata_keys"]
        );
    }
}

#[test]
fn python_reads_a_resized_shard_with_failures() {
    // Resized, 3 views, 4 frames a shard, and frame ep0/001 without geometry.
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_fixtures(tmp.path());
    write_depth_png(&ds.join("depth/ep0_001.png"), 96, 72, |_, _| 0);
    let run = generate(
        &ds,
        &tmp.path().join("bank"),
        &[
            "-q",
            "--resize",
            "48x36",
            "--views",
            "3",
            "--frames-per-shard",
            "4",
        ],
    );
    run.expect_code(3);
    let summary = read_with_python(tmp.path());
    assert_eq!(
        summary["tensors"]["views"],
        json!(["uint8", [3, 3, 36, 48, 3]])
    );
    assert_eq!(summary["tensors"]["masks"], json!(["bool", [3, 3, 36, 48]]));
    assert_eq!(
        summary["frame_ids"],
        json!(["ep0/000", "ep0/002", "ep1/000"])
    );
    assert_eq!(summary["frame_index"], json!([0, 2, 3]));
    assert_eq!(summary["config"]["resize"], json!([48, 36]));
}

#[test]
fn the_reader_starts_with_the_snippet_of_format_md() {
    let doc = std::fs::read_to_string(root().join("docs/FORMAT.md")).unwrap();
    let reader = std::fs::read_to_string(root().join("tests/python/read_shard.py")).unwrap();
    let block = |text: &str, begin: &str, end: &str| -> String {
        let (_, rest) = text
            .split_once(begin)
            .unwrap_or_else(|| panic!("no {begin:?}"));
        let (body, _) = rest.split_once(end).unwrap_or_else(|| panic!("no {end:?}"));
        body.trim_start_matches('\n').to_owned()
    };
    let in_doc = block(&doc, "```python\n", "```");
    let in_reader = block(
        &reader,
        "# --- snippet of docs/FORMAT.md ---\n",
        "# --- end of snippet ---",
    );
    assert_eq!(
        in_doc, in_reader,
        "docs/FORMAT.md's Python snippet and tests/python/read_shard.py differ; keep them equal"
    );
}

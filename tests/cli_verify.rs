//! `viewbank verify` re-checks every invariant of the format: each test breaks one in a bank of
//! the fixtures (re-hashing the shard into index.json where the test is about something other
//! than the sha256) and expects exit code 1 with that problem named.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use serde_json::Value;
use std::ffi::OsStr;
use std::path::{Path, PathBuf};

const SHARD0: &str = "shard-00000.safetensors";

fn make_bank(dir: &Path) -> PathBuf {
    let bank = dir.join("bank");
    generate_ok(&fixtures(), &bank, &["--quiet"]);
    bank
}

/// Byte range of tensor `name` in shard-00000's file.
fn tensor_range(bank: &Path, name: &str) -> std::ops::Range<usize> {
    let shard = Shard::of(bank, 0);
    let (a, b) = shard.header.tensors[name].data_offsets;
    let start = shard.header.data_start as usize;
    start + a..start + b
}

/// Edits shard-00000's bytes in place.
fn patch(bank: &Path, edit: impl FnOnce(&mut Vec<u8>)) {
    let path = bank.join(SHARD0);
    let mut bytes = std::fs::read(&path).unwrap();
    edit(&mut bytes);
    std::fs::write(&path, bytes).unwrap();
}

/// Writes the shard's current size and BLAKE3 into index.json.
fn rehash(bank: &Path) {
    let mut index = read_index(bank);
    let path = bank.join(SHARD0);
    index["shards"][0]["blake3"] = viewbank::bank::index::file_blake3(&path).unwrap().into();
    index["shards"][0]["bytes"] = std::fs::metadata(&path).unwrap().len().into();
    write_index(bank, &index);
}

fn write_index(bank: &Path, index: &Value) {
    std::fs::write(
        bank.join("index.json"),
        serde_json::to_string_pretty(index).unwrap(),
    )
    .unwrap();
}

/// `verify` fails, and its stderr names every needle.
fn rejected(bank: &Path, needles: &[&str]) {
    let run = viewbank([OsStr::new("verify"), bank.as_os_str()]);
    run.expect_code(1);
    for n in needles {
        assert!(
            run.stderr.contains(n),
            "verify did not report {n:?}:\n{}",
            run.stderr
        );
    }
    assert!(
        run.stderr_lines().last().unwrap().contains("problems in"),
        "{}",
        run.stderr
    );
}

fn put_f64(bytes: &mut [u8], at: usize, x: f64) {
    bytes[at..at + 8].copy_from_slice(&x.to_le_bytes());
}

fn get_f64(bytes: &[u8], at: usize) -> f64 {
    f64::from_le_bytes(bytes[at..at + 8].try_into().unwrap())
}

#[test]
fn verify_json_reports_a_valid_bank() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = make_bank(tmp.path());
    let run = viewbank([OsStr::new("verify"), bank.as_os_str(), OsStr::new("--json")]);
    run.expect_code(0);
    let r = run.json();
    assert_eq!(r["shards"], 1);
    assert_eq!(r["frames"], 6);
    assert_eq!(r["views"], 60);
    assert_eq!(r["problems"], Value::Array(vec![]));
}

#[test]
fn a_changed_byte_fails_the_digest() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = make_bank(tmp.path());
    let at = tensor_range(&bank, "source_image").start + 100;
    patch(&bank, |b| b[at] ^= 1);
    rejected(&bank, &[SHARD0, "blake3"]);
    let run = viewbank([OsStr::new("verify"), bank.as_os_str(), OsStr::new("--json")]);
    run.expect_code(1);
    assert!(!run.json()["problems"].as_array().unwrap().is_empty());
}

#[test]
fn a_truncated_or_missing_shard_is_found() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = make_bank(tmp.path());
    patch(&bank, |b| b.truncate(b.len() - 10));
    rejected(&bank, &[SHARD0, "size"]);
    std::fs::remove_file(bank.join(SHARD0)).unwrap();
    rejected(&bank, &[SHARD0]);
}

#[test]
fn coverage_must_equal_the_mask_mean() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = make_bank(tmp.path());
    let at = tensor_range(&bank, "coverage").start;
    patch(&bank, |b| {
        b[at..at + 4].copy_from_slice(&0.99f32.to_le_bytes())
    });
    rehash(&bank);
    rejected(
        &bank,
        &["frame ep0/000 view 0", "mask mean", "coverage summary"],
    );
}

#[test]
fn masks_are_0_or_1_and_invalid_pixels_black() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = make_bank(tmp.path());
    let masks = tensor_range(&bank, "masks");
    let views = tensor_range(&bank, "views");
    let bytes = std::fs::read(bank.join(SHARD0)).unwrap();
    let empty = bytes[masks.clone()]
        .iter()
        .position(|&m| m == 0)
        .expect("an empty pixel");
    let frame = empty / (10 * FIXTURE_W * FIXTURE_H);
    let id = [
        "ep0/000", "ep0/001", "ep0/002", "ep1/000", "ep1/001", "ep1/002",
    ][frame];
    patch(&bank, |b| b[views.start + 3 * empty] = 255);
    rehash(&bank);
    rejected(&bank, &[id, "not black"]);

    let tmp = tempfile::tempdir().unwrap();
    let bank = make_bank(tmp.path());
    patch(&bank, |b| b[masks.start + empty] = 2);
    rehash(&bank);
    rejected(&bank, &[id, "0/1"]);
}

/// Offsets of view 0 of frame 0's `cam_k_from_cam` and `cam_k_from_robot`, and frame 0's
/// `cam_from_robot`.
fn matrices(bank: &Path) -> (usize, usize, usize) {
    (
        tensor_range(bank, "cam_k_from_cam").start,
        tensor_range(bank, "cam_k_from_robot").start,
        tensor_range(bank, "cam_from_robot").start,
    )
}

/// Replaces view 0 of frame 0's ΔT by `delta` (row-major) and its `cam_k_from_robot` by
/// `delta · cam_from_robot`, so that only the ΔT itself is wrong.
fn replace_delta(bank: &Path, delta: [f64; 16]) {
    let (d, kr, cr) = matrices(bank);
    patch(bank, |b| {
        let c: Vec<f64> = (0..16).map(|i| get_f64(b, cr + 8 * i)).collect();
        for i in 0..4 {
            for j in 0..4 {
                put_f64(b, d + 8 * (4 * i + j), delta[4 * i + j]);
                let x = (0..4).map(|m| delta[4 * i + m] * c[4 * m + j]).sum();
                put_f64(b, kr + 8 * (4 * i + j), x);
            }
        }
    });
    rehash(bank);
}

#[test]
fn the_composition_is_checked() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = make_bank(tmp.path());
    let (_, kr, _) = matrices(&bank);
    patch(&bank, |b| {
        let x = get_f64(b, kr + 8 * 3);
        put_f64(b, kr + 8 * 3, x + 1e-6);
    });
    rehash(&bank);
    rejected(&bank, &["frame ep0/000 view 0", "cam_k_from_robot"]);
}

#[test]
fn perturbations_must_stay_within_the_bounds() {
    // 0.2 m > --max-translation 0.15.
    let tmp = tempfile::tempdir().unwrap();
    let bank = make_bank(tmp.path());
    #[rustfmt::skip]
    replace_delta(&bank, [
        1.0, 0.0, 0.0, 0.2,
        0.0, 1.0, 0.0, 0.0,
        0.0, 0.0, 1.0, 0.0,
        0.0, 0.0, 0.0, 1.0,
    ]);
    rejected(&bank, &["frame ep0/000 view 0", "translation", "outside"]);

    // 12° about z > --max-rotation 10.
    let tmp = tempfile::tempdir().unwrap();
    let bank = make_bank(tmp.path());
    let (s, c) = 12f64.to_radians().sin_cos();
    #[rustfmt::skip]
    replace_delta(&bank, [
        c, -s, 0.0, 0.0,
        s, c, 0.0, 0.0,
        0.0, 0.0, 1.0, 0.0,
        0.0, 0.0, 0.0, 1.0,
    ]);
    rejected(&bank, &["frame ep0/000 view 0", "rotation", "outside"]);

    // Not rigid: a scaled rotation.
    let tmp = tempfile::tempdir().unwrap();
    let bank = make_bank(tmp.path());
    #[rustfmt::skip]
    replace_delta(&bank, [
        1.001, 0.0, 0.0, 0.0,
        0.0, 1.0, 0.0, 0.0,
        0.0, 0.0, 1.0, 0.0,
        0.0, 0.0, 0.0, 1.0,
    ]);
    rejected(&bank, &["frame ep0/000 view 0", "not rigid"]);
}

#[test]
fn the_index_totals_are_checked() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = make_bank(tmp.path());
    let mut index = read_index(&bank);
    index["frames_written"] = 5.into();
    write_index(&bank, &index);
    rejected(&bank, &["frames_written"]);

    let tmp = tempfile::tempdir().unwrap();
    let bank = make_bank(tmp.path());
    let mut index = read_index(&bank);
    index["config"]["seed"] = 3.into();
    write_index(&bank, &index);
    rejected(&bank, &[SHARD0, "config"]);

    // An unreadable index is an error (exit 1) too.
    let tmp = tempfile::tempdir().unwrap();
    let bank = make_bank(tmp.path());
    std::fs::write(bank.join("index.json"), "{").unwrap();
    let run = viewbank([OsStr::new("verify"), bank.as_os_str()]);
    run.expect_code(1);
    assert!(run.stderr.contains("index.json"), "{}", run.stderr);
}

/// Banks written before BLAKE3 name a `sha256` digest: they still verify, a changed byte fails
/// that digest, and an entry with neither digest is a problem.
#[test]
fn older_banks_with_sha256_digests_still_verify() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = make_bank(tmp.path());
    let path = bank.join(SHARD0);
    let mut index = read_index(&bank);
    let shard = index["shards"][0].as_object_mut().unwrap();
    shard.remove("blake3").unwrap();
    shard.insert(
        "sha256".into(),
        viewbank::bank::index::file_sha256(&path).unwrap().into(),
    );
    write_index(&bank, &index);
    assert_verifies(&bank);
    let at = tensor_range(&bank, "source_image").start + 7;
    patch(&bank, |b| b[at] ^= 1);
    rejected(&bank, &[SHARD0, "sha256"]);
    index["shards"][0].as_object_mut().unwrap().remove("sha256");
    write_index(&bank, &index);
    rejected(&bank, &[SHARD0, "no digest"]);
}

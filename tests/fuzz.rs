//! Issue #12: a bounded mutation fuzz test of everything viewbank reads from outside —
//! `cameras.json`, `frames.jsonl` lines, a depth `.npy` header, a shard's header and
//! `index.json`. Each case mutates one input (byte flips, deletions, insertions of tokens that
//! break parsers and numbers, truncation), runs the binary and asserts: no panic, an exit code
//! in {0, 1, 2, 3}, and nothing under a final name that `verify` rejects.
//!
//! The case count is fixed (`FUZZ_CASES`, default 24 per input), so the suite stays bounded; set
//! `VIEWBANK_FUZZ_CASES` for a longer run. proptest's seed is fixed per test by its persistence
//! file being off; failures print the minimal mutation.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use proptest::prelude::*;
use proptest::test_runner::{Config, TestRunner};
use std::ffi::OsStr;
use std::path::Path;

/// Tokens that tend to break JSON, number parsing and size arithmetic.
const TOKENS: &[&str] = &[
    "1e309",
    "-1e309",
    "NaN",
    "null",
    "-0",
    "18446744073709551616",
    "9999999999",
    "\"\"",
    "[]",
    "{}",
    ",",
    "\"",
    "\\u0000",
    "\u{feff}",
    "../",
    "/dev/zero",
    "0",
    "(0, 0)",
    "(4294967296, 4294967296)",
    "'<f2'",
    "True",
];

/// One mutation of a byte string.
#[derive(Clone, Debug)]
enum Mutation {
    /// Set the byte at `at` (a fraction of the length) to `value`.
    Flip { at: f64, value: u8 },
    /// Delete `len` bytes at `at`.
    Delete { at: f64, len: usize },
    /// Insert a token at `at`.
    Insert { at: f64, token: usize },
    /// Replace `len` bytes at `at` with a token.
    Replace { at: f64, len: usize, token: usize },
    /// Keep only the first fraction `at`.
    Truncate { at: f64 },
}

fn mutation() -> impl Strategy<Value = Mutation> {
    let at = 0.0f64..1.0;
    prop_oneof![
        (at.clone(), any::<u8>()).prop_map(|(at, value)| Mutation::Flip { at, value }),
        (at.clone(), 1usize..16).prop_map(|(at, len)| Mutation::Delete { at, len }),
        (at.clone(), 0..TOKENS.len()).prop_map(|(at, token)| Mutation::Insert { at, token }),
        (at.clone(), 1usize..12, 0..TOKENS.len()).prop_map(|(at, len, token)| Mutation::Replace {
            at,
            len,
            token
        }),
        at.prop_map(|at| Mutation::Truncate { at }),
    ]
}

/// Applies mutations to `bytes[range]` (positions are fractions of the range).
fn mutate(bytes: &[u8], range: std::ops::Range<usize>, ms: &[Mutation]) -> Vec<u8> {
    let (head, tail) = (&bytes[..range.start], &bytes[range.end..]);
    let mut mid = bytes[range].to_vec();
    for m in ms {
        let pos = |at: f64, n: usize| ((at * n as f64) as usize).min(n);
        match *m {
            Mutation::Flip { at, value } => {
                if !mid.is_empty() {
                    let i = pos(at, mid.len() - 1);
                    mid[i] = value;
                }
            }
            Mutation::Delete { at, len } => {
                let i = pos(at, mid.len());
                let j = (i + len).min(mid.len());
                mid.drain(i..j);
            }
            Mutation::Insert { at, token } => {
                let i = pos(at, mid.len());
                mid.splice(i..i, TOKENS[token].bytes());
            }
            Mutation::Replace { at, len, token } => {
                let i = pos(at, mid.len());
                let j = (i + len).min(mid.len());
                mid.splice(i..j, TOKENS[token].bytes());
            }
            Mutation::Truncate { at } => mid.truncate(pos(at, mid.len())),
        }
    }
    [head, &mid, tail].concat()
}

fn cases() -> u32 {
    std::env::var("VIEWBANK_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(24)
}

fn runner() -> TestRunner {
    TestRunner::new(Config {
        cases: cases(),
        failure_persistence: None,
        max_shrink_iters: 64,
        ..Config::default()
    })
}

/// A run ended as the contract says: exit 0–3, no panic.
fn check_run(what: &str, run: &Run) -> Result<(), TestCaseError> {
    prop_assert!(
        (0..=3).contains(&run.code),
        "{what}: exit {} (a panic is 101): {}",
        run.code,
        run.stderr
    );
    prop_assert!(!run.stderr.contains("panicked"), "{what}: {}", run.stderr);
    Ok(())
}

/// Whatever `generate` left under final names is accepted by `verify`: a complete bank as is;
/// the shards of a partial one (a run stopped by bad input) once indexed with
/// `--allow-partial`, where the only problems allowed are the bank-level ones saying frames
/// are missing.
fn check_bank(bank: &Path) -> Result<(), TestCaseError> {
    if shard_names(bank).is_empty() {
        return Ok(());
    }
    let complete = bank.join("index.json").exists();
    if !complete {
        let run = viewbank([
            OsStr::new("index"),
            bank.as_os_str(),
            OsStr::new("--allow-partial"),
            OsStr::new("-q"),
        ]);
        prop_assert_eq!(run.code, 0, "index of what generate left: {}", run.stderr);
    }
    let run = viewbank([OsStr::new("verify"), bank.as_os_str(), OsStr::new("--json")]);
    let report: serde_json::Value = serde_json::from_str(&run.stdout)
        .map_err(|e| TestCaseError::fail(format!("verify --json: {e}: {}", run.stderr)))?;
    let problems: Vec<&str> = report["problems"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p.as_str().unwrap())
        .collect();
    let allowed = |p: &&str| {
        !complete
            && (p.starts_with("index.json: ") && p.contains("manifest frames")
                || p.starts_with("index.json lists")
                || p.contains("is neither written nor recorded as failed"))
    };
    let bad: Vec<&&str> = problems.iter().filter(|p| !allowed(p)).collect();
    prop_assert!(
        bad.is_empty(),
        "verify rejects what generate left: {:?}",
        bad
    );
    Ok(())
}

/// Fuzzes one dataset file: `pick` gives the byte range of `file` to mutate.
fn fuzz_dataset_file(file: &str, pick: impl Fn(&[u8]) -> std::ops::Range<usize>) {
    let original = std::fs::read(fixtures().join(file)).unwrap();
    let range = pick(&original);
    runner()
        .run(&prop::collection::vec(mutation(), 1..4), |ms| {
            let tmp = tempfile::tempdir().unwrap();
            let ds = copy_fixtures(tmp.path());
            std::fs::write(ds.join(file), mutate(&original, range.clone(), &ms)).unwrap();
            let bank = tmp.path().join("bank");
            let run = generate(
                &ds,
                &bank,
                &["--frames-per-shard", "2", "--views", "3", "-q"],
            );
            check_run(&format!("generate with {file} mutated"), &run)?;
            assert_no_temp_files(&bank);
            check_bank(&bank)
        })
        .unwrap();
}

#[test]
fn fuzz_cameras_json() {
    fuzz_dataset_file("cameras.json", |b| 0..b.len());
}

#[test]
fn fuzz_a_frames_jsonl_line() {
    // The third line (frame ep0/002, shard 1): shards 0 and 2 may still be written.
    fuzz_dataset_file("frames.jsonl", |b| {
        let starts: Vec<usize> = std::iter::once(0)
            .chain(
                b.iter()
                    .enumerate()
                    .filter(|(_, c)| **c == b'\n')
                    .map(|(i, _)| i + 1),
            )
            .collect();
        starts[2]..starts[3]
    });
}

#[test]
fn fuzz_a_depth_npy_header() {
    fuzz_dataset_file("depth/ep1_000.npy", |b| {
        let header_len = u16::from_le_bytes([b[8], b[9]]) as usize;
        0..10 + header_len
    });
}

/// Fuzzes a file of a good bank and runs `verify`, `inspect` and `index` on it.
fn fuzz_bank_file(file: &str, pick: impl Fn(&[u8]) -> std::ops::Range<usize>) {
    let tmp = tempfile::tempdir().unwrap();
    let good = tmp.path().join("good");
    generate_ok(
        &fixtures(),
        &good,
        &["--frames-per-shard", "2", "--views", "3", "-q"],
    );
    let original = std::fs::read(good.join(file)).unwrap();
    let range = pick(&original);
    runner()
        .run(&prop::collection::vec(mutation(), 1..4), |ms| {
            let case = tempfile::tempdir().unwrap();
            let bank = case.path().join("bank");
            copy_dir(&good, &bank);
            std::fs::write(bank.join(file), mutate(&original, range.clone(), &ms)).unwrap();
            for cmd in ["verify", "inspect"] {
                let run = viewbank([OsStr::new(cmd), bank.as_os_str()]);
                check_run(&format!("{cmd} with {file} mutated"), &run)?;
            }
            let run = viewbank([OsStr::new("index"), bank.as_os_str(), OsStr::new("-q")]);
            check_run(&format!("index with {file} mutated"), &run)?;
            assert_no_temp_files(&bank);
            if run.code == 0 {
                // index accepted the shards: the index it wrote must verify.
                let v = viewbank([OsStr::new("verify"), bank.as_os_str()]);
                prop_assert_eq!(
                    v.code,
                    0,
                    "index wrote an index.json that verify rejects: {}{}",
                    v.stdout,
                    v.stderr
                );
            }
            Ok(())
        })
        .unwrap();
}

#[test]
fn fuzz_a_shard_header() {
    fuzz_bank_file("shard-00001.safetensors", |b| {
        let n = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
        0..8 + n
    });
}

#[test]
fn fuzz_index_json() {
    fuzz_bank_file("index.json", |b| 0..b.len());
}

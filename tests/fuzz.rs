//! Issue #12: a bounded mutation fuzz test of everything viewbank reads from outside —
//! `cameras.json`, `frames.jsonl` lines, a depth `.npy` header, a shard's header and
//! `index.json`. Each case mutates one input (byte flips, deletions, insertions of tokens that
//! break parsers and numbers, truncation), runs the binary and asserts: no panic, an exit code
//! in {0, 1, 2, 3}, and nothing under a final name that `verify` rejects.
//!
//! Issue #23 adds the LeRobot inputs: `meta/info.json` (v3.0 and v2.1) and v2.1's
//! `episodes.jsonl` by the same byte mutations, and the rows of v3.0's episodes parquet by
//! setting the columns viewbank reads (lengths, index ranges, file indices, video spans) to
//! values that break them; there each case must also end within a minute (no hang) and an
//! error must be one line.
//!
//! The case count is fixed (`FUZZ_CASES`, default 24 per input, 12 per LeRobot input), so the
//! suite stays bounded; set `VIEWBANK_FUZZ_CASES` for a longer run. proptest's seed is fixed per test by its persistence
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

// ---- LeRobot inputs (issue #23): info.json and the episode metadata ----

/// Cases per LeRobot input (each is a `generate` with the test model): `VIEWBANK_FUZZ_CASES`
/// or 12.
fn lerobot_cases() -> u32 {
    std::env::var("VIEWBANK_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(12)
}

fn lerobot_runner() -> TestRunner {
    TestRunner::new(Config {
        cases: lerobot_cases(),
        failure_persistence: None,
        max_shrink_iters: 16,
        ..Config::default()
    })
}

fn lerobot_fixture(version: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fixtures/lerobot")
        .join(version)
}

/// `generate` on a LeRobot dataset with the table calibration and the constant-depth test
/// model, killed (and the case failed) if it runs for more than a minute.
fn generate_lerobot_bounded(ds: &Path, bank: &Path) -> Result<Run, TestCaseError> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut child = std::process::Command::new(BIN)
        .arg("generate")
        .arg(ds)
        .arg("--out")
        .arg(bank)
        .arg("--calibration")
        .arg(root.join("fixtures/lerobot/cameras.json"))
        .arg("--model")
        .arg(root.join("fixtures/models/plane.onnx"))
        .args([
            "--views",
            "2",
            "--min-coverage",
            "0.05",
            "--frames-per-shard",
            "8",
        ])
        .arg("--quiet")
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let start = std::time::Instant::now();
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > std::time::Duration::from_secs(60) {
            child.kill().unwrap();
            child.wait().unwrap();
            return Err(TestCaseError::fail(format!(
                "generate on {} hung",
                ds.display()
            )));
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let out = child.wait_with_output().unwrap();
    Ok(Run {
        code: out.status.code().unwrap_or(-1),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    })
}

/// The contract for a mutated LeRobot dataset: no panic, no hang, exit 0–3, an error is one
/// line, no temporary file, and whatever was written verifies.
fn check_lerobot_case(what: &str, ds: &Path, bank: &Path) -> Result<(), TestCaseError> {
    let run = generate_lerobot_bounded(ds, bank)?;
    check_run(what, &run)?;
    if run.code != 0 {
        prop_assert_eq!(
            run.stderr_lines().len(),
            1,
            "{}: not one line: {}",
            what,
            run.stderr
        );
    }
    assert_no_temp_files(bank);
    check_bank(bank)
}

#[test]
fn fuzz_lerobot_info_json() {
    for version in ["v30", "v21"] {
        let original = std::fs::read(lerobot_fixture(version).join("meta/info.json")).unwrap();
        lerobot_runner()
            .run(&prop::collection::vec(mutation(), 1..4), |ms| {
                let tmp = tempfile::tempdir().unwrap();
                let ds = tmp.path().join("ds");
                copy_dir(&lerobot_fixture(version), &ds);
                std::fs::write(
                    ds.join("meta/info.json"),
                    mutate(&original, 0..original.len(), &ms),
                )
                .unwrap();
                check_lerobot_case(
                    &format!("{version} info.json mutated"),
                    &ds,
                    &tmp.path().join("bank"),
                )
            })
            .unwrap();
    }
}

#[test]
fn fuzz_lerobot_v21_episodes_jsonl() {
    let original = std::fs::read(lerobot_fixture("v21").join("meta/episodes.jsonl")).unwrap();
    lerobot_runner()
        .run(&prop::collection::vec(mutation(), 1..4), |ms| {
            let tmp = tempfile::tempdir().unwrap();
            let ds = tmp.path().join("ds");
            copy_dir(&lerobot_fixture("v21"), &ds);
            std::fs::write(
                ds.join("meta/episodes.jsonl"),
                mutate(&original, 0..original.len(), &ms),
            )
            .unwrap();
            check_lerobot_case("v21 episodes.jsonl mutated", &ds, &tmp.path().join("bank"))
        })
        .unwrap();
}

/// The scalar columns of a v3.0 episodes row that viewbank reads.
const EPISODE_INT_COLUMNS: &[&str] = &[
    "episode_index",
    "length",
    "dataset_from_index",
    "dataset_to_index",
    "data/chunk_index",
    "data/file_index",
    "videos/observation.images.front/chunk_index",
    "videos/observation.images.front/file_index",
];
const EPISODE_TIME_COLUMNS: &[&str] = &[
    "videos/observation.images.front/from_timestamp",
    "videos/observation.images.front/to_timestamp",
];
/// Integers that break lengths, ranges and file indices.
const INTS: &[i64] = &[
    0,
    1,
    2,
    3,
    7,
    8,
    9,
    10,
    11,
    17,
    18,
    19,
    -1,
    1_000_000_000,
    i64::MAX,
    i64::MIN,
];
/// Times that break video spans.
const TIMES: &[f64] = &[
    0.0,
    -0.0,
    0.5,
    0.8,
    1.0,
    1.8,
    2.0,
    -1.0,
    1e300,
    f64::NAN,
    f64::INFINITY,
    f64::NEG_INFINITY,
];

/// One edit of the v3.0 episodes parquet: row, column (ints then times), value.
fn episode_edit() -> impl Strategy<Value = (usize, usize, usize)> {
    (
        0usize..2,
        0..EPISODE_INT_COLUMNS.len() + EPISODE_TIME_COLUMNS.len(),
        0..INTS.len().max(TIMES.len()),
    )
}

#[test]
fn fuzz_lerobot_v30_episode_rows() {
    lerobot_runner()
        .run(&prop::collection::vec(episode_edit(), 1..4), |edits| {
            let tmp = tempfile::tempdir().unwrap();
            let ds = tmp.path().join("ds");
            copy_dir(&lerobot_fixture("v30"), &ds);
            let file = ds.join("meta/episodes/chunk-000/file-000.parquet");
            for &(row, col, value) in &edits {
                if let Some(c) = EPISODE_INT_COLUMNS.get(col) {
                    let v = INTS[value % INTS.len()];
                    common::pq::set_i64(&file, c, row, |_| v);
                } else {
                    let c = EPISODE_TIME_COLUMNS[col - EPISODE_INT_COLUMNS.len()];
                    let v = TIMES[value % TIMES.len()];
                    common::pq::set_f64(&file, c, row, |_| v);
                }
            }
            check_lerobot_case(
                &format!("v30 episodes edited {edits:?}"),
                &ds,
                &tmp.path().join("bank"),
            )
        })
        .unwrap();
}

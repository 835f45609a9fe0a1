//! Resilience of partitions: a partition run killed with SIGKILL mid-run leaves no truncated file
//! under a final name; rerunning the same partition keeps the shards it had finished (same bytes,
//! same file) and removes stale temporary files of its own shards only; with the other partition
//! and `viewbank index` the bank then equals an uninterrupted single run, file for file, byte for
//! byte.
//!
//! The dataset is made by `scripts/make_fixtures.py` with `.venv/bin/python`, which the test
//! suite's set-up (`scripts/test.sh` → `scripts/setup-venv.sh`) provides.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use std::ffi::OsStr;
use std::os::unix::fs::MetadataExt;
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Frames of the synthetic dataset: 8 shards of 2 frames (`--frames-per-shard 2`), 4 in each of
/// 2 partitions.
const FRAMES: usize = 16;
const SHARDS: usize = FRAMES / 2;
/// The signal `Child::kill` sends on Unix.
const SIGKILL: i32 = 9;

/// A 320×240 RGB-D dataset of `FRAMES` frames in `dir/ds`.
fn make_dataset(dir: &Path) -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let python = root.join(".venv/bin/python");
    assert!(
        python.is_file(),
        "{} is missing: run `bash scripts/setup-venv.sh` (scripts/test.sh does) before the tests",
        python.display()
    );
    let ds = dir.join("ds");
    let out = Command::new(&python)
        .arg(root.join("scripts/make_fixtures.py"))
        .arg("--out")
        .arg(&ds)
        .args(["--frames", &FRAMES.to_string()])
        .args(["--width", "320", "--height", "240"])
        .output()
        .expect("running scripts/make_fixtures.py");
    assert!(
        out.status.success(),
        "scripts/make_fixtures.py failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    ds
}

/// `--frames-per-shard 2 --quiet`, then `extra`.
fn args<'a>(extra: &[&'a str]) -> Vec<&'a str> {
    let mut v = vec!["--frames-per-shard", "2", "--quiet"];
    v.extend_from_slice(extra);
    v
}

fn shard_file(s: usize) -> String {
    format!("shard-{s:05}.safetensors")
}

/// Names of the temporary files (`.NAME.tmp-PID`) in a bank.
fn temp_files(bank: &Path) -> Vec<String> {
    file_names(bank)
        .into_iter()
        .filter(|n| n.starts_with('.') && n.contains(".tmp-"))
        .collect()
}

/// Starts `generate --partition 0/2` on one thread, SIGKILLs it as soon as its first shard is
/// under its final name, and returns the shards present then.
fn kill_after_first_shard(ds: &Path, bank: &Path) -> Vec<String> {
    let mut child = Command::new(BIN)
        .arg("generate")
        .arg(ds)
        .arg("--out")
        .arg(bank)
        .args(args(&["--partition", "0/2", "--threads", "1"]))
        .env_remove("SLURM_ARRAY_TASK_ID")
        .env_remove("SLURM_ARRAY_TASK_COUNT")
        .env_remove("SLURM_ARRAY_TASK_MIN")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("starting viewbank generate");
    let started = Instant::now();
    while shard_names(bank).is_empty() {
        if let Some(status) = child.try_wait().unwrap() {
            panic!("generate --partition 0/2 ended ({status}) before it could be killed");
        }
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "no shard after 60 s"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    child.kill().unwrap(); // SIGKILL
    let status = child.wait().unwrap();
    assert_eq!(
        status.signal(),
        Some(SIGKILL),
        "generate should have died of SIGKILL, ended {status} (it finished before the kill?)"
    );
    shard_names(bank)
}

#[test]
fn a_partition_killed_mid_run_resumes_to_the_uninterrupted_bank() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = make_dataset(tmp.path());

    // The reference: one uninterrupted process.
    let single = tmp.path().join("single");
    generate_ok(&ds, &single, &args(&[]));
    assert_eq!(shard_names(&single).len(), SHARDS);
    assert_verifies(&single);

    // Partition 0 of 2 (shards 0, 2, 4, 6), killed once its first shard exists.
    let bank = tmp.path().join("bank");
    // Partition 0 of 2 owns the contiguous range [0, SHARDS/2).
    let own: Vec<String> = (0..SHARDS / 2).map(shard_file).collect();
    let finished = kill_after_first_shard(&ds, &bank);
    assert!(!finished.is_empty());
    assert!(
        finished.len() < own.len(),
        "the run had finished all its shards before the kill: {finished:?}"
    );
    // Nothing truncated under a final name: every shard present parses and has the size its
    // header implies, and belongs to partition 0.
    for name in &finished {
        assert!(own.contains(name), "{name} is not a shard of partition 0/2");
        viewbank::bank::read_shard_header(&bank.join(name))
            .unwrap_or_else(|e| panic!("{name} under its final name is not a whole shard: {e}"));
    }
    assert!(
        !bank.join("index.json").exists(),
        "index.json after a killed partition run"
    );
    let before: Vec<(String, u64, Vec<u8>)> = finished
        .iter()
        .map(|n| {
            let p = bank.join(n);
            (
                n.clone(),
                p.metadata().unwrap().ino(),
                std::fs::read(&p).unwrap(),
            )
        })
        .collect();

    // Stale temporary files as a kill during a write leaves them: one of a shard of partition 0
    // (its rerun removes it) and one of partition 1 (not the rerun's to touch: it may be live).
    let ours = format!(".{}.tmp-999999999", own[own.len() - 1]);
    let theirs = format!(".{}.tmp-999999999", shard_file(SHARDS - 1));
    for name in [&ours, &theirs] {
        std::fs::write(bank.join(name), b"half a shard").unwrap();
    }

    // Rerun partition 0: it keeps the finished shards and makes the rest.
    let rerun = generate(&ds, &bank, &args(&["--partition", "0/2", "--json"]));
    rerun.expect_code(0);
    let summary = rerun.json();
    let kept = summary["shards_kept"].as_u64().unwrap() as usize;
    assert!(kept >= 1, "the rerun kept no shard: {summary}");
    assert_eq!(kept, finished.len(), "{summary}");
    assert_eq!(
        summary["shards_written"].as_u64().unwrap() as usize,
        own.len() - kept,
        "{summary}"
    );
    for (name, ino, bytes) in &before {
        let p = bank.join(name);
        assert_eq!(
            p.metadata().unwrap().ino(),
            *ino,
            "{name} was rewritten, not kept"
        );
        assert!(std::fs::read(&p).unwrap() == *bytes, "{name} changed");
    }
    assert_eq!(
        temp_files(&bank),
        vec![theirs.clone()],
        "the rerun of partition 0 must remove its own stale temporary files and only those"
    );

    // The other partition, then the merge: the same bank as the uninterrupted run.
    generate_ok(&ds, &bank, &args(&["--partition", "1/2"]));
    viewbank([OsStr::new("index"), bank.as_os_str(), OsStr::new("-q")]).expect_code(0);
    assert_no_temp_files(&bank);
    assert_same_bank(&single, &bank);
    assert_verifies(&bank);
}

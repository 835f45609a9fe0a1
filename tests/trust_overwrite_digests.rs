//! Issue #23, data loss and corruption: a failed `--overwrite` keeps the old bank (it is built
//! in a staging directory and swapped in only when complete); a shard changed after it was
//! written is rebuilt by `generate` and refused by `index`, never re-hashed into trust; and a
//! short `index.json` is refused by every reader.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use std::path::Path;

/// The bank's own files (shards and `index.json`), by name.
fn bank_files(bank: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    file_names(bank)
        .into_iter()
        .filter(|n| n.starts_with("shard-") || n == "index.json")
        .map(|n| {
            let bytes = std::fs::read(bank.join(&n)).unwrap();
            (n, bytes)
        })
        .collect()
}

const THREE_SHARDS: &[&str] = &["--frames-per-shard", "2", "--views", "2"];

fn inspect(bank: &Path) -> Run {
    viewbank(["inspect".as_ref(), bank.as_os_str()])
}

fn index(bank: &Path) -> Run {
    viewbank(["index".as_ref(), bank.as_os_str()])
}

/// Same-length corruption in the middle of a shard's data.
fn corrupt(path: &Path) {
    let mut bytes = std::fs::read(path).unwrap();
    let mid = bytes.len() / 2;
    for b in &mut bytes[mid..mid + 3000] {
        *b = b.wrapping_add(77);
    }
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn a_failed_overwrite_keeps_the_old_bank_and_a_good_one_replaces_it() {
    let dir = tempfile::tempdir().unwrap();
    let ds = copy_fixtures(dir.path());
    let bank = dir.path().join("bank");
    generate_ok(&ds, &bank, THREE_SHARDS);
    assert_eq!(shard_names(&bank).len(), 3);
    let before = bank_files(&bank);

    // The last frame's image unreadable: shards 0 and 1 are built, shard 2 fails.
    std::fs::write(ds.join("rgb/ep1_002.jpg"), b"not a jpeg").unwrap();
    let run = generate(
        &ds,
        &bank,
        &[THREE_SHARDS, &["--overwrite", "--seed", "7"]].concat(),
    );
    run.expect_code(1);
    assert_eq!(bank_files(&bank), before, "the old bank is untouched");
    assert_verifies(&bank);

    // Fixed input: the overwrite completes (resuming what it staged) and swaps the new bank in.
    std::fs::copy(
        fixtures().join("rgb/ep1_002.jpg"),
        ds.join("rgb/ep1_002.jpg"),
    )
    .unwrap();
    generate_ok(
        &ds,
        &bank,
        &[THREE_SHARDS, &["--overwrite", "--seed", "7"]].concat(),
    );
    assert_verifies(&bank);
    assert_ne!(bank_files(&bank), before);
    assert!(
        !bank.join(viewbank::bank::staging::STAGING_DIR).exists(),
        "the staging directory is gone after the swap"
    );
    let fresh = dir.path().join("fresh");
    generate_ok(&ds, &fresh, &[THREE_SHARDS, &["--seed", "7"]].concat());
    assert_eq!(
        bank_files(&bank),
        bank_files(&fresh),
        "as a fresh run makes it"
    );
}

#[test]
fn a_corrupted_shard_is_rebuilt_by_generate_and_refused_by_index() {
    let dir = tempfile::tempdir().unwrap();
    let bank = dir.path().join("bank");
    generate_ok(&fixtures(), &bank, THREE_SHARDS);
    let before = bank_files(&bank);
    let shard = bank.join("shard-00001.safetensors");

    corrupt(&shard);
    index(&bank).expect_code(1);
    let verify = viewbank(["verify".as_ref(), bank.as_os_str()]);
    assert_ne!(verify.code, 0, "verify still fails after index refused");

    let run = generate_ok(&fixtures(), &bank, &[THREE_SHARDS, &["--json"]].concat());
    let rebuilt = run.json()["shards_rebuilt"].clone();
    assert_eq!(rebuilt[0]["file"], "shard-00001.safetensors", "{rebuilt}");
    assert!(rebuilt[0]["reason"].as_str().unwrap().contains("digest"));
    assert_eq!(run.json()["shards_kept"], 2);
    assert_eq!(bank_files(&bank), before, "rebuilt byte for byte");
    assert_verifies(&bank);
}

#[test]
fn a_relabelled_dtype_is_not_kept_without_an_index_either() {
    let dir = tempfile::tempdir().unwrap();
    let bank = dir.path().join("bank");
    generate_ok(&fixtures(), &bank, THREE_SHARDS);
    let before = bank_files(&bank);
    let shard = bank.join("shard-00000.safetensors");
    let mut bytes = std::fs::read(&shard).unwrap();
    let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header = std::str::from_utf8(&bytes[8..8 + header_len])
        .unwrap()
        .to_string();
    let at = header.find("\"cam_from_robot\"").unwrap();
    let dtype = at + header[at..].find("\"F64\"").unwrap();
    bytes[8 + dtype + 1..8 + dtype + 4].copy_from_slice(b"F32");
    std::fs::write(&shard, &bytes).unwrap();
    // Without index.json (a bank between partitions) only the schema can tell.
    std::fs::remove_file(bank.join("index.json")).unwrap();

    let run = index(&bank);
    run.expect_code(1);
    assert!(run.stderr.contains("cam_from_robot"), "{}", run.stderr);
    assert!(!bank.join("index.json").exists());

    let run = generate_ok(&fixtures(), &bank, &[THREE_SHARDS, &["--json"]].concat());
    assert_eq!(run.json()["shards_kept"], 2, "{}", run.stdout);
    assert_eq!(run.json()["shards_written"], 1, "{}", run.stdout);
    assert_eq!(bank_files(&bank), before);
}

#[test]
fn a_short_index_is_refused_by_readers() {
    let dir = tempfile::tempdir().unwrap();
    let bank = dir.path().join("bank");
    generate_ok(&fixtures(), &bank, THREE_SHARDS);
    let mut idx = read_index(&bank);
    idx["shards"].as_array_mut().unwrap().remove(1);
    std::fs::write(
        bank.join("index.json"),
        serde_json::to_string_pretty(&idx).unwrap(),
    )
    .unwrap();
    let run = inspect(&bank);
    run.expect_code(1);
    assert!(run.stderr.contains("index.json"), "{}", run.stderr);
    assert_eq!(run.stderr_lines().len(), 1, "{}", run.stderr);
    // Totals edited to match the entries: the shard left out is still found.
    let frames: u64 = idx["shards"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["frames"].as_u64().unwrap())
        .sum();
    idx["frames_written"] = frames.into();
    std::fs::write(
        bank.join("index.json"),
        serde_json::to_string_pretty(&idx).unwrap(),
    )
    .unwrap();
    let run = inspect(&bank);
    run.expect_code(1);
    assert!(
        run.stderr.contains("shard-00001.safetensors"),
        "{}",
        run.stderr
    );
    assert!(viewbank::bank::read_index(&bank).is_err());
}

//! RLDS at scale (docs/RLDS.md, "Scale"): a partition task reads only the TFRecord files of
//! its own episodes once the bank holds the step table; the table is counted by a header walk,
//! kept in the bank, refreshed for a file that changed, and changes no byte of the bank; the
//! shards of a partitioned run equal an unpartitioned run's.
#![allow(clippy::unwrap_used, clippy::expect_used)]
mod common;

use common::{generate, generate_ok, shard_names};
use std::path::{Path, PathBuf};
use viewbank::input::rlds::{example, tfrecord};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn fixture() -> PathBuf {
    repo().join("fixtures/rlds/tabletop_sim/1.0.0")
}

const FILES: usize = 6;

fn shard_name(i: usize) -> String {
    format!("tabletop_sim-train.tfrecord-{i:05}-of-{FILES:05}")
}

/// A many-file copy of the fixture: FILES shard files, each holding the fixture's two
/// episodes (5 and 6 steps) under names of their own, so every file holds 22 frames of the
/// two cameras.
fn many_files(dir: &Path) -> PathBuf {
    let ds = dir.join("ds");
    std::fs::create_dir_all(&ds).unwrap();
    std::fs::copy(fixture().join("features.json"), ds.join("features.json")).unwrap();
    let src = std::fs::read(fixture().join("tabletop_sim-train.tfrecord-00000-of-00001")).unwrap();
    let mut cur = std::io::Cursor::new(&src[..]);
    let at = tfrecord::scan(&mut cur, src.len() as u64).unwrap();
    let records: Vec<Vec<u8>> = at
        .iter()
        .map(|&a| tfrecord::read_record(&mut cur, a, src.len() as u64).unwrap())
        .collect();
    let mut total = 0u64;
    for f in 0..FILES {
        let mut out = Vec::new();
        for (r, rec) in records.iter().enumerate() {
            let mut features = example::decode(rec).unwrap();
            features.insert(
                "episode_metadata/file_path".into(),
                example::Feature::from_bytes(vec![format!("/data/f{f}/ep{r}.h5").into_bytes()]),
            );
            out.extend(tfrecord::frame(&example::encode(features)));
        }
        total += out.len() as u64;
        std::fs::write(ds.join(shard_name(f)), out).unwrap();
    }
    let info = serde_json::json!({
        "fileFormat": "tfrecord", "moduleName": "test", "name": "tabletop_sim", "version": "1.0.0",
        "splits": [{"name": "train", "numBytes": total.to_string(),
            "filepathTemplate": "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}",
            "shardLengths": vec!["2"; FILES]}],
    });
    std::fs::write(ds.join("dataset_info.json"), info.to_string()).unwrap();
    ds
}

fn flags(extra: &[&str]) -> Vec<String> {
    let mut v: Vec<String> = [
        "--calibration",
        repo().join("fixtures/rlds/cameras.json").to_str().unwrap(),
        "--model",
        repo().join("fixtures/models/plane.onnx").to_str().unwrap(),
        "--views",
        "2",
        "--min-coverage",
        "0.05",
        "--frames-per-shard",
        "22",
        "--camera",
        "exterior_image_1_left",
        "--camera",
        "exterior_image_2_left",
        "-q",
    ]
    .map(String::from)
    .to_vec();
    v.extend(extra.iter().map(|s| s.to_string()));
    v
}

fn run_ok(ds: &Path, bank: &Path, extra: &[&str]) {
    let f = flags(extra);
    let refs: Vec<&str> = f.iter().map(String::as_str).collect();
    generate_ok(ds, bank, &refs);
}

/// Replaces a file's bytes with garbage of the same size and restores its modification time,
/// so that only reading it can tell.
fn spoil_keeping_size_and_time(path: &Path) {
    let m = std::fs::metadata(path).unwrap();
    let modified = m.modified().unwrap();
    std::fs::write(path, vec![0xa5u8; m.len() as usize]).unwrap();
    let f = std::fs::OpenOptions::new().write(true).open(path).unwrap();
    f.set_modified(modified).unwrap();
}

fn table(bank: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(bank.join("rlds-steps.json")).unwrap()).unwrap()
}

#[test]
fn a_partition_task_reads_only_its_own_files_once_the_bank_has_the_step_table() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = many_files(tmp.path());
    // The whole split in one run.
    let whole = tmp.path().join("whole");
    run_ok(&ds, &whole, &[]);
    assert_eq!(shard_names(&whole).len(), FILES);
    let t = table(&whole);
    assert_eq!(t["files"].as_object().unwrap().len(), FILES);
    assert_eq!(
        t["files"][shard_name(3)]["records"][1][2],
        6,
        "steps of file 3's second record: {t}"
    );
    assert_eq!(
        t["files"][shard_name(3)]["records"][1][3],
        "/data/f3/ep1.h5"
    );

    // Partitions 0/3 and 2/3 count and keep the table (22 frames a shard = one file each).
    let parted = tmp.path().join("parted");
    run_ok(&ds, &parted, &["--partition", "0/3"]);
    assert_eq!(table(&parted), t, "the same table from a partition");
    run_ok(&ds, &parted, &["--partition", "2/3"]);
    // Task 1/3 makes shards 2 and 3, from files 2 and 3 alone: every other file is garbage
    // now (same size and time, so the table still describes them) and it does not notice.
    for f in [0, 1, 4, 5] {
        spoil_keeping_size_and_time(&ds.join(shard_name(f)));
    }
    run_ok(&ds, &parted, &["--partition", "1/3"]);
    // The merged bank is byte for byte the unpartitioned one.
    common::assert_same_bank(&whole, &parted);
    common::assert_verifies(&parted);
    // `--episodes` opens only the files holding them (shardLengths place the episodes), table
    // or not: episodes 4..6 are files 2 and 3.
    let picked = tmp.path().join("picked");
    run_ok(&ds, &picked, &["--episodes", "4..8"]);
    assert_eq!(
        table(&picked)["files"].as_object().unwrap().len(),
        2,
        "only files 2 and 3 counted"
    );
}

#[test]
fn a_changed_file_is_counted_again_and_a_spoiled_own_file_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = many_files(tmp.path());
    let bank = tmp.path().join("bank");
    run_ok(&ds, &bank, &["--partition", "0/3"]);
    let before = table(&bank);
    // File 4 loses its second episode: another size, so it is counted again (and
    // shardLengths then disagrees with it: refused, naming the file).
    let f4 = ds.join(shard_name(4));
    let bytes = std::fs::read(&f4).unwrap();
    let mut cur = std::io::Cursor::new(&bytes[..]);
    let at = tfrecord::scan(&mut cur, bytes.len() as u64).unwrap();
    std::fs::write(&f4, &bytes[..(at[1].offset as usize)]).unwrap();
    let f = flags(&["--partition", "1/3"]);
    let refs: Vec<&str> = f.iter().map(String::as_str).collect();
    let run = generate(&ds, &bank, &refs);
    run.expect_code(1);
    assert!(
        run.stderr
            .contains("holds 1 records; dataset_info.json's shardLengths says 2")
            && run.stderr.contains(&shard_name(4)),
        "{}",
        run.stderr
    );
    // Put back (new time): counted again, the table updated with the same records.
    std::fs::write(&f4, &bytes).unwrap();
    run_ok(&ds, &bank, &["--partition", "1/3"]);
    let after = table(&bank);
    assert_ne!(
        before["files"][shard_name(4)]["modified_ns"],
        after["files"][shard_name(4)]["modified_ns"]
    );
    assert_eq!(
        before["files"][shard_name(4)]["records"],
        after["files"][shard_name(4)]["records"]
    );
    // A task's own file spoiled behind the table's back is refused when it is read: one line
    // naming the file, exit 1, no shard of the range written.
    spoil_keeping_size_and_time(&ds.join(shard_name(5)));
    let f = flags(&["--partition", "2/3"]);
    let refs: Vec<&str> = f.iter().map(String::as_str).collect();
    let run = generate(&ds, &bank, &refs);
    run.expect_code(1);
    let errors: Vec<&str> = run
        .stderr_lines()
        .into_iter()
        .filter(|l| l.starts_with("viewbank: error:"))
        .collect();
    assert_eq!(errors.len(), 1, "{}", run.stderr);
    assert!(errors[0].contains(&shard_name(5)), "{errors:?}");
    assert!(
        !shard_names(&bank).contains(&"shard-00005.safetensors".to_string()),
        "no shard of the failed range"
    );
}

//! Resume and merging: a second identical run keeps shards, missing and truncated shards are
//! remade, another config is refused unless `--overwrite`, a killed run resumes, and `index`
//! rebuilds (or refuses) `index.json`.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use std::ffi::OsStr;
use std::path::Path;

const SHARD0: &str = "shard-00000.safetensors";

fn mtime(path: &Path) -> std::time::SystemTime {
    std::fs::metadata(path).unwrap().modified().unwrap()
}

#[test]
fn a_second_identical_run_keeps_the_shards() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    generate_ok(&fixtures(), &bank, &["--frames-per-shard", "2", "--quiet"]);
    let before = bank_bytes(&bank);
    let times: Vec<_> = shard_names(&bank)
        .iter()
        .map(|n| mtime(&bank.join(n)))
        .collect();
    std::thread::sleep(std::time::Duration::from_millis(50));

    let run = generate_ok(&fixtures(), &bank, &["--frames-per-shard", "2", "--json"]);
    let s = run.json();
    assert_eq!(s["shards_kept"], 3);
    assert_eq!(s["shards_written"], 0);
    assert_eq!(s["frames_processed"], 0);
    assert_eq!(s["frames_written"], 6);
    assert_eq!(s["index_written"], true);
    for name in shard_names(&bank) {
        assert!(
            run.stderr
                .contains(&format!("{name} already complete, kept")),
            "{}",
            run.stderr
        );
    }
    let after_times: Vec<_> = shard_names(&bank)
        .iter()
        .map(|n| mtime(&bank.join(n)))
        .collect();
    assert_eq!(times, after_times, "kept shards were rewritten");
    assert_eq!(before, bank_bytes(&bank));
}

#[test]
fn resume_remakes_missing_and_truncated_shards_only() {
    let tmp = tempfile::tempdir().unwrap();
    let (full, bank) = (tmp.path().join("full"), tmp.path().join("bank"));
    generate_ok(&fixtures(), &full, &["--frames-per-shard", "2", "--quiet"]);
    copy_dir(&full, &bank);
    // A killed run: shard 1 never renamed (only its temp file), shard 2 truncated under its final
    // name (which the writer never does, but a disk might), index not yet written.
    std::fs::remove_file(bank.join("shard-00001.safetensors")).unwrap();
    std::fs::write(bank.join(".shard-00001.safetensors.tmp-999999"), b"partial").unwrap();
    let s2 = std::fs::read(bank.join("shard-00002.safetensors")).unwrap();
    std::fs::write(bank.join("shard-00002.safetensors"), &s2[..s2.len() / 2]).unwrap();
    std::fs::remove_file(bank.join("index.json")).unwrap();
    let t0 = mtime(&bank.join(SHARD0));

    let run = generate_ok(&fixtures(), &bank, &["--frames-per-shard", "2", "--json"]);
    let s = run.json();
    assert_eq!(s["shards_kept"], 1);
    assert_eq!(s["shards_written"], 2);
    assert_eq!(s["frames_processed"], 4);
    assert_eq!(mtime(&bank.join(SHARD0)), t0);
    assert_same_bank(&full, &bank);
    assert_verifies(&bank);
}

#[test]
fn a_bank_of_another_config_is_refused_unless_overwrite() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    generate_ok(&fixtures(), &bank, &["--frames-per-shard", "2", "--quiet"]);
    let before = bank_bytes(&bank);

    let run = generate(
        &fixtures(),
        &bank,
        &["--frames-per-shard", "2", "--seed", "1", "--quiet"],
    );
    run.expect_code(1);
    let lines = run.stderr_lines();
    assert_eq!(lines.len(), 1, "{lines:?}");
    assert!(lines[0].contains("--overwrite"), "{}", lines[0]);
    assert!(
        lines[0].contains("seed"),
        "the differing setting is named: {}",
        lines[0]
    );
    assert_eq!(before, bank_bytes(&bank), "a refused run changed the bank");

    // Without index.json the config is read from a shard.
    let bare = tmp.path().join("bare");
    copy_dir(&bank, &bare);
    std::fs::remove_file(bare.join("index.json")).unwrap();
    let run = generate(
        &fixtures(),
        &bare,
        &["--frames-per-shard", "2", "--views", "3", "-q"],
    );
    run.expect_code(1);
    assert!(
        run.stderr.contains("--overwrite") && run.stderr.contains("views"),
        "{}",
        run.stderr
    );

    // --overwrite replaces it, stale shards of the old layout included.
    let run = generate(
        &fixtures(),
        &bank,
        &["--seed", "1", "--overwrite", "--json"],
    );
    run.expect_code(0);
    assert_eq!(run.json()["shards_kept"], 0);
    assert_eq!(file_names(&bank), vec!["index.json", SHARD0]);
    assert_eq!(read_index(&bank)["config"]["seed"], 1);
    assert_eq!(read_index(&bank)["config"]["frames_per_shard"], 16);
    assert_verifies(&bank);
    // A different dataset is a different config too.
    let ds = copy_fixtures(tmp.path());
    let mut lines = manifest_lines(&ds);
    lines.truncate(3);
    std::fs::write(ds.join("frames.jsonl"), lines.join("\n") + "\n").unwrap();
    let run = generate(&ds, &bank, &["--seed", "1", "-q"]);
    run.expect_code(1);
    assert!(run.stderr.contains("dataset_blake3"), "{}", run.stderr);
    // --overwrite with the same config rebuilds every shard too (issue #12: it used to keep
    // them, stale inputs included).
    let run = generate(
        &fixtures(),
        &bank,
        &["--seed", "1", "--overwrite", "--json"],
    );
    run.expect_code(0);
    assert_eq!(run.json()["shards_kept"], 0);
    assert_eq!(run.json()["shards_written"], 1);
}

#[test]
fn a_killed_run_leaves_only_complete_shards_and_resumes() {
    // Large views so the run takes a while; it is killed (SIGKILL) part-way. Whatever is under a
    // final shard name must be complete; running again finishes the bank exactly.
    let tmp = tempfile::tempdir().unwrap();
    let flags = [
        "--resize",
        "640x480",
        "--min-coverage",
        "0",
        "--frames-per-shard",
        "1",
        "--quiet",
    ];
    let bank = tmp.path().join("bank");
    for delay_ms in [300u64, 600, 900] {
        let mut child = std::process::Command::new(BIN)
            .arg("generate")
            .arg(fixtures())
            .arg("--out")
            .arg(&bank)
            .args(flags)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(std::time::Duration::from_millis(delay_ms));
        let _ = child.kill();
        child.wait().unwrap();
        for name in shard_names(&bank) {
            Shard::open(&bank.join(name)); // panics on a truncated shard
        }
    }
    generate_ok(&fixtures(), &bank, &flags);
    let clean = tmp.path().join("clean");
    generate_ok(&fixtures(), &clean, &flags);
    assert_same_bank(&clean, &bank);
}

#[test]
fn index_rebuilds_the_same_index_json() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    generate_ok(&fixtures(), &bank, &["--frames-per-shard", "2", "--quiet"]);
    let original = std::fs::read(bank.join("index.json")).unwrap();
    std::fs::remove_file(bank.join("index.json")).unwrap();
    let run = viewbank([OsStr::new("index"), bank.as_os_str()]);
    run.expect_code(0);
    assert!(run.stderr.contains("indexed 3 shards"), "{}", run.stderr);
    assert_eq!(std::fs::read(bank.join("index.json")).unwrap(), original);
    assert_no_temp_files(&bank);
    let quiet = viewbank([OsStr::new("index"), bank.as_os_str(), OsStr::new("--quiet")]);
    quiet.expect_code(0);
    assert_eq!(quiet.stderr, "");

    // An incomplete bank is refused unless --allow-partial.
    std::fs::remove_file(bank.join("shard-00001.safetensors")).unwrap();
    let run = viewbank([OsStr::new("index"), bank.as_os_str()]);
    run.expect_code(1);
    assert!(
        run.stderr.contains("shard-00001.safetensors"),
        "{}",
        run.stderr
    );
    assert_eq!(std::fs::read(bank.join("index.json")).unwrap(), original);
    viewbank([
        OsStr::new("index"),
        bank.as_os_str(),
        OsStr::new("--allow-partial"),
    ])
    .expect_code(0);
    assert_eq!(read_index(&bank)["shards"].as_array().unwrap().len(), 2);
    // verify then reports the missing shard.
    let run = viewbank([OsStr::new("verify"), bank.as_os_str()]);
    run.expect_code(1);
    // Not a bank at all.
    let empty = tmp.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    viewbank([OsStr::new("index"), empty.as_os_str()]).expect_code(1);
    viewbank([OsStr::new("verify"), empty.as_os_str()]).expect_code(1);
    viewbank([OsStr::new("inspect"), empty.as_os_str()]).expect_code(1);
}

#[test]
fn index_refuses_shards_of_mixed_configs() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    generate_ok(&fixtures(), &a, &["-q", "--frames-per-shard", "2"]);
    generate_ok(
        &fixtures(),
        &b,
        &["-q", "--frames-per-shard", "2", "--seed", "1"],
    );
    std::fs::copy(
        b.join("shard-00001.safetensors"),
        a.join("shard-00001.safetensors"),
    )
    .unwrap();
    let run = viewbank([OsStr::new("index"), a.as_os_str()]);
    run.expect_code(1);
    assert!(
        run.stderr.contains("shard-00001.safetensors") && run.stderr.contains("seed"),
        "{}",
        run.stderr
    );
    // A shard beyond the manifest's range.
    let c = tmp.path().join("c");
    copy_dir(&b, &c);
    std::fs::copy(
        c.join("shard-00002.safetensors"),
        c.join("shard-00007.safetensors"),
    )
    .unwrap();
    let run = viewbank([OsStr::new("index"), c.as_os_str()]);
    run.expect_code(1);
    assert!(
        run.stderr.contains("shard-00007.safetensors"),
        "{}",
        run.stderr
    );
}

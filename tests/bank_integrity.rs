//! Part of issue #12 (the bank's trust boundary): the cases of its list that this round
//! handles, each failing on the main before it.
//! - 3: a shard copied over another is refused by `index` (a shard's frame range comes from its
//!   file name and the config, not from its own metadata);
//! - 4: non-finite or absurd calibration is refused when the dataset loads;
//! - 8: `index.json` names only the bank's own shard files;
//! - 4 (verify's side): a non-finite value in any float tensor fails `verify`;
//! - 1: frame paths that resolve outside the dataset (a symlink, `..` after a linked directory)
//!   are refused, and only regular files are read (a FIFO is an error, not a hang).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use serde_json::json;
use std::ffi::OsStr;

#[test]
fn issue12_a_shard_copied_over_another_never_indexes() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    generate_ok(&fixtures(), &bank, &["--frames-per-shard", "2", "--quiet"]);
    std::fs::copy(
        bank.join("shard-00000.safetensors"),
        bank.join("shard-00001.safetensors"),
    )
    .unwrap();
    let run = viewbank([OsStr::new("index"), bank.as_os_str()]);
    run.expect_code(1);
    assert!(
        run.stderr.contains("shard-00001.safetensors")
            && run.stderr.contains("must start at frame 2"),
        "{}",
        run.stderr
    );
    // The old index.json still describes the real shard 1, and verify says it changed.
    let run = viewbank([OsStr::new("verify"), bank.as_os_str()]);
    assert_ne!(run.code, 0, "{}", run.stdout);
}

#[test]
fn issue12_index_json_names_only_the_banks_own_shards() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    generate_ok(&fixtures(), &bank, &["--quiet"]);
    let path = bank.join("index.json");
    let mut index = read_index(&bank);
    index["shards"][0]["file"] = json!("/etc/hostname");
    std::fs::write(&path, serde_json::to_string_pretty(&index).unwrap()).unwrap();
    for cmd in ["verify", "inspect"] {
        let run = viewbank([OsStr::new(cmd), bank.as_os_str()]);
        run.expect_code(1);
        assert!(
            run.stderr.contains("/etc/hostname") && run.stderr.contains("index.json"),
            "{cmd}: {}",
            run.stderr
        );
    }
}

#[test]
fn issue12_absurd_calibration_is_refused_at_load() {
    for (what, edit) in [
        (
            "translation",
            Box::new(|c: &mut serde_json::Map<String, serde_json::Value>| {
                c["robot_from_cam"]["translation"][0] = json!(1.7e308);
            }) as Box<dyn Fn(&mut serde_json::Map<String, serde_json::Value>)>,
        ),
        (
            "focal",
            Box::new(|c: &mut serde_json::Map<String, serde_json::Value>| {
                c["K"][0][0] = json!(1e8);
            }),
        ),
    ] {
        let tmp = tempfile::tempdir().unwrap();
        let ds = copy_fixtures(tmp.path());
        let cams = read_cameras(&ds);
        let name = cams.keys().next().unwrap().clone();
        edit_camera(&ds, &name, |c| edit(c));
        let bank = tmp.path().join("bank");
        let run = generate(&ds, &bank, &["--quiet"]);
        run.expect_code(1);
        let lines: Vec<&str> = run.stderr.lines().collect();
        assert_eq!(lines.len(), 1, "{what}: {lines:?}");
        assert!(
            lines[0].contains(&name) && lines[0].contains("cameras.json"),
            "{what}: {}",
            lines[0]
        );
        assert!(!bank.join("shard-00000.safetensors").exists(), "{what}");
    }
}

/// A dataset of `n` frames reusing the fixture's images (distinct ids, so distinct views).
fn many_frames(dir: &std::path::Path, n: usize) -> std::path::PathBuf {
    let ds = copy_fixtures(dir);
    let frames = read_manifest(&ds);
    let many: Vec<_> = (0..n)
        .map(|i| {
            let mut f = frames[i % frames.len()].clone();
            f.insert("id".into(), json!(format!("copy{i:04}")));
            f
        })
        .collect();
    write_manifest(&ds, &many);
    ds
}

#[test]
fn issue12_shards_waiting_to_sync_are_bounded_not_open_files() {
    // One shard per frame under a small descriptor limit: with an unbounded queue of shards
    // waiting for fsync, each holding its file open, a fast writer runs out of descriptors.
    let tmp = tempfile::tempdir().unwrap();
    let ds = many_frames(tmp.path(), 300);
    let bank = tmp.path().join("bank");
    let script = format!(
        "ulimit -n 16 && exec '{}' generate '{}' --out '{}' --frames-per-shard 1 --views 2 --resize 32x24 --quiet",
        BIN,
        ds.display(),
        bank.display()
    );
    let out = std::process::Command::new("sh")
        .args(["-c", &script])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(shard_names(&bank).len(), 300);
    assert_verifies(&bank);
}

#[test]
fn issue12_small_cases_of_item_10() {
    // A UTF-8 byte-order mark before cameras.json and frames.jsonl is not an error, and the
    // bank is the one made from the same files without it (bar the dataset digest).
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_fixtures(tmp.path());
    for f in ["cameras.json", "frames.jsonl"] {
        let bytes = std::fs::read(ds.join(f)).unwrap();
        std::fs::write(ds.join(f), [b"\xef\xbb\xbf".as_slice(), &bytes].concat()).unwrap();
    }
    let bank = tmp.path().join("bom");
    generate_ok(&ds, &bank, &["--quiet"]);
    assert_verifies(&bank);

    // A camera wider than the cap says what the cap is.
    let ds = copy_fixtures(&tmp.path().join("wide"));
    edit_camera(&ds, "front", |c| {
        c["width"] = json!(100_000);
    });
    let run = generate(&ds, &tmp.path().join("wide-bank"), &["--quiet"]);
    run.expect_code(1);
    assert!(run.stderr.contains("1..=65535"), "{}", run.stderr);

    // A wrong `views` in index.json does not verify.
    let mut index = read_index(&bank);
    index["views"] = json!(9);
    std::fs::write(
        bank.join("index.json"),
        serde_json::to_string_pretty(&index).unwrap(),
    )
    .unwrap();
    let run = viewbank([OsStr::new("verify"), bank.as_os_str()]);
    assert_ne!(run.code, 0);
    assert!(
        format!("{}{}", run.stdout, run.stderr).contains("views is 9"),
        "{}{}",
        run.stdout,
        run.stderr
    );
}

#[test]
fn issue12_paths_resolving_outside_the_dataset_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_fixtures(tmp.path());
    let outside = tmp.path().join("outside");
    std::fs::create_dir_all(outside.join("dir")).unwrap();
    std::fs::copy(ds.join("rgb/ep0_000.png"), outside.join("secret.png")).unwrap();
    // A symlinked file, and `..` after a symlinked directory (textually inside the dataset).
    std::os::unix::fs::symlink(outside.join("secret.png"), ds.join("rgb/evil.png")).unwrap();
    std::os::unix::fs::symlink(outside.join("dir"), ds.join("lnk")).unwrap();
    for rel in ["rgb/evil.png", "lnk/../secret.png"] {
        edit_frame(&ds, 0, |f| {
            f.insert("image".into(), json!(rel));
        });
        let out = tmp.path().join("bank");
        let run = generate(&ds, &out, &["--quiet"]);
        run.expect_code(1);
        assert_eq!(run.stderr_lines().len(), 1, "{}", run.stderr);
        assert!(
            run.stderr.contains("ep0/000")
                && run.stderr.contains("secret.png")
                && run.stderr.contains("outside the dataset directory"),
            "{rel}: {}",
            run.stderr
        );
        assert!(shard_names(&out).is_empty());
    }
    // A symlink that stays inside the dataset is fine.
    std::os::unix::fs::symlink(ds.join("rgb/ep0_000.png"), ds.join("rgb/alias.png")).unwrap();
    edit_frame(&ds, 0, |f| {
        f.insert("image".into(), json!("rgb/alias.png"));
    });
    generate_ok(&ds, &tmp.path().join("ok"), &["--quiet"]);
}

#[test]
fn issue12_fifos_and_directories_are_not_read() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_fixtures(tmp.path());
    let fifo = ds.join("rgb/fifo.png");
    assert!(
        std::process::Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .unwrap()
            .success()
    );
    std::fs::create_dir(ds.join("rgb/dir.png")).unwrap();
    for (rel, what) in [("rgb/fifo.png", "FIFO"), ("rgb/dir.png", "directory")] {
        edit_frame(&ds, 1, |f| {
            f.insert("image".into(), json!(rel));
        });
        let run = generate(&ds, &tmp.path().join("bank"), &["--quiet"]);
        run.expect_code(1);
        assert!(
            run.stderr.contains("not a regular file") && run.stderr.contains(what),
            "{rel}: {}",
            run.stderr
        );
    }
    // The manifest itself as a FIFO: an error at once, not a wait for a writer.
    let ds2 = copy_fixtures(&tmp.path().join("second"));
    std::fs::remove_file(ds2.join("frames.jsonl")).unwrap();
    assert!(
        std::process::Command::new("mkfifo")
            .arg(ds2.join("frames.jsonl"))
            .status()
            .unwrap()
            .success()
    );
    let run = generate(&ds2, &tmp.path().join("bank2"), &["--quiet"]);
    run.expect_code(1);
    assert!(run.stderr.contains("not a regular file"), "{}", run.stderr);
}

/// Issue #12 item 4, verify's side: a NaN anywhere in a float tensor fails verify, naming the
/// frame and the tensor (NaN compares false in the other checks, so they alone let it pass).
#[test]
fn issue12_non_finite_values_in_a_bank_fail_verify() {
    for (tensor, frame, offset_in_frame, id) in [
        ("cam_k_from_robot", 2usize, 3usize, "ep0/002"),
        ("state", 4, 1, "ep1/001"),
    ] {
        let tmp = tempfile::tempdir().unwrap();
        let bank = tmp.path().join("bank");
        generate_ok(&fixtures(), &bank, &["--quiet"]);
        let path = bank.join("shard-00000.safetensors");
        let shard = Shard::open(&path);
        let (a, b) = shard.header.tensors[tensor].data_offsets;
        let start = shard.header.data_start as usize + a;
        let dtype = shard.dtype(tensor);
        let size = if dtype == "F64" { 8 } else { 4 };
        let per_frame = (b - a) / 6;
        let at = start + frame * per_frame + offset_in_frame * size;
        let mut bytes = shard.bytes.clone();
        if size == 8 {
            bytes[at..at + 8].copy_from_slice(&f64::NAN.to_le_bytes());
        } else {
            bytes[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        }
        std::fs::write(&path, &bytes).unwrap();
        let mut index = read_index(&bank);
        index["shards"][0]["blake3"] = viewbank::bank::index::file_blake3(&path).unwrap().into();
        std::fs::write(
            bank.join("index.json"),
            serde_json::to_string_pretty(&index).unwrap(),
        )
        .unwrap();
        let run = viewbank([OsStr::new("verify"), bank.as_os_str()]);
        run.expect_code(1);
        assert!(
            run.stderr
                .contains(&format!("frame {id}: {tensor} holds a non-finite value")),
            "{tensor}: {}",
            run.stderr
        );
    }
}

/// Issue #12 item 10: MoGe-only flags with depth-file geometry are usage errors, not ignored.
#[test]
fn issue12_model_flags_without_a_model_are_usage_errors() {
    let tmp = tempfile::tempdir().unwrap();
    for flags in [
        ["--edge-rtol", "-0.5"],
        ["--edge-rtol", "0.2"],
        ["--model-max-side", "64"],
        ["--num-tokens", "1200"],
    ] {
        let out = tmp.path().join("bank");
        let run = generate(&fixtures(), &out, &flags);
        run.expect_code(2);
        assert!(
            run.stderr.contains(flags[0]) && run.stderr.contains("--model"),
            "{flags:?}: {}",
            run.stderr
        );
        assert!(shard_names(&out).is_empty());
    }
}

/// Issue #12 item 10: rerunning a complete bank writes nothing (so it works on a read-only
/// mount): index.json keeps its inode instead of being replaced by an identical copy.
#[test]
fn issue12_a_complete_rerun_does_not_rewrite_index_json() {
    use std::os::unix::fs::MetadataExt;
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    generate_ok(&fixtures(), &bank, &["--quiet"]);
    let before = std::fs::metadata(bank.join("index.json")).unwrap().ino();
    let run = generate_ok(&fixtures(), &bank, &["--quiet", "--json"]);
    assert_eq!(run.json()["shards_kept"], 1);
    assert_eq!(
        std::fs::metadata(bank.join("index.json")).unwrap().ino(),
        before
    );
    viewbank([OsStr::new("index"), bank.as_os_str(), OsStr::new("-q")]).expect_code(0);
    assert_eq!(
        std::fs::metadata(bank.join("index.json")).unwrap().ino(),
        before
    );
}

/// A PNG whose header claims `w`×`h` (IHDR only, no pixel data): a few dozen bytes.
fn png_claiming(w: u32, h: u32) -> Vec<u8> {
    fn crc32(bytes: &[u8]) -> u32 {
        let mut c = 0xffff_ffffu32;
        for &b in bytes {
            c ^= u32::from(b);
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    0xedb8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
            }
        }
        !c
    }
    let chunk = |kind: &[u8], data: &[u8]| {
        let mut out = (data.len() as u32).to_be_bytes().to_vec();
        let mut body = kind.to_vec();
        body.extend_from_slice(data);
        out.extend_from_slice(&body);
        out.extend_from_slice(&crc32(&body).to_be_bytes());
        out
    };
    let mut ihdr = w.to_be_bytes().to_vec();
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]); // 8-bit RGB
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    png.extend(chunk(b"IHDR", &ihdr));
    png.extend(chunk(
        b"IDAT",
        &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01],
    ));
    png.extend(chunk(b"IEND", &[]));
    png
}

/// Issue #12 item 7: an image that claims more pixels than its camera has is refused from its
/// header, before decoding; `--threads` beyond any machine is a usage error.
#[test]
fn issue12_images_larger_than_their_camera_are_refused_before_decoding() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_fixtures(tmp.path());
    std::fs::write(ds.join("rgb/ep0_001.png"), png_claiming(12000, 12000)).unwrap();
    let out = tmp.path().join("bank");
    let run = generate(&ds, &out, &["--quiet"]);
    run.expect_code(1);
    assert!(
        run.stderr.contains("ep0/001")
            && run.stderr.contains("12000x12000")
            && run.stderr.contains("96x72"),
        "{}",
        run.stderr
    );
    let run = generate(&fixtures(), &out, &["--threads", "100000"]);
    run.expect_code(2);
    assert!(run.stderr.contains("--threads"), "{}", run.stderr);
}

/// Issue #12 item 9: a second `generate` of the same partition (or `index` while one writes
/// index.json) exits 1 at once naming the holder's pid, instead of deleting the other's
/// temporary files; other partitions work side by side; the lock file goes with the run.
#[test]
fn issue12_a_second_writer_of_the_same_partition_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    std::fs::create_dir_all(&bank).unwrap();
    // Hold partition 0/2's lock as a running generate would.
    let held = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(true)
        .open(bank.join(".lock-0-of-2"))
        .unwrap();
    held.try_lock().unwrap();
    std::fs::write(bank.join(".lock-0-of-2"), "4242\n").unwrap();
    let args = ["--quiet", "--frames-per-shard", "2"];
    let run = generate(
        &fixtures(),
        &bank,
        &[&args[..], &["--partition", "0/2"]].concat(),
    );
    run.expect_code(1);
    assert!(
        run.stderr.contains("another viewbank process (pid 4242)")
            && run.stderr.contains("partition 0/2"),
        "{}",
        run.stderr
    );
    assert!(shard_names(&bank).is_empty());
    // Partition 1/2 is not blocked, and leaves no lock file behind.
    generate(
        &fixtures(),
        &bank,
        &[&args[..], &["--partition", "1/2"]].concat(),
    )
    .expect_code(0);
    assert_eq!(
        shard_names(&bank),
        ["shard-00001.safetensors", "shard-00002.safetensors"]
    );
    assert!(!bank.join(".lock-1-of-2").exists());
    drop(held);
    // The stale lock file of a dead holder is taken over; index takes its own lock.
    generate(
        &fixtures(),
        &bank,
        &[&args[..], &["--partition", "0/2"]].concat(),
    )
    .expect_code(0);
    let index_lock = std::fs::File::create(bank.join(".lock-index")).unwrap();
    index_lock.try_lock().unwrap();
    let run = viewbank([OsStr::new("index"), bank.as_os_str()]);
    run.expect_code(1);
    assert!(run.stderr.contains("index.json"), "{}", run.stderr);
    drop(index_lock);
    viewbank([OsStr::new("index"), bank.as_os_str(), OsStr::new("-q")]).expect_code(0);
    assert_no_temp_files(&bank);
}

/// Issue #12 item 7: a FIFO under a shard's name makes verify, inspect and index fail at once
/// (regular files only), not wait forever for a writer.
#[test]
fn issue12_a_fifo_as_a_shard_is_an_error_not_a_hang() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    generate_ok(&fixtures(), &bank, &["--quiet"]);
    let shard = bank.join("shard-00000.safetensors");
    std::fs::remove_file(&shard).unwrap();
    assert!(
        std::process::Command::new("mkfifo")
            .arg(&shard)
            .status()
            .unwrap()
            .success()
    );
    for cmd in ["verify", "inspect", "index"] {
        let mut child = std::process::Command::new(BIN)
            .args([cmd, bank.to_str().unwrap()])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
        let status = loop {
            if let Some(s) = child.try_wait().unwrap() {
                break s;
            }
            if std::time::Instant::now() > deadline {
                child.kill().unwrap();
                panic!("`viewbank {cmd}` hangs on a FIFO shard");
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        };
        let mut err = String::new();
        std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err).unwrap();
        assert_eq!(status.code(), Some(1), "{cmd}: {err}");
        assert!(err.contains("not a regular file"), "{cmd}: {err}");
    }
}

/// Issue #12 item 10: `--strict-manifest` refuses a key given twice (JSON parsers keep the last
/// value silently), in frames.jsonl and in cameras.json; without it the last value is used.
#[test]
fn issue12_strict_manifest_refuses_repeated_keys() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_fixtures(tmp.path());
    let mut lines = manifest_lines(&ds);
    lines[2] = lines[2].replacen("{", "{\"camera\": \"side\", ", 1);
    std::fs::write(ds.join("frames.jsonl"), lines.join("\n") + "\n").unwrap();
    let run = generate(
        &ds,
        &tmp.path().join("a"),
        &["--quiet", "--strict-manifest"],
    );
    run.expect_code(1);
    assert!(
        run.stderr.contains("line 3") && run.stderr.contains("`camera` appears twice"),
        "{}",
        run.stderr
    );
    generate_ok(&ds, &tmp.path().join("b"), &["--quiet"]);
    let ds2 = copy_fixtures(&tmp.path().join("second"));
    let text = std::fs::read_to_string(ds2.join("cameras.json")).unwrap();
    let front = text.find("\"front\"").unwrap();
    let repeated = format!(
        "{{\"front\": {{}}, {}",
        &text[text.find('{').unwrap() + 1..]
    );
    assert!(front > 0);
    std::fs::write(ds2.join("cameras.json"), repeated).unwrap();
    let run = generate(
        &ds2,
        &tmp.path().join("c"),
        &["--quiet", "--strict-manifest"],
    );
    run.expect_code(1);
    assert!(
        run.stderr.contains("camera `front` is defined twice"),
        "{}",
        run.stderr
    );
}

/// Issue #12 item 4 (index.json's side): a NaN coverage is refused by `index` (it used to be
/// written as `"mean": null`), and a non-finite statistic in `index.json` fails `verify` with
/// one line saying which.
#[test]
fn issue12_non_finite_statistics_never_reach_or_pass_index_json() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    generate_ok(&fixtures(), &bank, &["--quiet"]);
    let mut index = read_index(&bank);
    index["coverage"]["mean"] = serde_json::Value::Null;
    std::fs::write(
        bank.join("index.json"),
        serde_json::to_string_pretty(&index).unwrap(),
    )
    .unwrap();
    let run = viewbank([OsStr::new("verify"), bank.as_os_str()]);
    run.expect_code(1);
    assert!(
        run.stderr
            .contains("coverage.mean is null, expected a finite number")
            && run.stderr.contains("index.json"),
        "{}",
        run.stderr
    );

    let path = bank.join("shard-00000.safetensors");
    let shard = Shard::open(&path);
    let (a, _) = shard.header.tensors["coverage"].data_offsets;
    let at = shard.header.data_start as usize + a + 4 * 5; // frame 0, view 5 (of 10)
    let mut bytes = shard.bytes.clone();
    bytes[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    std::fs::write(&path, &bytes).unwrap();
    let run = viewbank([OsStr::new("index"), bank.as_os_str()]);
    run.expect_code(1);
    assert!(
        run.stderr.contains("shard-00000.safetensors")
            && run
                .stderr
                .contains("coverage of frame ep0/000 view 5 is NaN"),
        "{}",
        run.stderr
    );
}

/// Issue #12 item 6: a frame whose metadata would not fit its share of the shard header fails
/// (`metadata too large`, exit 3) instead of making a shard its own reader refuses; an id too
/// long to be recorded even as failed is an error before any work.
#[test]
fn issue12_oversize_frame_metadata_fails_that_frame_not_the_shard() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_fixtures(tmp.path());
    // 16 frames a shard (the default) leave each frame about 6 MB of the 100 MB header.
    let big = "x".repeat(7_000_000);
    edit_frame(&ds, 2, |f| {
        f.insert("instruction".into(), json!(big));
    });
    let bank = tmp.path().join("bank");
    let run = generate(&ds, &bank, &["--json", "--quiet"]);
    run.expect_code(3);
    let summary = run.json();
    assert_eq!(summary["frames_failed"], 1);
    assert_eq!(summary["failed"][0]["id"], "ep0/002");
    assert_eq!(summary["failed"][0]["reason"], "metadata too large");
    assert_no_temp_files(&bank);
    assert_verifies(&bank);
    // With one frame a shard the same instruction fits and is stored.
    let bank1 = tmp.path().join("bank1");
    let summary = generate_ok(
        &ds,
        &bank1,
        &["--frames-per-shard", "1", "--json", "--quiet"],
    )
    .json();
    assert_eq!(summary["frames_failed"], 0);
    assert_eq!(
        Shard::of(&bank1, 2).meta_json("instructions")[0]
            .as_str()
            .map(str::len),
        Some(7_000_000)
    );
    assert_verifies(&bank1);

    // An id that could not even be recorded as failed.
    let ds2 = copy_fixtures(&tmp.path().join("second"));
    let long_id = "i".repeat(200_000);
    edit_frame(&ds2, 0, |f| {
        f.insert("id".into(), json!(long_id));
    });
    let bank2 = tmp.path().join("bank2");
    let run = generate(&ds2, &bank2, &["--frames-per-shard", "1000", "--quiet"]);
    run.expect_code(1);
    assert!(
        run.stderr.contains("its id is 200000 bytes")
            && run.stderr.contains("--frames-per-shard 1000"),
        "{}",
        run.stderr
    );
    assert!(shard_names(&bank2).is_empty());
}

/// A `.npy` header (version 1.0) claiming `shape`, followed by `data` bytes.
fn npy_claiming(shape: &str, data: usize) -> Vec<u8> {
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape}, }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend((header.len() as u16).to_le_bytes());
    out.extend(header.as_bytes());
    out.extend(std::iter::repeat_n(0u8, data));
    out
}

/// Issue #12 item 7: depth files are checked from their header before their data is read or
/// decoded: a `.npy` claiming more than its camera, one whose shape overflows, one whose length
/// disagrees with its shape, and a depth PNG claiming 12000×12000.
#[test]
fn issue12_depth_files_are_checked_from_their_header() {
    let cases: [(&str, Vec<u8>, &str); 4] = [
        (
            "depth/ep1_000.npy",
            npy_claiming("(100000, 100000)", 64),
            "array of shape (100000, 100000) is 100000x100000 (WxH), larger than its camera's 96x72",
        ),
        (
            "depth/ep1_000.npy",
            npy_claiming("(18446744073709551615, 2)", 64),
            "is too large (its size overflows)",
        ),
        (
            "depth/ep1_000.npy",
            npy_claiming("(72, 96)", 100),
            "shape (72, 96) needs",
        ),
        (
            "depth/ep0_001.png",
            png_claiming(12000, 12000),
            "larger than its camera's 96x72 (refused before decoding)",
        ),
    ];
    for (file, bytes, expected) in cases {
        let tmp = tempfile::tempdir().unwrap();
        let ds = copy_fixtures(tmp.path());
        std::fs::write(ds.join(file), bytes).unwrap();
        let out = tmp.path().join("bank");
        let run = generate(&ds, &out, &["--quiet"]);
        run.expect_code(1);
        assert!(
            run.stderr.contains(expected) && run.stderr.contains(file),
            "{file}: {}",
            run.stderr
        );
        assert!(shard_names(&out).is_empty());
    }
}

/// Issue #12 item 7: settings whose buffers cannot be allocated (`--resize 16384x16384` under
/// an address-space limit) are a one-line error (exit 1, what and how much), not an abort.
#[test]
fn issue12_running_out_of_memory_is_an_error_not_an_abort() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("bank");
    let script = format!(
        "ulimit -v 3000000 && exec '{}' generate '{}' --out '{}' --resize 16384x16384 --quiet",
        env!("CARGO_BIN_EXE_viewbank"),
        fixtures().display(),
        out.display()
    );
    let run = std::process::Command::new("sh")
        .arg("-c")
        .arg(&script)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("out of memory: cannot allocate") && stderr.contains("16384x16384"),
        "{stderr}"
    );
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    assert!(shard_names(&out).is_empty());
}

/// A tmpfs of `kb` KiB mounted on a fresh directory, unmounted when dropped.
struct Tmpfs(std::path::PathBuf, #[allow(dead_code)] tempfile::TempDir);

impl Tmpfs {
    fn mount(kb: u64) -> Tmpfs {
        let dir = tempfile::tempdir().unwrap();
        let at = dir.path().join("fs");
        std::fs::create_dir(&at).unwrap();
        let ok = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={kb}k"), "tmpfs"])
            .arg(&at)
            .status()
            .unwrap();
        assert!(ok.success(), "mount tmpfs (the test runs as root)");
        Tmpfs(at, dir)
    }

    fn resize(&self, kb: u64) {
        let ok = std::process::Command::new("mount")
            .args(["-o", &format!("remount,size={kb}k")])
            .arg(&self.0)
            .status()
            .unwrap();
        assert!(ok.success());
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount").arg(&self.0).status();
    }
}

fn is_root() -> bool {
    std::process::Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|o| o.stdout.trim_ascii() == b"0")
}

/// Issue #12 item 10: a disk that fills up at any point of a run (a shard's data, its last
/// buffered bytes, `index.json`) leaves no temporary file and nothing broken under a final
/// name, says so in one line, and the same command finishes the bank once there is room.
/// Needs root for tmpfs (CI runs as root).
#[test]
fn issue12_enospc_leaves_no_temp_file_and_resumes() {
    if !is_root() {
        eprintln!("not root: tmpfs cannot be mounted here; CI runs this test as root");
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let reference = tmp.path().join("reference");
    let args = ["--frames-per-shard", "2", "--quiet"];
    generate_ok(&fixtures(), &reference, &args);
    // Shards are ~600 KiB each; these sizes stop the run in each shard, in the last
    // buffered bytes of shard 2, and in index.json.
    let mut sizes: Vec<u64> = vec![200, 700, 1200];
    sizes.extend((1736..=1800).step_by(8));
    let mut failures = 0;
    for kb in sizes {
        let fs = Tmpfs::mount(kb);
        let bank = fs.0.join("bank");
        let run = generate(&fixtures(), &bank, &args);
        assert_no_temp_files(&bank);
        match run.code {
            0 => assert_same_bank(&reference, &bank),
            1 => {
                failures += 1;
                assert!(
                    run.stderr.contains("No space left on device")
                        && run.stderr.trim().lines().count() == 1
                        && run.stderr.matches("os error 28").count() == 1,
                    "{kb} KiB: {}",
                    run.stderr
                );
                for name in shard_names(&bank) {
                    Shard::open(&bank.join(name)); // complete, or it would not parse
                }
                fs.resize(4096);
                generate_ok(&fixtures(), &bank, &args);
                assert_same_bank(&reference, &bank);
            }
            c => panic!("{kb} KiB: exit {c}: {}", run.stderr),
        }
    }
    assert!(failures >= 5, "the sizes must make runs fail ({failures})");
}

/// Issue #12 item 3: a frame id in two shards (a shard's metadata edited, same length) is
/// refused by `index`, and `verify` finds a manifest frame that is both written and failed.
#[test]
fn issue12_doubled_frames_never_index_or_verify() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    generate_ok(&fixtures(), &bank, &["--frames-per-shard", "2", "--quiet"]);
    let good_index = std::fs::read(bank.join("index.json")).unwrap();

    let mut index = read_index(&bank);
    index["failed"] = json!([{"id": "ep0/001", "frame_index": 1, "reason": "coverage"}]);
    index["manifest_frames"] = json!(7);
    std::fs::write(
        bank.join("index.json"),
        serde_json::to_string_pretty(&index).unwrap(),
    )
    .unwrap();
    let run = viewbank([OsStr::new("verify"), bank.as_os_str()]);
    run.expect_code(1);
    assert!(
        run.stdout.contains("manifest frame 1 is in the bank twice")
            || run.stderr.contains("manifest frame 1 is in the bank twice"),
        "{}{}",
        run.stdout,
        run.stderr
    );
    std::fs::write(bank.join("index.json"), good_index).unwrap();

    let path = bank.join("shard-00001.safetensors");
    let mut bytes = std::fs::read(&path).unwrap();
    let at = bytes
        .windows(9)
        .position(|w| w == b"ep0/002\\\"")
        .expect("shard 1 names ep0/002");
    bytes[at..at + 7].copy_from_slice(b"ep0/000");
    std::fs::write(&path, &bytes).unwrap();
    let run = viewbank([OsStr::new("index"), bank.as_os_str()]);
    run.expect_code(1);
    assert!(
        run.stderr
            .contains("frame id ep0/000 is also in shard-00000.safetensors"),
        "{}",
        run.stderr
    );
}

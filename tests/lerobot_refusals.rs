//! Issue #23: LeRobot datasets that lie — episode lengths, index ranges and video spans that
//! disagree with the data, paths that leave the dataset, FIFOs in place of metadata, duplicated
//! rows, oversized images — are refused before any work, in one line naming the file, the
//! episode or frame and what was expected, with nothing left under a final name. Each case
//! edits a copy of the fixtures lerobot itself wrote (`fixtures/lerobot/{v21,v30}`).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::pq;
use common::*;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

const FRONT: &str = "observation.images.front";
const SIDE: &str = "observation.images.side";
const IMG: usize = 72 * 96 * 3;

fn lerobot_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/lerobot")
}

/// A copy of fixture `version` (`v21`, `v30`) in `tmp/ds`.
fn copy_ds(tmp: &Path, version: &str) -> PathBuf {
    let ds = tmp.join("ds");
    copy_dir(&lerobot_dir().join(version), &ds);
    ds
}

fn args(extra: &[&str]) -> Vec<String> {
    let mut a: Vec<String> = [
        "--views",
        "2",
        "--min-coverage",
        "0.05",
        "--quiet",
        "--calibration",
    ]
    .map(String::from)
    .to_vec();
    a.push(lerobot_dir().join("cameras.json").display().to_string());
    a.push("--model".into());
    a.push(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("fixtures/models/plane.onnx")
            .display()
            .to_string(),
    );
    a.extend(extra.iter().map(|s| s.to_string()));
    a
}

fn run(ds: &Path, out: &Path, extra: &[&str]) -> Run {
    let a = args(extra);
    let refs: Vec<&str> = a.iter().map(String::as_str).collect();
    generate(ds, out, &refs)
}

/// `generate` refuses with exit `code` and one stderr line holding every needle and none of
/// `not`; nothing is left in `out` (no shard, no index, no temporary file). Returns the line.
fn refused(ds: &Path, out: &Path, extra: &[&str], code: i32, needles: &[&str]) -> String {
    let r = run(ds, out, extra);
    r.expect_code(code);
    let lines = r.stderr_lines();
    assert_eq!(lines.len(), 1, "one line expected:\n{}", r.stderr);
    for n in needles {
        assert!(lines[0].contains(n), "`{n}` missing from: {}", lines[0]);
    }
    assert!(
        file_names(out).is_empty(),
        "left in {}: {:?}",
        out.display(),
        file_names(out)
    );
    lines[0].to_string()
}

fn edit_json(path: &Path, edit: impl FnOnce(&mut Value)) {
    let mut v: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(path, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

fn set_v21_length(ds: &Path, episode: u64, length: u64) {
    let p = ds.join("meta/episodes.jsonl");
    let text: String = std::fs::read_to_string(&p)
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: Value = serde_json::from_str(l).unwrap();
            if v["episode_index"] == episode {
                v["length"] = length.into();
            }
            format!("{v}\n")
        })
        .collect();
    std::fs::write(&p, text).unwrap();
}

fn v30_episodes(ds: &Path) -> PathBuf {
    ds.join("meta/episodes/chunk-000/file-000.parquet")
}

fn v30_data(ds: &Path) -> PathBuf {
    ds.join("data/chunk-000/file-000.parquet")
}

// ---- item 4: episode lengths against the data rows ----

#[test]
fn a_v21_length_other_than_the_rows_is_refused_naming_the_episode() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_ds(tmp.path(), "v21");
    // Shorter: frames 3..8 would be dropped and real actions marked as padding.
    set_v21_length(&ds, 1, 3);
    refused(
        &ds,
        &tmp.path().join("a"),
        &[],
        1,
        &["episode 1", "length 3", "episode_000001.parquet", "8 rows"],
    );
    // Longer: blamed frame 0 ("no data row with index ...") before.
    set_v21_length(&ds, 1, 30);
    let line = refused(
        &ds,
        &tmp.path().join("b"),
        &[],
        1,
        &["episode 1", "length 30", "episode_000001.parquet", "8 rows"],
    );
    assert!(!line.contains("frame 0"), "{line}");
}

#[test]
fn a_v30_length_or_index_range_other_than_the_rows_is_refused_naming_the_episode() {
    let tmp = tempfile::tempdir().unwrap();
    // length against dataset_from_index..dataset_to_index.
    let ds = copy_ds(&tmp.path().join("1"), "v30");
    pq::set_i64(&v30_episodes(&ds), "length", 1, |_| 3);
    refused(
        &ds,
        &tmp.path().join("a"),
        &[],
        1,
        &["episode 1", "length 3", "dataset_from_index", "10..18"],
    );
    // The metadata agrees with itself (the video span too), not with the data.
    pq::set_i64(&v30_episodes(&ds), "dataset_to_index", 1, |_| 13);
    pq::set_f64(
        &v30_episodes(&ds),
        &format!("videos/{FRONT}/to_timestamp"),
        1,
        |_| 1.3,
    );
    refused(
        &ds,
        &tmp.path().join("b"),
        &[],
        1,
        &["episode 1", "length 3", "file-000.parquet", "8 rows"],
    );
    // The range moved.
    let ds = copy_ds(&tmp.path().join("2"), "v30");
    pq::set_i64(&v30_episodes(&ds), "dataset_from_index", 1, |_| 11);
    pq::set_i64(&v30_episodes(&ds), "dataset_to_index", 1, |_| 19);
    refused(
        &ds,
        &tmp.path().join("c"),
        &[],
        1,
        &["episode 1", "11..19", "10..18", "file-000.parquet"],
    );
}

// ---- item 5: video spans ----

#[test]
fn a_video_span_that_does_not_fit_its_episode_or_overlaps_another_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_ds(tmp.path(), "v30");
    // Episode 1 from 0 s: its frames would be episode 0's images.
    pq::set_f64(
        &v30_episodes(&ds),
        &format!("videos/{FRONT}/from_timestamp"),
        1,
        |_| 0.0,
    );
    refused(
        &ds,
        &tmp.path().join("a"),
        &[],
        1,
        &[
            "episode 1",
            "from_timestamp",
            "8 frames",
            "10 fps",
            "file-000.mp4",
        ],
    );
    // A span of the right length, on top of episode 0's.
    pq::set_f64(
        &v30_episodes(&ds),
        &format!("videos/{FRONT}/to_timestamp"),
        1,
        |_| 0.8,
    );
    refused(
        &ds,
        &tmp.path().join("b"),
        &[],
        1,
        &["episode 1", "overlaps", "episode 0", "file-000.mp4"],
    );
    // v2.1: a video_path that gives both episodes one file.
    let ds = copy_ds(&tmp.path().join("v21"), "v21");
    edit_json(&ds.join("meta/info.json"), |v| {
        v["video_path"] = "videos/chunk-000/{video_key}/episode_000000.mp4".into();
    });
    refused(
        &ds,
        &tmp.path().join("c"),
        &[],
        1,
        &["episode 1", "overlaps", "episode 0", "episode_000000.mp4"],
    );
}

// ---- item 6: confinement ----

#[test]
fn path_templates_and_links_cannot_leave_the_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_ds(tmp.path(), "v21");
    // A copy of the data outside, where `..` and an absolute template would find it.
    let outside = tmp.path().join("outside");
    copy_dir(&ds.join("data"), &outside.join("data"));
    copy_dir(&ds.join("videos"), &outside.join("videos"));
    let info = ds.join("meta/info.json");
    let original = std::fs::read(&info).unwrap();
    edit_json(&info, |v| {
        v["data_path"] =
            "../outside/data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet".into();
    });
    refused(
        &ds,
        &tmp.path().join("a"),
        &[],
        1,
        &["data_path", "leaves the dataset directory", "info.json"],
    );
    edit_json(&info, |v| {
        v["data_path"] = format!(
            "{}/data/chunk-{{episode_chunk:03d}}/episode_{{episode_index:06d}}.parquet",
            outside.display()
        )
        .into();
    });
    refused(
        &ds,
        &tmp.path().join("b"),
        &[],
        1,
        &["data_path", "absolute", "info.json"],
    );
    std::fs::write(&info, &original).unwrap();
    edit_json(&info, |v| {
        v["video_path"] = format!(
            "{}/videos/chunk-{{episode_chunk:03d}}/{{video_key}}/episode_{{episode_index:06d}}.mp4",
            outside.display()
        )
        .into();
    });
    refused(
        &ds,
        &tmp.path().join("c"),
        &[],
        1,
        &["video_path", "absolute", "info.json"],
    );
    std::fs::write(&info, &original).unwrap();
    // An mp4 that is a link out of the dataset.
    let mp4 = ds.join(format!("videos/chunk-000/{FRONT}/episode_000001.mp4"));
    std::fs::remove_file(&mp4).unwrap();
    std::os::unix::fs::symlink(
        outside.join(format!("videos/chunk-000/{FRONT}/episode_000001.mp4")),
        &mp4,
    )
    .unwrap();
    refused(
        &ds,
        &tmp.path().join("d"),
        &[],
        1,
        &[
            "episode 1",
            "episode_000001.mp4",
            "outside the dataset directory",
        ],
    );
    // A data parquet that is one.
    let ds = copy_ds(&tmp.path().join("2"), "v21");
    let parquet = ds.join("data/chunk-000/episode_000000.parquet");
    std::fs::remove_file(&parquet).unwrap();
    std::os::unix::fs::symlink(
        outside.join("data/chunk-000/episode_000000.parquet"),
        &parquet,
    )
    .unwrap();
    refused(
        &ds,
        &tmp.path().join("e"),
        &[],
        1,
        &[
            "episode 0",
            "episode_000000.parquet",
            "outside the dataset directory",
        ],
    );
}

// ---- item 7: FIFOs ----

/// `generate` on `ds`, killed after `secs` (a hang fails the test instead of stalling it).
fn run_bounded(ds: &Path, out: &Path, secs: u64) -> Run {
    let mut cmd = std::process::Command::new(BIN);
    cmd.arg("generate")
        .arg(ds)
        .arg("--out")
        .arg(out)
        .args(args(&[]))
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped());
    let mut child = cmd.spawn().unwrap();
    let start = Instant::now();
    loop {
        if child.try_wait().unwrap().is_some() {
            break;
        }
        if start.elapsed() > Duration::from_secs(secs) {
            child.kill().unwrap();
            child.wait().unwrap();
            panic!("generate on {} hung for {secs} s", ds.display());
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let out = child.wait_with_output().unwrap();
    Run {
        code: out.status.code().unwrap_or(-1),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

fn mkfifo(path: &Path) {
    std::fs::remove_file(path).unwrap();
    let ok = std::process::Command::new("mkfifo")
        .arg(path)
        .status()
        .unwrap()
        .success();
    assert!(ok, "mkfifo {}", path.display());
}

#[test]
fn a_fifo_in_place_of_a_parquet_or_jsonl_is_refused_without_hanging() {
    for (version, rel) in [
        ("v21", "data/chunk-000/episode_000000.parquet"),
        ("v21", "meta/episodes.jsonl"),
        ("v21", "meta/tasks.jsonl"),
        ("v30", "meta/episodes/chunk-000/file-000.parquet"),
        ("v30", "meta/tasks.parquet"),
        ("v30", "data/chunk-000/file-000.parquet"),
        ("v30", "meta/info.json"),
    ] {
        let tmp = tempfile::tempdir().unwrap();
        let ds = copy_ds(tmp.path(), version);
        mkfifo(&ds.join(rel));
        let out = tmp.path().join("bank");
        let r = run_bounded(&ds, &out, 20);
        r.expect_code(1);
        let lines = r.stderr_lines();
        assert_eq!(lines.len(), 1, "{version} {rel}: {}", r.stderr);
        let name = Path::new(rel).file_name().unwrap().to_str().unwrap();
        assert!(
            lines[0].contains("FIFO") && lines[0].contains(name),
            "{version} {rel}: {}",
            lines[0]
        );
        assert!(file_names(&out).is_empty(), "{version} {rel}");
    }
}

// ---- item 8: duplicates ----

#[test]
fn a_duplicated_timestamp_gives_both_rows_the_same_frame() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_ds(tmp.path(), "v30");
    // Row 3 claims row 2's time: both rows show the video frame at 0.2 s.
    pq::set_f32(&v30_data(&ds), "timestamp", 3, |_| 0.2);
    let bank = tmp.path().join("bank");
    let r = run(&ds, &bank, &["--camera", FRONT]);
    r.expect_code(0);
    assert_no_temp_files(&bank);
    let src: Vec<u8> = shard_names(&bank)
        .iter()
        .flat_map(|n| Shard::open(&bank.join(n)).raw("source_image").to_vec())
        .collect();
    assert_eq!(src.len(), 18 * IMG);
    assert!(src[2 * IMG..3 * IMG] == src[3 * IMG..4 * IMG]);
    assert!(src[3 * IMG..4 * IMG] != src[4 * IMG..5 * IMG]);
}

#[test]
fn a_camera_given_twice_is_a_usage_error() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("bank");
    refused(
        &lerobot_dir().join("v30"),
        &out,
        &["--camera", FRONT, "--camera", SIDE, "--camera", FRONT],
        2,
        &["--camera", FRONT, "more than once"],
    );
}

#[test]
fn a_duplicated_index_is_named_as_such() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_ds(tmp.path(), "v30");
    // Row 4 claims row 3's index: there is no row with index 4 and two with index 3.
    pq::set_i64(&v30_data(&ds), "index", 4, |_| 3);
    let line = refused(
        &ds,
        &tmp.path().join("bank"),
        &[],
        1,
        &["index 3", "2 rows", "episode 0", "file-000.parquet"],
    );
    assert!(!line.contains("no data row"), "{line}");
}

// ---- item 10: an oversized image in an image column ----

/// A valid grayscale PNG of `w`×`h` zeros (small on disk however large it claims to be).
fn zeros_png(w: u32, h: u32) -> Vec<u8> {
    use image::ImageEncoder;
    let pixels = vec![0u8; w as usize * h as usize];
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::NoFilter,
    )
    .write_image(&pixels, w, h, image::ExtendedColorType::L8)
    .unwrap();
    out
}

#[test]
fn an_oversized_png_in_an_image_column_is_refused_from_its_header() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_ds(tmp.path(), "v30");
    let png = zeros_png(12000, 12000);
    assert!(png.len() < 1 << 20, "{} bytes", png.len());
    pq::set_bytes(&v30_data(&ds), &format!("{SIDE}.bytes"), 3, png);
    refused(
        &ds,
        &tmp.path().join("bank"),
        &["--camera", SIDE],
        1,
        &[
            "episode 0, frame 3",
            SIDE,
            "12000x12000",
            "96x72",
            "refused before decoding",
        ],
    );
}

// ---- item 13: a codebase_version that is not a string ----

#[test]
fn a_codebase_version_that_is_not_a_string_says_so() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_ds(tmp.path(), "v30");
    edit_json(&ds.join("meta/info.json"), |v| {
        v["codebase_version"] = 3.into();
    });
    let line = refused(
        &ds,
        &tmp.path().join("bank"),
        &[],
        1,
        &["codebase_version", "string", "\"v3.0\"", "info.json"],
    );
    assert!(!line.contains("no `codebase_version`"), "{line}");
}

// ---- item 9: settings too large for memory ----

/// `generate ds --out out ARGS` (calibration and model given) under `ulimit -v kb`.
fn run_limited(ds: &Path, out: &Path, kb: u64, extra: &[&str]) -> Run {
    let quote = |s: &str| format!("'{}'", s.replace('\'', r"'\''"));
    let mut cmd = format!(
        "ulimit -v {kb} && exec {} generate {} --out {} --quiet --min-coverage 0.05 --calibration {} --model {}",
        quote(BIN),
        quote(&ds.display().to_string()),
        quote(&out.display().to_string()),
        quote(&lerobot_dir().join("cameras.json").display().to_string()),
        quote(
            &Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("fixtures/models/plane.onnx")
                .display()
                .to_string()
        ),
    );
    for a in extra {
        cmd.push(' ');
        cmd.push_str(&quote(a));
    }
    let out = std::process::Command::new("bash")
        .arg("-c")
        .arg(&cmd)
        .stdin(std::process::Stdio::null())
        .output()
        .unwrap();
    Run {
        code: out.status.code().unwrap_or(-1),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

#[test]
fn settings_too_large_for_the_address_space_are_one_line_errors_not_aborts() {
    for (kb, extra, names) in [
        (
            2_000_000,
            &["--views", "2", "--chunk", "10000000"][..],
            "--chunk 10000000",
        ),
        (
            4_000_000,
            &["--views", "100000", "--max-attempts", "100000"][..],
            "100000 views",
        ),
    ] {
        let tmp = tempfile::tempdir().unwrap();
        let out = tmp.path().join("bank");
        let r = run_limited(&lerobot_dir().join("v30"), &out, kb, extra);
        assert_eq!(r.code, 1, "{extra:?}: {}", r.stderr);
        let lines = r.stderr_lines();
        assert_eq!(lines.len(), 1, "{extra:?}: {}", r.stderr);
        assert!(
            lines[0].contains("out of memory: cannot allocate") && lines[0].contains(names),
            "{extra:?}: {}",
            lines[0]
        );
        assert!(
            file_names(&out).is_empty(),
            "{extra:?}: left {:?}",
            file_names(&out)
        );
    }
}

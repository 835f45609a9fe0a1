//! Issue #24 item 1: `generate --perturb-per episode`. View slot k of every frame of an episode
//! has one `cam_k_from_cam` (directory and LeRobot banks), chosen from (seed, episode, k) and
//! the episode's own frames only: the same bytes for any `--threads`, `--partition`, shard size
//! and resume. A frame without an episode is refused; `verify` catches a hand-edited
//! violation; the default (`frame`) keeps its bytes and leaves the config key out.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use serde_json::Value;
use std::collections::BTreeMap;
use std::ffi::OsStr;
use std::path::{Path, PathBuf};

/// Quick settings: 3 views, points, episode cameras.
const EPISODE: [&str; 7] = [
    "--quiet",
    "--views",
    "3",
    "--render",
    "points",
    "--perturb-per",
    "episode",
];

fn args<'a>(extra: &[&'a str]) -> Vec<&'a str> {
    let mut v = EPISODE.to_vec();
    v.extend_from_slice(extra);
    v
}

/// One written frame: its id, episode, `cam_k_from_cam` per view (raw bytes) and views.
struct Written {
    id: String,
    episode: String,
    deltas: Vec<Vec<u8>>,
    views: Vec<u8>,
}

/// Every written frame of a bank, in order.
fn written(bank: &Path) -> Vec<Written> {
    let index = read_index(bank);
    let k = index["views"].as_u64().unwrap() as usize;
    let mut out = Vec::new();
    for s in 0..index["shards"].as_array().unwrap().len() {
        let shard = Shard::of(bank, s);
        let episodes: Vec<String> = serde_json::from_str(shard.meta("episodes")).unwrap();
        for (i, id) in shard.frame_ids().into_iter().enumerate() {
            let d = shard.frame_raw("cam_k_from_cam", i);
            out.push(Written {
                id,
                episode: episodes[i].clone(),
                deltas: (0..k).map(|v| d[v * 128..(v + 1) * 128].to_vec()).collect(),
                views: shard.frame_raw("views", i).to_vec(),
            });
        }
    }
    out
}

/// The invariant: every frame of an episode has its episode's ΔT per slot; different slots
/// and different episodes have different ones. Returns the episodes seen.
fn assert_one_delta_per_episode_and_slot(bank: &Path) -> Vec<String> {
    let frames = written(bank);
    let mut first: BTreeMap<&str, &Written> = BTreeMap::new();
    for f in &frames {
        let e = first.entry(&f.episode).or_insert(f);
        assert_eq!(
            e.deltas, f.deltas,
            "frame {} has other ΔTs than frame {} of episode {}",
            f.id, e.id, f.episode
        );
    }
    let all: Vec<&Vec<u8>> = first.values().flat_map(|f| &f.deltas).collect();
    for (i, a) in all.iter().enumerate() {
        assert!(all[..i].iter().all(|b| b != a), "two slots share a ΔT");
    }
    first.keys().map(|e| e.to_string()).collect()
}

/// The shards' `episode_views` records: each shard lists the episodes of its range, a slot
/// per view, identically across shards; the index sums them up.
fn assert_records(bank: &Path, episodes: &[String]) {
    let index = read_index(bank);
    assert_eq!(index["config"]["perturb_per"], "episode");
    let k = index["views"].as_u64().unwrap() as usize;
    let mut all: BTreeMap<String, Value> = BTreeMap::new();
    for s in 0..index["shards"].as_array().unwrap().len() {
        let shard = Shard::of(bank, s);
        let mine: Vec<String> = serde_json::from_str(shard.meta("episodes")).unwrap();
        let records = shard.meta_json("episode_views");
        let named: Vec<String> = records
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r["episode"].as_str().unwrap().to_string())
            .collect();
        for e in &mine {
            assert!(named.contains(e), "shard {s} has no record of {e}");
        }
        for r in records.as_array().unwrap() {
            assert_eq!(r["slots"].as_array().unwrap().len(), k);
            for slot in r["slots"].as_array().unwrap() {
                assert!(slot["attempt"].is_u64() && slot["reached"].is_boolean());
            }
            let e = r["episode"].as_str().unwrap().to_string();
            if let Some(other) = all.insert(e.clone(), r["slots"].clone()) {
                assert_eq!(other, r["slots"], "records of {e} differ across shards");
            }
        }
    }
    assert_eq!(all.keys().cloned().collect::<Vec<_>>(), episodes);
    let summary = &index["episode_views"];
    assert_eq!(summary["episodes"], episodes.len());
    assert_eq!(summary["slots"], episodes.len() * k);
}

#[test]
fn a_directory_bank_has_one_delta_per_episode_and_slot() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    // Two frames a shard: shard 1 holds ep0's last frame and ep1's first.
    generate_ok(&fixtures(), &bank, &args(&["--frames-per-shard", "2"]));
    assert_verifies(&bank);
    let episodes = assert_one_delta_per_episode_and_slot(&bank);
    assert_eq!(episodes, ["ep0", "ep1"]);
    assert_records(&bank, &episodes);
    let text = viewbank([OsStr::new("inspect"), bank.as_os_str()]);
    text.expect_code(0);
    assert!(
        text.stdout
            .contains("per episode   one ΔT per view slot of an episode: 2 episodes"),
        "{}",
        text.stdout
    );
}

/// `generate` of the fixture into `out`, two frames a shard, then `extra`.
fn two_a_shard(out: &Path, extra: &[&str]) -> Run {
    let mut v = args(&["--frames-per-shard", "2"]);
    v.extend_from_slice(extra);
    generate_ok(&fixtures(), out, &v)
}

#[test]
fn threads_partitions_shard_size_and_resume_give_the_same_bytes() {
    let tmp = tempfile::tempdir().unwrap();
    let single = tmp.path().join("single");
    two_a_shard(&single, &["--threads", "1"]);
    let threads = tmp.path().join("threads");
    two_a_shard(&threads, &["--threads", "3"]);
    assert_same_bank(&single, &threads);

    // Of three tasks, the middle one's only shard cuts both episodes.
    for n in [2, 3] {
        let merged = tmp.path().join(format!("merged{n}"));
        for i in 0..n {
            two_a_shard(&merged, &["--partition", &format!("{i}/{n}")]);
        }
        viewbank([OsStr::new("index"), merged.as_os_str(), OsStr::new("-q")]).expect_code(0);
        assert_same_bank(&single, &merged);
    }

    // Resume: the middle shard lost; the rerun rebuilds it with the same choice.
    let resumed = tmp.path().join("resumed");
    two_a_shard(&resumed, &[]);
    std::fs::remove_file(resumed.join("shard-00001.safetensors")).unwrap();
    std::fs::remove_file(resumed.join("index.json")).unwrap();
    let run = two_a_shard(&resumed, &["--json"]);
    assert_eq!(run.json()["shards_kept"], 2, "{}", run.stdout);
    assert_same_bank(&single, &resumed);

    // Another shard size: other files, the same frames.
    let big = tmp.path().join("big");
    generate_ok(&fixtures(), &big, &args(&["--frames-per-shard", "5"]));
    let (a, b) = (written(&single), written(&big));
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.id, y.id);
        assert!(x.deltas == y.deltas && x.views == y.views, "frame {}", x.id);
    }
}

#[test]
fn a_frame_without_an_episode_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_fixtures(tmp.path());
    edit_frame(&ds, 4, |f| {
        f.remove("episode");
    });
    let out = tmp.path().join("bank");
    let run = generate(&ds, &out, &args(&[]));
    run.expect_code(2);
    let lines = run.stderr_lines();
    assert_eq!(lines.len(), 1, "{}", run.stderr);
    assert!(
        lines[0].contains("frame ep1/001") && lines[0].contains("no episode"),
        "{}",
        run.stderr
    );
    assert!(!out.exists(), "something was written");
    // Per frame, the same dataset is fine.
    generate_ok(&ds, &out, &["-q", "--views", "2", "--render", "points"]);

    // An episode whose frames are not together is refused too.
    let ds2 = tmp.path().join("split");
    copy_dir(&fixtures(), &ds2);
    let mut frames = read_manifest(&ds2);
    frames.swap(2, 4);
    write_manifest(&ds2, &frames);
    let out2 = tmp.path().join("bank2");
    let run = generate(&ds2, &out2, &args(&[]));
    run.expect_code(2);
    assert!(
        run.stderr.contains("consecutive lines") && run.stderr.contains("ep0/002"),
        "{}",
        run.stderr
    );
    assert!(!out2.exists());
}

/// Byte offset of tensor `name` in the shard file.
fn offset_of(shard: &Shard, name: &str) -> usize {
    shard.raw(name).as_ptr() as usize - shard.bytes.as_ptr() as usize
}

#[test]
fn verify_catches_a_hand_edited_violation() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    generate_ok(&fixtures(), &bank, &args(&[]));
    // Frame ep0/001 gets slots 0 and 1 swapped, in both pose tensors (so each view's own
    // checks still hold), and the index is rebuilt over the edited shard.
    let shard = Shard::of(&bank, 0);
    assert_eq!(shard.frame_ids()[1], "ep0/001");
    let mut bytes = shard.bytes.clone();
    for name in ["cam_k_from_cam", "cam_k_from_robot"] {
        let at = offset_of(&shard, name) + 3 * 128; // frame 1 of K = 3
        let (s0, s1) = (at..at + 128, at + 128..at + 256);
        let slot0 = bytes[s0.clone()].to_vec();
        bytes.copy_within(s1.clone(), s0.start);
        bytes[s1].copy_from_slice(&slot0);
    }
    std::fs::write(&shard.path, &bytes).unwrap();
    std::fs::remove_file(bank.join("index.json")).unwrap();
    viewbank([OsStr::new("index"), bank.as_os_str(), OsStr::new("-q")]).expect_code(0);
    let run = viewbank([OsStr::new("verify"), bank.as_os_str(), OsStr::new("--json")]);
    run.expect_code(1);
    let problems: Vec<String> = run.json()["problems"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p.as_str().unwrap().to_string())
        .collect();
    for slot in [0, 1] {
        let want = format!(
            "shard-00000.safetensors: episode ep0 slot {slot}: frame ep0/001 has a cam_k_from_cam different from frame ep0/000's"
        );
        assert!(
            problems.iter().any(|p| p.starts_with(&want)),
            "{problems:#?}"
        );
    }
    assert_eq!(problems.len(), 2, "{problems:#?}");
}

/// Frames that fail whatever the ΔT (no geometry) are left out of the episode's choice and
/// fail as before; the rest of the episode is written with one ΔT per slot. A threshold no
/// attempt reaches keeps each slot's best, records it, and writes the frames below it.
#[test]
fn failed_frames_and_unreachable_coverage() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_fixtures(tmp.path());
    write_depth_png(&ds.join("depth/ep0_001.png"), 96, 72, |_, _| 0);
    let bank = tmp.path().join("bank");
    let run = generate(&ds, &bank, &args(&["--json"]));
    run.expect_code(3);
    let index = read_index(&bank);
    assert_eq!(index["failed"][0]["id"], "ep0/001");
    assert_eq!(index["failed"][0]["reason"], "no geometry");
    assert_eq!(index["failed"].as_array().unwrap().len(), 1);
    assert_verifies(&bank);
    assert_one_delta_per_episode_and_slot(&bank);

    let strict = tmp.path().join("strict");
    generate_ok(
        &fixtures(),
        &strict,
        &args(&[
            "--min-coverage",
            "0.99",
            "--max-attempts",
            "5",
            "--min-translation",
            "0.1",
        ]),
    );
    assert_verifies(&strict);
    assert_one_delta_per_episode_and_slot(&strict);
    let index = read_index(&strict);
    assert_eq!(index["frames_written"], 6);
    let summary = &index["episode_views"];
    assert_eq!(summary["reached"], 0);
    let below = summary["not_reached"].as_array().unwrap();
    assert_eq!(below.len(), 6);
    for b in below {
        assert!(b["attempt"].as_u64().unwrap() < 5);
        assert!(b["min_coverage"].as_f64().unwrap() < 0.99);
    }
}

#[test]
fn the_default_is_per_frame_and_keeps_its_bytes() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    let quick = ["-q", "--views", "2", "--render", "points"];
    generate_ok(&fixtures(), &a, &quick);
    let mut explicit = quick.to_vec();
    explicit.extend(["--perturb-per", "frame"]);
    generate_ok(&fixtures(), &b, &explicit);
    assert_same_bank(&a, &b);
    let index = read_index(&a);
    assert!(index["config"].get("perturb_per").is_none());
    assert!(index.get("episode_views").is_none());
    assert!(
        !Shard::of(&a, 0)
            .header
            .metadata
            .contains_key("episode_views")
    );
}

fn lerobot_v30() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/lerobot/v30")
}

fn lerobot_args(extra: &[&str]) -> Vec<String> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut a: Vec<String> = [
        "-q",
        "--views",
        "2",
        "--min-coverage",
        "0.05",
        "--render",
        "points",
        "--perturb-per",
        "episode",
        "--camera",
        "observation.images.front",
        "--frames-per-shard",
        "4",
        "--calibration",
    ]
    .map(String::from)
    .to_vec();
    a.push(
        root.join("fixtures/lerobot/cameras.json")
            .display()
            .to_string(),
    );
    a.push("--model".into());
    a.push(
        root.join("fixtures/models/plane.onnx")
            .display()
            .to_string(),
    );
    a.extend(extra.iter().map(|s| s.to_string()));
    a
}

/// The LeRobot fixture (episodes of 10 and 8 rows): with 4 frames a shard, shard 2 holds the
/// end of episode 0 and the start of episode 1; three partition tasks give the single run's
/// bytes.
#[test]
fn a_lerobot_bank_has_one_delta_per_episode_and_slot() {
    let tmp = tempfile::tempdir().unwrap();
    let single = tmp.path().join("single");
    let a = lerobot_args(&[]);
    let refs: Vec<&str> = a.iter().map(String::as_str).collect();
    generate_ok(&lerobot_v30(), &single, &refs);
    assert_verifies(&single);
    let episodes = assert_one_delta_per_episode_and_slot(&single);
    assert_eq!(episodes, ["ep000000", "ep000001"]);
    assert_records(&single, &episodes);

    let merged = tmp.path().join("merged");
    for i in 0..3 {
        let p = format!("{i}/3");
        let a = lerobot_args(&["--partition", &p, "--threads", "1"]);
        let refs: Vec<&str> = a.iter().map(String::as_str).collect();
        generate_ok(&lerobot_v30(), &merged, &refs);
    }
    viewbank([OsStr::new("index"), merged.as_os_str(), OsStr::new("-q")]).expect_code(0);
    assert_same_bank(&single, &merged);
}

/// A shard's inputs cover its whole episodes: editing ep0's first frame (in shard 0) rebuilds
/// shard 1 too, which holds ep0's last frame, and not shard 2 (ep1 only).
#[test]
fn an_edit_to_one_frame_rebuilds_every_shard_of_its_episode() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_fixtures(tmp.path());
    let bank = tmp.path().join("bank");
    generate_ok(&ds, &bank, &args(&["--frames-per-shard", "2"]));
    let depth = ds.join("depth/ep0_000.png");
    let mut d = read_depth_png(&depth);
    d.pixels_mut()
        .for_each(|p| p.0[0] = p.0[0].saturating_add(7));
    d.save(&depth).unwrap();
    let run = generate_ok(&ds, &bank, &args(&["--frames-per-shard", "2", "--json"]));
    let files: Vec<String> = run.json()["shards_rebuilt"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["file"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(
        files,
        ["shard-00000.safetensors", "shard-00001.safetensors"],
        "{}",
        run.stdout
    );
    assert_verifies(&bank);
    assert_one_delta_per_episode_and_slot(&bank);
}

/// The header budget holds with episode records: a frame whose episode name does not fit its
/// share fails `metadata too large` and brings no record; the rest verify.
#[test]
fn an_episode_name_too_long_for_the_header_fails_its_frame_only() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_fixtures(tmp.path());
    let long = format!("ep2-{}", "x".repeat(20_000));
    edit_frame(&ds, 5, |f| {
        f.insert("episode".into(), Value::String(long.clone()));
    });
    let bank = tmp.path().join("bank");
    // 10000 frames a shard: each frame's share of the header is about 10 kB.
    let run = generate(&ds, &bank, &args(&["--frames-per-shard", "10000"]));
    run.expect_code(3);
    let index = read_index(&bank);
    assert_eq!(index["failed"][0]["id"], "ep1/002");
    assert_eq!(index["failed"][0]["reason"], "metadata too large");
    let records = Shard::of(&bank, 0).meta_json("episode_views");
    let names: Vec<&str> = records
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["episode"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["ep0", "ep1"]);
    assert_verifies(&bank);
}

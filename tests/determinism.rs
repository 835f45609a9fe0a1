//! Output bytes depend only on the input and the settings in the config: not on `--threads`,
//! not on `--partition` (N partition runs + `viewbank index` = one run, file for file, byte for
//! byte), not on which other frames are in the manifest or in what order; and `--seed` does
//! change them.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use std::ffi::OsStr;
use std::path::Path;

/// `--quiet` and two frames a shard (3 shards for the 6 fixture frames), then `extra`.
fn args<'a>(extra: &[&'a str]) -> Vec<&'a str> {
    let mut v = vec!["--quiet", "--frames-per-shard", "2"];
    v.extend_from_slice(extra);
    v
}

fn index(bank: &Path) {
    viewbank([OsStr::new("index"), bank.as_os_str(), OsStr::new("-q")]).expect_code(0);
}

#[test]
fn thread_count_does_not_change_the_bytes() {
    let tmp = tempfile::tempdir().unwrap();
    let one = tmp.path().join("t1");
    generate_ok(&fixtures(), &one, &args(&["--threads", "1"]));
    assert_eq!(shard_names(&one).len(), 3);
    for threads in ["2", "4", "0"] {
        let other = tmp.path().join(format!("t{threads}"));
        generate_ok(&fixtures(), &other, &args(&["--threads", threads]));
        assert_same_bank(&one, &other);
    }
    // One shard holding every frame, too.
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    generate_ok(&fixtures(), &a, &["-q", "--threads", "1"]);
    generate_ok(&fixtures(), &b, &["-q", "--threads", "2"]);
    assert_same_bank(&a, &b);
}

#[test]
fn two_partitions_plus_index_equal_one_run() {
    let tmp = tempfile::tempdir().unwrap();
    let single = tmp.path().join("single");
    generate_ok(&fixtures(), &single, &args(&[]));

    let merged = tmp.path().join("merged");
    let run = generate_ok(
        &fixtures(),
        &merged,
        &args(&["--partition", "0/2", "--json"]),
    );
    let s = run.json();
    assert_eq!(s["partition"], "0/2");
    assert_eq!(s["shards_in_partition"], 1);
    assert_eq!(s["index_written"], false);
    // Of 3 shards, partition 0 of 2 makes the contiguous range [0, 1), and no index yet.
    assert_eq!(file_names(&merged), vec!["shard-00000.safetensors"]);
    // Without --quiet the summary says what to do next.
    let hint = tmp.path().join("hint");
    let run = generate_ok(
        &fixtures(),
        &hint,
        &["--partition", "1/2", "--frames-per-shard", "2"],
    );
    assert!(run.stderr.contains("viewbank index"), "{}", run.stderr);
    assert_eq!(
        file_names(&hint),
        vec!["shard-00001.safetensors", "shard-00002.safetensors"]
    );

    generate_ok(&fixtures(), &merged, &args(&["--partition", "1/2"]));
    index(&merged);
    assert_same_bank(&single, &merged);
    assert_verifies(&merged);

    // The other order, and three partitions.
    let reversed = tmp.path().join("reversed");
    generate_ok(&fixtures(), &reversed, &args(&["--partition", "1/2"]));
    generate_ok(&fixtures(), &reversed, &args(&["--partition", "0/2"]));
    index(&reversed);
    assert_same_bank(&single, &reversed);
    let three = tmp.path().join("three");
    for p in ["2/3", "0/3", "1/3"] {
        generate_ok(&fixtures(), &three, &args(&["--partition", p]));
    }
    index(&three);
    assert_same_bank(&single, &three);
    // More partitions than shards: the extra ones make nothing.
    let many = tmp.path().join("many");
    for i in 0..5 {
        let p = format!("{i}/5");
        generate_ok(&fixtures(), &many, &args(&["--partition", &p]));
    }
    index(&many);
    assert_same_bank(&single, &many);
}

#[test]
fn a_partition_of_another_config_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    generate_ok(&fixtures(), &bank, &args(&["--partition", "0/2"]));
    let run = generate(
        &fixtures(),
        &bank,
        &args(&["--partition", "1/2", "--seed", "5"]),
    );
    run.expect_code(1);
    assert!(run.stderr.contains("--overwrite"), "{}", run.stderr);
    assert_eq!(shard_names(&bank), vec!["shard-00000.safetensors"]);
}

#[test]
fn slurm_partitions_equal_explicit_ones() {
    let tmp = tempfile::tempdir().unwrap();
    let single = tmp.path().join("single");
    generate_ok(&fixtures(), &single, &args(&[]));
    let bank = tmp.path().join("slurm");
    let dataset = fixtures();
    // A job array 4..=5: task ids are offset by SLURM_ARRAY_TASK_MIN.
    for id in ["5", "4"] {
        let mut a = vec![
            OsStr::new("generate"),
            dataset.as_os_str(),
            OsStr::new("--out"),
            bank.as_os_str(),
            OsStr::new("--partition"),
            OsStr::new("slurm"),
        ];
        a.extend(args(&[]).into_iter().map(OsStr::new));
        let run = viewbank_env(
            a,
            &[
                ("SLURM_ARRAY_TASK_ID", id),
                ("SLURM_ARRAY_TASK_COUNT", "2"),
                ("SLURM_ARRAY_TASK_MIN", "4"),
            ],
        );
        run.expect_code(0);
    }
    index(&bank);
    assert_same_bank(&single, &bank);

    // Out of range or not numbers: usage errors.
    for env in [
        vec![
            ("SLURM_ARRAY_TASK_ID", "2"),
            ("SLURM_ARRAY_TASK_COUNT", "2"),
        ],
        vec![
            ("SLURM_ARRAY_TASK_ID", "x"),
            ("SLURM_ARRAY_TASK_COUNT", "2"),
        ],
        vec![("SLURM_ARRAY_TASK_ID", "0")],
    ] {
        let out = tmp.path().join("bad");
        let run = viewbank_env(
            [
                OsStr::new("generate"),
                dataset.as_os_str(),
                OsStr::new("--out"),
                out.as_os_str(),
                OsStr::new("--partition"),
                OsStr::new("slurm"),
            ],
            &env,
        );
        assert_eq!(run.code, 2, "{env:?}: {}", run.stderr);
        assert!(
            run.stderr.to_lowercase().contains("slurm"),
            "{}",
            run.stderr
        );
        assert!(shard_names(&out).is_empty());
    }
}

#[test]
fn another_seed_changes_the_bytes() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("s0"), tmp.path().join("s1"));
    generate_ok(&fixtures(), &a, &["-q"]);
    generate_ok(&fixtures(), &b, &["-q", "--seed", "1"]);
    let (sa, sb) = (Shard::of(&a, 0), Shard::of(&b, 0));
    assert_ne!(sa.bytes, sb.bytes);
    // Every frame's perturbations differ; the source data does not.
    for i in 0..FIXTURE_FRAMES {
        assert_ne!(
            sa.frame_raw("cam_k_from_cam", i),
            sb.frame_raw("cam_k_from_cam", i)
        );
        assert_ne!(sa.frame_raw("views", i), sb.frame_raw("views", i));
    }
    assert_eq!(sa.raw("source_image"), sb.raw("source_image"));
    assert_eq!(sa.raw("cam_from_robot"), sb.raw("cam_from_robot"));
    // The same seed again: the same bytes.
    let c = tmp.path().join("s0-again");
    generate_ok(&fixtures(), &c, &["-q", "--seed", "0"]);
    assert_same_bank(&a, &c);
}

/// Per-frame tensors that depend on the frame's randomness and input only.
const PER_FRAME: [&str; 8] = [
    "source_image",
    "views",
    "masks",
    "coverage",
    "cam_k_from_cam",
    "cam_k_from_robot",
    "cam_from_robot",
    "intrinsics",
];

/// Asserts that frame `id` has identical per-frame tensors in both shards.
fn assert_same_frame(a: &Shard, b: &Shard, id: &str) {
    let ia = a.frame_ids().iter().position(|x| x == id).unwrap();
    let ib = b.frame_ids().iter().position(|x| x == id).unwrap();
    for name in PER_FRAME {
        assert!(
            a.frame_raw(name, ia) == b.frame_raw(name, ib),
            "{name} of {id} depends on the rest of the manifest"
        );
    }
}

#[test]
fn a_frame_does_not_depend_on_the_other_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let full = tmp.path().join("full");
    generate_ok(&fixtures(), &full, &["-q"]);
    let full_shard = Shard::of(&full, 0);

    // The first two frames only (the manifest's bytes, hence the config, differ).
    let ds = copy_fixtures(tmp.path());
    let lines = manifest_lines(&ds);
    std::fs::write(ds.join("frames.jsonl"), lines[..2].join("\n") + "\n").unwrap();
    let short = tmp.path().join("short");
    generate_ok(&ds, &short, &["-q"]);
    let short_shard = Shard::of(&short, 0);
    assert_eq!(short_shard.frame_ids(), vec!["ep0/000", "ep0/001"]);
    for id in ["ep0/000", "ep0/001"] {
        assert_same_frame(&full_shard, &short_shard, id);
    }

    // Reversed order, and in shards of one frame.
    let mut rev = lines.clone();
    rev.reverse();
    std::fs::write(ds.join("frames.jsonl"), rev.join("\n") + "\n").unwrap();
    let reversed = tmp.path().join("reversed");
    generate_ok(&ds, &reversed, &["-q", "--frames-per-shard", "1"]);
    for (s, id) in [
        "ep1/002", "ep1/001", "ep1/000", "ep0/002", "ep0/001", "ep0/000",
    ]
    .iter()
    .enumerate()
    {
        let shard = Shard::of(&reversed, s);
        assert_eq!(shard.i64s("frame_index"), vec![s as i64]);
        assert_same_frame(&full_shard, &shard, id);
    }
}

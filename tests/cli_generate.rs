//! End-to-end tests of `viewbank generate` (and the `verify`, `inspect` and `index` commands on
//! what it writes) over `fixtures/tabletop`: exit codes, output streams, failed frames, flag
//! validation, resume, `--overwrite`, `--resize`, `--frames-per-shard`, and the bank's contents
//! checked against the manifest with independent formulas.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use serde_json::{Value, json};
use std::ffi::OsStr;
use std::path::Path;

const SHARD0: &str = "shard-00000.safetensors";

#[test]
fn happy_path_builds_a_bank_that_verify_and_inspect_accept() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    let run = generate_ok(&fixtures(), &bank, &[]);
    assert!(
        run.stdout.is_empty(),
        "stdout without --json: {}",
        run.stdout
    );
    // Plain progress lines (stderr is not a terminal) and a one-line summary last.
    let lines = run.stderr_lines();
    let summary = lines.last().unwrap();
    assert!(
        summary.contains("6 frames written (60 views), 0 failed, 1 shards written, 0 kept"),
        "summary: {summary}"
    );
    assert!(
        lines.iter().all(|l| l.starts_with("viewbank: ")),
        "{lines:?}"
    );

    assert_eq!(file_names(&bank), vec!["index.json", SHARD0]);
    let index = read_index(&bank);
    assert_eq!(index["format"], "viewbank/1");
    assert_eq!(index["tool_version"], env!("CARGO_PKG_VERSION"));
    assert_eq!(index["views"], 10);
    assert_eq!(
        (index["width"].clone(), index["height"].clone()),
        (json!(96), json!(72))
    );
    assert_eq!(index["manifest_frames"], 6);
    assert_eq!(index["frames_written"], 6);
    assert_eq!(index["failed"], json!([]));
    let shards = index["shards"].as_array().unwrap();
    assert_eq!(shards.len(), 1);
    assert_eq!(shards[0]["file"], SHARD0);
    assert_eq!(shards[0]["frames"], 6);
    assert_eq!(shards[0]["first_frame_index"], 0);
    let shard_bytes = std::fs::read(bank.join(SHARD0)).unwrap();
    assert_eq!(shards[0]["bytes"], shard_bytes.len());
    assert_eq!(
        shards[0]["sha256"],
        viewbank::bank::index::file_sha256(&bank.join(SHARD0)).unwrap()
    );
    let cfg = &index["config"];
    for (key, value) in [
        ("views", json!(10)),
        ("min_coverage", json!(0.6)),
        ("max_attempts", json!(100)),
        ("min_translation_m", json!(0.0)),
        ("max_translation_m", json!(0.15)),
        ("min_rotation_deg", json!(0.0)),
        ("max_rotation_deg", json!(10.0)),
        ("seed", json!(0)),
        ("frames_per_shard", json!(16)),
        ("resize", Value::Null),
    ] {
        assert_eq!(cfg[key], value, "default of config.{key}");
    }
    // Coverage summary: mean, min, nearest-rank 5th percentile of all stored coverages.
    let shard = Shard::of(&bank, 0);
    let mut cov: Vec<f64> = shard
        .f32s("coverage")
        .iter()
        .map(|&c| f64::from(c))
        .collect();
    cov.sort_by(f64::total_cmp);
    let mean = cov.iter().sum::<f64>() / cov.len() as f64;
    let c = &index["coverage"];
    assert!((c["mean"].as_f64().unwrap() - mean).abs() < 1e-12);
    assert_eq!(c["min"].as_f64().unwrap(), cov[0]);
    assert_eq!(
        c["p5"].as_f64().unwrap(),
        cov[(0.05 * 60.0f64).ceil() as usize - 1]
    );
    assert!(cov[0] >= 0.6);

    assert_verifies(&bank);

    let text = viewbank([OsStr::new("inspect"), bank.as_os_str()]);
    text.expect_code(0);
    for needle in [
        "format        viewbank/1",
        "frames        6 written, 0 failed, 6 in the manifest",
        "shards        1 (1.8 MB)",
        "views         60 (10 per frame, 96x72)",
        "perturbation  translation 0..0.15 m, rotation 0..10 deg, min coverage 0.6, seed 0",
        "coverage      mean ",
        "failures      none",
    ] {
        assert!(
            text.stdout.contains(needle),
            "inspect lacks {needle:?}:\n{}",
            text.stdout
        );
    }
    let js = viewbank([
        OsStr::new("inspect"),
        bank.as_os_str(),
        OsStr::new("--json"),
    ]);
    js.expect_code(0);
    let report = js.json();
    assert_eq!(report["frames_written"], 6);
    assert_eq!(report["frames_failed"], 0);
    assert_eq!(report["shards"], 1);
    assert_eq!(report["views"], 60);
    assert_eq!(report["views_per_frame"], 10);
    assert_eq!(
        (report["width"].clone(), report["height"].clone()),
        (json!(96), json!(72))
    );
    assert_eq!(report["bytes"], shard_bytes.len());
    let hist: Vec<u64> = report["coverage_histogram"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    assert_eq!(hist.len(), 10);
    assert_eq!(hist.iter().sum::<u64>(), 60);
    for (i, n) in hist.iter().enumerate() {
        let in_bin = cov
            .iter()
            .filter(|&&c| ((c * 10.0) as usize).min(9) == i)
            .count() as u64;
        assert_eq!(*n, in_bin, "histogram bin {i}");
    }
    assert_eq!(report["config"], index["config"]);
}

/// Row-major 4×4 `cam_from_robot` from `robot_from_cam` = translation + xyzw quaternion
/// (normalised), by the textbook quaternion-to-matrix formula.
fn cam_from_robot_of_quaternion(t: [f64; 3], q: [f64; 4]) -> [[f64; 4]; 4] {
    let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
    let [x, y, z, w] = q.map(|v| v / n);
    let r = [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
        ],
        [
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
        ],
        [
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ];
    // Inverse of [R | t] is [Rᵀ | −Rᵀ t].
    let mut m = [[0.0; 4]; 4];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = r[j][i];
        }
        m[i][3] = -(0..3).map(|k| r[k][i] * t[k]).sum::<f64>();
    }
    m[3][3] = 1.0;
    m
}

fn as_f64s(v: &Value) -> Vec<f64> {
    match v {
        Value::Array(a) => a.iter().flat_map(as_f64s).collect(),
        other => vec![other.as_f64().unwrap()],
    }
}

fn mat4_mul(a: &[f64], b: &[f64]) -> Vec<f64> {
    let mut out = vec![0.0; 16];
    for i in 0..4 {
        for j in 0..4 {
            out[4 * i + j] = (0..4).map(|k| a[4 * i + k] * b[4 * k + j]).sum();
        }
    }
    out
}

#[test]
fn shard_contents_match_the_manifest() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    generate_ok(&fixtures(), &bank, &["--quiet"]);
    let shard = Shard::of(&bank, 0);
    let frames = read_manifest(&fixtures());
    let cameras = read_cameras(&fixtures());
    let (f, k, h, w) = (6, 10, FIXTURE_H, FIXTURE_W);

    assert_eq!(shard.meta("format"), "viewbank/1");
    let ids: Vec<&str> = frames.iter().map(|fr| fr["id"].as_str().unwrap()).collect();
    assert_eq!(shard.frame_ids(), ids);
    assert_eq!(shard.i64s("frame_index"), vec![0, 1, 2, 3, 4, 5]);
    let episodes: Vec<Value> = frames.iter().map(|fr| fr["episode"].clone()).collect();
    assert_eq!(shard.meta_json("episodes"), Value::Array(episodes));
    let instructions: Vec<Value> = frames.iter().map(|fr| fr["instruction"].clone()).collect();
    assert_eq!(shard.meta_json("instructions"), Value::Array(instructions));
    let config: Value = shard.meta_json("config");
    assert_eq!(config, read_index(&bank)["config"]);
    assert_eq!(config["format"], "viewbank/1");

    // Pass-through fields, as f32.
    assert_eq!(shard.shape("actions"), vec![f, 8, 8]);
    assert_eq!(shard.dtype("actions"), "F32");
    let actions: Vec<f32> = frames
        .iter()
        .flat_map(|fr| as_f64s(&fr["actions"]))
        .map(|x| x as f32)
        .collect();
    assert_eq!(shard.f32s("actions"), actions);
    assert_eq!(shard.shape("state"), vec![f, 8]);
    let state: Vec<f32> = frames
        .iter()
        .flat_map(|fr| as_f64s(&fr["state"]))
        .map(|x| x as f32)
        .collect();
    assert_eq!(shard.f32s("state"), state);

    // The stored source images are the input images (the PNGs decode losslessly).
    for (i, fr) in frames.iter().enumerate() {
        let img = image::open(fixtures().join(fr["image"].as_str().unwrap()))
            .unwrap()
            .into_rgb8();
        assert_eq!(
            shard.frame_raw("source_image", i),
            img.as_raw().as_slice(),
            "source_image of {}",
            ids[i]
        );
    }

    // Intrinsics: the camera's K, or the frame's own (ep1/001 has fx = fy = 99).
    let intr = shard.f64s("intrinsics");
    for (i, fr) in frames.iter().enumerate() {
        let cam = &cameras[fr["camera"].as_str().unwrap()];
        let kk = as_f64s(fr.get("K").unwrap_or(&cam["K"]));
        assert_eq!(&intr[9 * i..9 * i + 9], kk.as_slice(), "K of {}", ids[i]);
    }
    assert_eq!(intr[9 * 4], 99.0);

    // cam_from_robot: `front` gives robot_from_cam as translation + quaternion (inverted here
    // by hand), `side` gives cam_from_robot as a matrix (stored as is).
    let c_r = shard.f64s("cam_from_robot");
    for (i, fr) in frames.iter().enumerate() {
        let cam = &cameras[fr["camera"].as_str().unwrap()];
        let expected: Vec<f64> = if let Some(m) = cam.get("cam_from_robot") {
            as_f64s(m)
        } else {
            let pose = &cam["robot_from_cam"];
            let t = as_f64s(&pose["translation"]);
            let q = as_f64s(&pose["quaternion_xyzw"]);
            cam_from_robot_of_quaternion([t[0], t[1], t[2]], [q[0], q[1], q[2], q[3]])
                .iter()
                .flatten()
                .copied()
                .collect()
        };
        let got = &c_r[16 * i..16 * i + 16];
        for (a, b) in got.iter().zip(&expected) {
            assert!(
                (a - b).abs() < 1e-12,
                "cam_from_robot of {}: {got:?} vs {expected:?}",
                ids[i]
            );
        }
    }

    // cam_k_from_robot = cam_k_from_cam · cam_from_robot, ΔT within the default bounds.
    let d = shard.f64s("cam_k_from_cam");
    let kr = shard.f64s("cam_k_from_robot");
    for i in 0..f {
        for v in 0..k {
            let j = i * k + v;
            let dt = &d[16 * j..16 * j + 16];
            let composed = mat4_mul(dt, &c_r[16 * i..16 * i + 16]);
            for (a, b) in composed.iter().zip(&kr[16 * j..16 * j + 16]) {
                assert!((a - b).abs() < 1e-12);
            }
            let t = (dt[3] * dt[3] + dt[7] * dt[7] + dt[11] * dt[11]).sqrt();
            assert!(t <= 0.15 + 1e-12, "translation {t}");
            let cos = ((dt[0] + dt[5] + dt[10] - 1.0) / 2.0).clamp(-1.0, 1.0);
            assert!(cos.acos().to_degrees() <= 10.0 + 1e-6);
            assert_eq!(&dt[12..16], &[0.0, 0.0, 0.0, 1.0]);
        }
    }

    // Masks are 0/1, empty pixels black, coverage = mask mean.
    let masks = shard.raw("masks");
    let views = shard.raw("views");
    let cov = shard.f32s("coverage");
    let n = h * w;
    for j in 0..f * k {
        let m = &masks[j * n..(j + 1) * n];
        assert!(m.iter().all(|&x| x <= 1));
        let valid = m.iter().filter(|&&x| x == 1).count();
        assert_eq!(cov[j], (valid as f64 / n as f64) as f32);
        for (p, &mv) in m.iter().enumerate() {
            if mv == 0 {
                assert_eq!(&views[3 * (j * n + p)..3 * (j * n + p) + 3], &[0, 0, 0]);
            }
        }
    }
}

#[test]
fn identity_perturbation_reproduces_the_source() {
    // With both bounds 0, ΔT is the identity and every valid pixel (all of them in the fixtures)
    // shows its own source colour.
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    generate_ok(
        &fixtures(),
        &bank,
        &[
            "--quiet",
            "--max-translation",
            "0",
            "--max-rotation",
            "0",
            "--views",
            "2",
        ],
    );
    assert_verifies(&bank);
    let shard = Shard::of(&bank, 0);
    let n = FIXTURE_W * FIXTURE_H;
    let identity: Vec<f64> = (0..16)
        .map(|i| if i % 5 == 0 { 1.0 } else { 0.0 })
        .collect();
    let d = shard.f64s("cam_k_from_cam");
    assert!(d.chunks(16).all(|m| m == identity.as_slice()));
    let c_r = shard.f64s("cam_from_robot");
    let kr = shard.f64s("cam_k_from_robot");
    for i in 0..FIXTURE_FRAMES {
        let src = shard.frame_raw("source_image", i);
        let views = shard.frame_raw("views", i);
        let masks = shard.frame_raw("masks", i);
        for v in 0..2 {
            assert_eq!(
                &views[3 * n * v..3 * n * (v + 1)],
                src,
                "frame {i} view {v}"
            );
            assert!(masks[n * v..n * (v + 1)].iter().all(|&m| m == 1));
            assert_eq!(
                &kr[16 * (2 * i + v)..16 * (2 * i + v + 1)],
                &c_r[16 * i..16 * i + 16]
            );
        }
    }
    assert!(shard.f32s("coverage").iter().all(|&c| c == 1.0));
}

#[test]
fn json_summary_goes_to_stdout() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    let run = generate_ok(&fixtures(), &bank, &["--json"]);
    let s = run.json();
    assert_eq!(s["status"], "ok");
    assert_eq!(s["partition"], "0/1");
    assert_eq!(s["manifest_frames"], 6);
    assert_eq!(s["shards_in_partition"], 1);
    assert_eq!(s["shards_written"], 1);
    assert_eq!(s["shards_kept"], 0);
    assert_eq!(s["frames_processed"], 6);
    assert_eq!(s["frames_written"], 6);
    assert_eq!(s["frames_failed"], 0);
    assert_eq!(s["failed"], json!([]));
    assert_eq!(s["views_written"], 60);
    assert_eq!(
        s["bytes_written"],
        std::fs::metadata(bank.join(SHARD0)).unwrap().len()
    );
    assert_eq!(s["index_written"], true);
    assert!(s["elapsed_s"].as_f64().unwrap() > 0.0);
    assert!(s["views_per_s"].as_f64().unwrap() > 0.0);
    // The human summary stays on stderr.
    assert!(run.stderr.contains("6 frames written"));
}

#[test]
fn worker_threads_follow_the_task_cores_and_the_output_size() {
    let tmp = tempfile::tempdir().unwrap();
    let slurm = [("SLURM_JOB_ID", "7"), ("SLURM_CPUS_PER_TASK", "3")];
    let cases: [(&[&str], u64); 3] = [
        // Full size: one core is left to the writer.
        (&[], 2),
        // A quarter of the pixels: rendering dominates, every core renders.
        (&["--resize", "48x36"], 3),
        (&["--threads", "5"], 5),
    ];
    for (i, (extra, expected)) in cases.into_iter().enumerate() {
        let bank = tmp.path().join(format!("bank{i}"));
        let mut args: Vec<std::ffi::OsString> = vec![
            "generate".into(),
            fixtures().into(),
            "--out".into(),
            bank.into(),
            "--json".into(),
        ];
        args.extend(extra.iter().map(Into::into));
        let run = viewbank_env(&args, &slurm);
        run.expect_code(0);
        assert_eq!(run.json()["worker_threads"], expected, "{extra:?}");
    }
}

#[test]
fn quiet_prints_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let run = generate_ok(&fixtures(), &tmp.path().join("a"), &["--quiet"]);
    assert_eq!((run.stdout.as_str(), run.stderr.as_str()), ("", ""));
    let run = generate_ok(&fixtures(), &tmp.path().join("b"), &["-q"]);
    assert_eq!((run.stdout.as_str(), run.stderr.as_str()), ("", ""));
    // --quiet --json: the JSON summary only.
    let run = generate_ok(&fixtures(), &tmp.path().join("c"), &["--quiet", "--json"]);
    assert_eq!(run.stderr, "");
    assert_eq!(run.json()["frames_written"], 6);
    // Failed frames are not reported on stderr either.
    let run = generate(
        &fixtures(),
        &tmp.path().join("d"),
        &["--quiet", "--min-coverage", "0.99", "--max-attempts", "10"],
    );
    run.expect_code(3);
    assert_eq!((run.stdout.as_str(), run.stderr.as_str()), ("", ""));
}

#[test]
fn coverage_failures_exit_3_and_are_recorded() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    let run = generate(
        &fixtures(),
        &bank,
        &["--min-coverage", "0.99", "--max-attempts", "10", "--json"],
    );
    run.expect_code(3);
    assert_no_temp_files(&bank);
    let s = run.json();
    assert_eq!(s["status"], "some_failed");
    assert_eq!(s["frames_failed"], 6);
    assert_eq!(s["frames_written"], 0);
    let ids: Vec<&str> = [
        "ep0/000", "ep0/001", "ep0/002", "ep1/000", "ep1/001", "ep1/002",
    ]
    .into();
    let expected: Vec<Value> = ids
        .iter()
        .enumerate()
        .map(|(i, id)| json!({"id": id, "frame_index": i, "reason": "coverage"}))
        .collect();
    assert_eq!(s["failed"], Value::Array(expected.clone()));
    let index = read_index(&bank);
    assert_eq!(index["failed"], Value::Array(expected));
    assert_eq!(index["frames_written"], 0);
    assert_eq!(index["coverage"], Value::Null);
    // Each failure is reported on stderr, and the run went on to the summary.
    for id in ids {
        assert!(
            run.stderr.contains(&format!("frame {id} failed: coverage")),
            "{}",
            run.stderr
        );
    }
    assert!(run.stderr_lines().last().unwrap().contains("6 failed"));
    assert_verifies(&bank);
    let text = viewbank([OsStr::new("inspect"), bank.as_os_str()]);
    assert!(text.stdout.contains("failures      6"));
    assert!(text.stdout.contains("  ep1/002 (frame 5): coverage"));
}

/// Keeps only the left third of a 16-bit depth PNG valid (zero elsewhere).
fn keep_left_third(path: &Path) {
    let depth = read_depth_png(path);
    let (w, h) = depth.dimensions();
    write_depth_png(path, w, h, |x, y| {
        if x < w / 3 {
            depth.get_pixel(x, y)[0]
        } else {
            0
        }
    });
}

#[test]
fn a_frame_short_of_coverage_is_skipped_and_the_run_goes_on() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_fixtures(tmp.path());
    keep_left_third(&ds.join("depth/ep0_001.png"));
    let bank = tmp.path().join("bank");
    let run = generate(&ds, &bank, &["--json"]);
    run.expect_code(3);
    assert_no_temp_files(&bank);
    let failed = json!([{"id": "ep0/001", "frame_index": 1, "reason": "coverage"}]);
    assert_eq!(run.json()["failed"], failed);
    let index = read_index(&bank);
    assert_eq!(index["failed"], failed);
    assert_eq!(index["frames_written"], 5);
    assert_eq!(index["shards"][0]["frames"], 5);
    let shard = Shard::of(&bank, 0);
    assert_eq!(shard.i64s("frame_index"), vec![0, 2, 3, 4, 5]);
    assert_eq!(
        shard.frame_ids(),
        vec!["ep0/000", "ep0/002", "ep1/000", "ep1/001", "ep1/002"]
    );
    assert_eq!(shard.meta_json("episodes").as_array().unwrap().len(), 5);
    assert_eq!(shard.shape("actions")[0], 5);
    assert_eq!(shard.shape("views"), vec![5, 10, 72, 96, 3]);
    assert_verifies(&bank);
    // ep0/000's views went to disk before ep0/001 failed; the shard was then rewritten with
    // five frames. Every frame holds what a run without the failure gives it.
    let clean = tmp.path().join("clean");
    generate_ok(&fixtures(), &clean, &["--quiet"]);
    let clean = Shard::of(&clean, 0);
    for name in [
        "views",
        "masks",
        "source_image",
        "coverage",
        "cam_k_from_cam",
    ] {
        for (i, j) in [(0, 0), (1, 2), (4, 5)] {
            assert!(
                shard.frame_raw(name, i) == clean.frame_raw(name, j),
                "{name} of frame {j} differs"
            );
        }
    }
}

#[test]
fn fail_fast_aborts_with_exit_1_and_writes_no_shard() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    let run = generate(
        &fixtures(),
        &bank,
        &[
            "--min-coverage",
            "0.99",
            "--max-attempts",
            "10",
            "--fail-fast",
            "--quiet",
        ],
    );
    run.expect_code(1);
    let lines = run.stderr_lines();
    assert_eq!(lines.len(), 1, "{lines:?}");
    assert!(
        lines[0].contains("--fail-fast") && lines[0].contains("coverage"),
        "{}",
        lines[0]
    );
    assert!(
        lines[0].contains("ep0/000"),
        "the first failed frame is named: {}",
        lines[0]
    );
    assert_eq!(shard_names(&bank), Vec::<String>::new());
    assert!(!bank.join("index.json").exists());
    assert_no_temp_files(&bank);

    // A failure in a later shard keeps the shards made before it, and no later ones.
    let tmp2 = tempfile::tempdir().unwrap();
    let ds = copy_fixtures(tmp2.path());
    keep_left_third(&ds.join("depth/ep1_001.png"));
    let bank = tmp2.path().join("bank");
    let run = generate(
        &ds,
        &bank,
        &["--fail-fast", "--frames-per-shard", "2", "--quiet"],
    );
    run.expect_code(1);
    assert!(run.stderr.contains("ep1/001"), "{}", run.stderr);
    for name in shard_names(&bank) {
        assert_ne!(
            name, "shard-00002.safetensors",
            "shard of the failed frame was written"
        );
    }
    assert_no_temp_files(&bank);
    // Without --fail-fast the same input finishes with exit 3.
    generate(&ds, &bank, &["--frames-per-shard", "2", "--quiet"]).expect_code(3);
    assert_eq!(shard_names(&bank).len(), 3);
    assert_verifies(&bank);
}

#[test]
fn a_frame_without_valid_depth_fails_with_no_geometry() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_fixtures(tmp.path());
    // 16-bit PNG of zeros for ep0/001; .npy of NaN, ±inf, negatives and zeros for ep1/000.
    write_depth_png(&ds.join("depth/ep0_001.png"), 96, 72, |_, _| 0);
    let bad = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -1.0, 0.0, -0.0];
    let data: Vec<f32> = (0..96 * 72).map(|i| bad[i % bad.len()]).collect();
    std::fs::write(
        ds.join("depth/ep1_000.npy"),
        viewbank::npy::write_f32_2d(72, 96, &data),
    )
    .unwrap();
    let bank = tmp.path().join("bank");
    let run = generate(&ds, &bank, &["--json"]);
    run.expect_code(3);
    assert_no_temp_files(&bank);
    let failed = json!([
        {"id": "ep0/001", "frame_index": 1, "reason": "no geometry"},
        {"id": "ep1/000", "frame_index": 3, "reason": "no geometry"},
    ]);
    assert_eq!(run.json()["failed"], failed);
    assert_eq!(read_index(&bank)["failed"], failed);
    assert_eq!(read_index(&bank)["frames_written"], 4);
    assert!(
        run.stderr.contains("frame ep0/001 failed: no geometry"),
        "{}",
        run.stderr
    );
    assert_eq!(Shard::of(&bank, 0).i64s("frame_index"), vec![0, 2, 4, 5]);
    assert_verifies(&bank);
    let text = viewbank([OsStr::new("inspect"), bank.as_os_str()]);
    assert!(
        text.stdout.contains("  ep1/000 (frame 3): no geometry"),
        "{}",
        text.stdout
    );
}

#[test]
fn invalid_flags_are_usage_errors() {
    let tmp = tempfile::tempdir().unwrap();
    // (flags, a word the message must contain)
    let cases: &[(&[&str], &str)] = &[
        (&["--max-translation", "-0.1"], "--max-translation"),
        (&["--min-translation", "-1"], "--min-translation"),
        (&["--max-rotation", "-5"], "--max-rotation"),
        (&["--min-rotation", "-1"], "--min-rotation"),
        (&["--max-translation", "inf"], "--max-translation"),
        (&["--max-translation", "NaN"], "--max-translation"),
        (
            &["--min-translation", "0.2", "--max-translation", "0.1"],
            "--min-translation",
        ),
        (
            &["--min-rotation", "5", "--max-rotation", "2"],
            "--min-rotation",
        ),
        (&["--max-rotation", "181"], "--max-rotation"),
        (&["--min-coverage", "1.01"], "--min-coverage"),
        (&["--min-coverage=-0.1"], "--min-coverage"),
        (&["--min-coverage", "-0.1"], "-0"),
        (&["--min-coverage", "NaN"], "--min-coverage"),
        (&["--min-coverage", "abc"], "--min-coverage"),
        (&["--views", "0"], "--views"),
        (&["--views", "-1"], "-1"),
        (&["--max-attempts", "5"], "--max-attempts"),
        (&["--frames-per-shard", "0"], "--frames-per-shard"),
        (&["--partition", "2/2"], "--partition"),
        (&["--partition", "0/0"], "--partition"),
        (&["--partition", "abc"], "--partition"),
        (&["--partition", "1"], "--partition"),
        (&["--partition", "x/2"], "--partition"),
        (&["--partition", "1/y"], "--partition"),
        (&["--partition", "slurm"], "SLURM_ARRAY_TASK_ID"),
        (&["--resize", "0x10"], "--resize"),
        (&["--resize", "10x0"], "--resize"),
        (&["--resize", "12"], "--resize"),
        (&["--resize", "axb"], "--resize"),
        (&["--resize", "10x"], "--resize"),
        (&["--resize=-4x4"], "--resize"),
        (&["--seed", "-1"], "-1"),
        (&["--threads", "many"], "--threads"),
        (&["--no-such-flag"], "--no-such-flag"),
    ];
    for (i, (flags, word)) in cases.iter().enumerate() {
        let bank = tmp.path().join(format!("bank{i}"));
        let run = generate(&fixtures(), &bank, flags);
        assert_eq!(
            run.code, 2,
            "{flags:?}: exit {}; stderr: {}",
            run.code, run.stderr
        );
        assert!(run.stdout.is_empty(), "{flags:?}: stdout {}", run.stdout);
        assert!(
            run.stderr.contains(word),
            "{flags:?}: message lacks {word:?}: {}",
            run.stderr
        );
        assert!(shard_names(&bank).is_empty(), "{flags:?} wrote shards");
    }
    // Bad settings are caught before the output directory is touched.
    for (i, (flags, _)) in cases.iter().enumerate() {
        assert!(
            !tmp.path().join(format!("bank{i}")).exists(),
            "{flags:?} created --out"
        );
    }
    // Missing operands are usage errors too.
    viewbank(["generate", "fixtures/tabletop"]).expect_code(2);
    viewbank(["generate"]).expect_code(2);
    viewbank(Vec::<&str>::new()).expect_code(2);
    viewbank(["frobnicate"]).expect_code(2);
    // --help and --version succeed on stdout.
    let help = viewbank(["generate", "--help"]);
    help.expect_code(0);
    for flag in [
        "--out",
        "--views",
        "--min-coverage",
        "--max-attempts",
        "--max-translation",
        "--min-translation",
        "--max-rotation",
        "--min-rotation",
        "--seed",
        "--frames-per-shard",
        "--resize",
        "--partition",
        "--threads",
        "--overwrite",
        "--fail-fast",
        "--strict-manifest",
        "--quiet",
        "--json",
    ] {
        assert!(help.stdout.contains(flag), "--help lacks {flag}");
    }
    let v = viewbank(["--version"]);
    v.expect_code(0);
    assert!(v.stdout.contains(env!("CARGO_PKG_VERSION")));
}

#[test]
fn a_missing_dataset_is_an_error() {
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("nope");
    let run = generate(&missing, &tmp.path().join("bank"), &["--quiet"]);
    run.expect_code(1);
    assert_eq!(run.stderr_lines().len(), 1);
    assert!(run.stderr.contains("cameras.json"), "{}", run.stderr);
}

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
    assert!(run.stderr.contains("dataset_sha256"), "{}", run.stderr);
    // --overwrite with the same config keeps the shards (nothing to replace).
    let run = generate(
        &fixtures(),
        &bank,
        &["--seed", "1", "--overwrite", "--json"],
    );
    run.expect_code(0);
    assert_eq!(run.json()["shards_kept"], 1);
}

#[test]
fn resize_renders_at_the_new_size_with_scaled_intrinsics() {
    let tmp = tempfile::tempdir().unwrap();
    let frames = read_manifest(&fixtures());
    let cameras = read_cameras(&fixtures());
    for (w2, h2) in [(48usize, 36usize), (64, 40), (100, 75)] {
        let bank = tmp.path().join(format!("bank{w2}x{h2}"));
        let size = format!("{w2}x{h2}");
        generate_ok(
            &fixtures(),
            &bank,
            &["--resize", &size, "--views", "3", "--quiet"],
        );
        assert_verifies(&bank);
        let index = read_index(&bank);
        assert_eq!(
            (index["width"].clone(), index["height"].clone()),
            (json!(w2), json!(h2))
        );
        assert_eq!(index["config"]["resize"], json!([w2, h2]));
        let shard = Shard::of(&bank, 0);
        // Images first when W·H is a multiple of 8, else last; every tensor's data starts at a
        // multiple of its element size.
        assert_eq!(
            shard.header.order[0] == "views",
            (w2 * h2) % 8 == 0,
            "{size}"
        );
        for (name, t) in &shard.header.tensors {
            let at = shard.header.data_start as usize + t.data_offsets.0;
            assert_eq!(at % t.dtype.size(), 0, "{size}: {name} at {at}");
        }
        assert_eq!(shard.shape("source_image"), vec![6, h2, w2, 3]);
        assert_eq!(shard.shape("views"), vec![6, 3, h2, w2, 3]);
        assert_eq!(shard.shape("masks"), vec![6, 3, h2, w2]);
        // CONVENTIONS.md: sx = W'/W, fx' = fx·sx, s' = s·sx, cx' = (cx + 0.5)·sx − 0.5; same in y.
        let intr = shard.f64s("intrinsics");
        for (i, fr) in frames.iter().enumerate() {
            let cam = &cameras[fr["camera"].as_str().unwrap()];
            let k = as_f64s(fr.get("K").unwrap_or(&cam["K"]));
            let sx = w2 as f64 / 96.0;
            let sy = h2 as f64 / 72.0;
            let expected = [
                k[0] * sx,
                k[1] * sx,
                (k[2] + 0.5) * sx - 0.5,
                0.0,
                k[4] * sy,
                (k[5] + 0.5) * sy - 0.5,
                0.0,
                0.0,
                1.0,
            ];
            for (a, b) in intr[9 * i..9 * i + 9].iter().zip(expected) {
                assert!((a - b).abs() < 1e-12, "{size} frame {i}: {a} vs {b}");
            }
        }
        if (w2, h2) == (48, 36) {
            assert_eq!(
                &intr[..9],
                &[45.0, 0.0, 23.5, 0.0, 45.0, 17.5, 0.0, 0.0, 1.0]
            );
        }
    }
    // An identity ΔT at the new size covers the whole image with the resized K.
    let bank = tmp.path().join("identity");
    generate_ok(
        &fixtures(),
        &bank,
        &[
            "--resize",
            "48x36",
            "--max-translation",
            "0",
            "--max-rotation",
            "0",
            "--views",
            "1",
            "-q",
        ],
    );
    let cov = Shard::of(&bank, 0).f32s("coverage");
    assert!(cov.iter().all(|&c| c == 1.0), "{cov:?}");
}

#[test]
fn frames_per_shard_splits_the_manifest() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    generate_ok(&fixtures(), &bank, &["--frames-per-shard", "4", "--quiet"]);
    assert_eq!(
        file_names(&bank),
        vec![
            "index.json",
            "shard-00000.safetensors",
            "shard-00001.safetensors"
        ]
    );
    let s0 = Shard::of(&bank, 0);
    let s1 = Shard::of(&bank, 1);
    assert_eq!(s0.i64s("frame_index"), vec![0, 1, 2, 3]);
    assert_eq!(s1.i64s("frame_index"), vec![4, 5]);
    assert_eq!(
        s0.frame_ids(),
        vec!["ep0/000", "ep0/001", "ep0/002", "ep1/000"]
    );
    assert_eq!(s1.frame_ids(), vec!["ep1/001", "ep1/002"]);
    assert_eq!((s0.meta("shard"), s1.meta("shard")), ("0", "1"));
    assert_eq!(
        (s0.meta("first_frame_index"), s1.meta("first_frame_index")),
        ("0", "4")
    );
    assert_eq!(s0.meta("manifest_frames"), "6");
    assert_eq!(s1.shape("views"), vec![2, 10, 72, 96, 3]);
    let index = read_index(&bank);
    let entries: Vec<(Value, Value, Value)> = index["shards"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            (
                s["file"].clone(),
                s["frames"].clone(),
                s["first_frame_index"].clone(),
            )
        })
        .collect();
    assert_eq!(
        entries,
        vec![
            (json!("shard-00000.safetensors"), json!(4), json!(0)),
            (json!("shard-00001.safetensors"), json!(2), json!(4)),
        ]
    );
    assert_verifies(&bank);
    // One frame per shard: six shards.
    let bank = tmp.path().join("one");
    generate_ok(
        &fixtures(),
        &bank,
        &["--frames-per-shard", "1", "--views", "1", "-q"],
    );
    assert_eq!(shard_names(&bank).len(), 6);
    assert_eq!(Shard::of(&bank, 5).i64s("frame_index"), vec![5]);
    assert_verifies(&bank);
}

#[test]
fn seed_views_and_bounds_reach_the_bank() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    generate_ok(
        &fixtures(),
        &bank,
        &[
            "--views",
            "4",
            "--min-coverage",
            "0.3",
            "--max-attempts",
            "40",
            "--seed",
            "17",
            "--min-translation",
            "0.05",
            "--max-translation",
            "0.1",
            "--min-rotation",
            "2",
            "--max-rotation",
            "4",
            "--threads",
            "3",
            "-q",
        ],
    );
    assert_verifies(&bank);
    let cfg = read_index(&bank)["config"].clone();
    assert_eq!(cfg["views"], 4);
    assert_eq!(cfg["min_coverage"], 0.3);
    assert_eq!(cfg["max_attempts"], 40);
    assert_eq!(cfg["seed"], 17);
    assert_eq!(cfg["min_translation_m"], 0.05);
    assert_eq!(cfg["max_translation_m"], 0.1);
    assert_eq!(cfg["min_rotation_deg"], 2.0);
    assert_eq!(cfg["max_rotation_deg"], 4.0);
    let shard = Shard::of(&bank, 0);
    assert_eq!(shard.shape("cam_k_from_cam"), vec![6, 4, 4, 4]);
    for m in shard.f64s("cam_k_from_cam").chunks(16) {
        let t = (m[3] * m[3] + m[7] * m[7] + m[11] * m[11]).sqrt();
        assert!((0.05 - 1e-12..=0.1 + 1e-12).contains(&t), "translation {t}");
        let cos = ((m[0] + m[5] + m[10] - 1.0) / 2.0).clamp(-1.0, 1.0);
        let a = cos.acos().to_degrees();
        assert!((2.0 - 1e-6..=4.0 + 1e-6).contains(&a), "rotation {a}");
    }
    assert!(shard.f32s("coverage").iter().all(|&c| c >= 0.3));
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
fn blank_lines_are_not_frames() {
    // frame_index counts the manifest's non-empty lines only.
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_fixtures(tmp.path());
    let lines = manifest_lines(&ds);
    let spaced: Vec<String> = lines
        .iter()
        .flat_map(|l| ["".into(), l.clone(), "  ".into()])
        .collect();
    std::fs::write(ds.join("frames.jsonl"), spaced.join("\n") + "\n\n").unwrap();
    let bank = tmp.path().join("bank");
    generate_ok(
        &ds,
        &bank,
        &["-q", "--views", "1", "--frames-per-shard", "4"],
    );
    assert_eq!(read_index(&bank)["manifest_frames"], 6);
    assert_eq!(Shard::of(&bank, 0).i64s("frame_index"), vec![0, 1, 2, 3]);
    assert_eq!(Shard::of(&bank, 1).i64s("frame_index"), vec![4, 5]);
    assert_verifies(&bank);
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
fn frames_of_different_sizes_need_resize() {
    // The side camera at half size: its images and depth maps downsampled (nearest).
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_fixtures(tmp.path());
    edit_camera(&ds, "side", |m| {
        m.insert("width".into(), json!(48));
        m.insert("height".into(), json!(36));
        m.insert(
            "K".into(),
            json!([[45.0, 0.0, 23.5], [0.0, 45.0, 17.5], [0.0, 0.0, 1.0]]),
        );
    });
    let nearest = image::imageops::FilterType::Nearest;
    for rel in ["rgb/ep1_000.png", "rgb/ep1_002.jpg"] {
        let img = image::open(ds.join(rel)).unwrap().into_rgb8();
        image::imageops::resize(&img, 48, 36, nearest)
            .save(ds.join(rel))
            .unwrap();
    }
    let depth = read_depth_png(&ds.join("depth/ep1_002.png"));
    image::imageops::resize(&depth, 48, 36, nearest)
        .save(ds.join("depth/ep1_002.png"))
        .unwrap();
    let a =
        viewbank::npy::read_f32_2d(&std::fs::read(ds.join("depth/ep1_000.npy")).unwrap()).unwrap();
    let small: Vec<f32> = (0..36 * 48)
        .map(|i| a.data[(i / 48) * 2 * 96 + (i % 48) * 2])
        .collect();
    std::fs::write(
        ds.join("depth/ep1_000.npy"),
        viewbank::npy::write_f32_2d(36, 48, &small),
    )
    .unwrap();

    let bank = tmp.path().join("bank");
    let run = generate(&ds, &bank, &["-q"]);
    run.expect_code(1);
    assert_eq!(run.stderr_lines().len(), 1, "{}", run.stderr);
    assert!(run.stderr.contains("--resize"), "{}", run.stderr);
    assert!(
        run.stderr
            .contains(&ds.join("frames.jsonl").display().to_string())
    );
    assert!(shard_names(&bank).is_empty());

    generate_ok(
        &ds,
        &bank,
        &[
            "-q",
            "--resize",
            "64x48",
            "--views",
            "2",
            "--min-coverage",
            "0.3",
        ],
    );
    assert_verifies(&bank);
    let intr = Shard::of(&bank, 0).f64s("intrinsics");
    // ep0/000 (front, 96x72 → 64x48) and ep1/000 (side, 48x36 → 64x48).
    let (s96, s48) = (64.0 / 96.0, 64.0 / 48.0);
    assert!((intr[0] - 90.0 * s96).abs() < 1e-12 && (intr[2] - (48.0 * s96 - 0.5)).abs() < 1e-12);
    assert!((intr[27] - 45.0 * s48).abs() < 1e-12);
    assert!((intr[29] - (24.0 * s48 - 0.5)).abs() < 1e-12);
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

#[test]
fn a_closed_stdout_is_not_an_error() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    generate_ok(&fixtures(), &bank, &["-q"]);
    for args in [
        vec!["inspect", "--json"],
        vec!["inspect"],
        vec!["verify", "--json"],
    ] {
        let mut child = std::process::Command::new(BIN)
            .args(&args[..1])
            .arg(&bank)
            .args(&args[1..])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        drop(child.stdout.take()); // the reader goes away before anything is written
        let out = child.wait_with_output().unwrap();
        assert_eq!(
            out.status.code(),
            Some(0),
            "{args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(
            out.stderr.is_empty(),
            "{args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

/// Runs `viewbank ARGS` on a pseudo-terminal (util-linux `script`) and returns what it showed.
#[cfg(target_os = "linux")]
fn on_a_terminal(args: &[&str]) -> String {
    let script = Path::new("/usr/bin/script");
    assert!(
        script.exists(),
        "this test needs util-linux `script` for a pseudo-terminal"
    );
    let mut cmd = vec![BIN.to_string()];
    cmd.extend(args.iter().map(|a| format!("'{a}'")));
    let out = std::process::Command::new(script)
        .args(["-qfec", &cmd.join(" "), "/dev/null"])
        .stdin(std::process::Stdio::null())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[cfg(target_os = "linux")]
#[test]
fn a_progress_bar_on_a_terminal_plain_lines_otherwise() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = fixtures();
    let (ds, a, b) = (
        ds.to_str().unwrap(),
        tmp.path().join("a"),
        tmp.path().join("b"),
    );
    let flags = ["--resize", "320x240", "--min-coverage", "0"];
    let mut args = vec!["generate", ds, "--out", a.to_str().unwrap()];
    args.extend(flags);
    let shown = on_a_terminal(&args);
    for needle in [
        "frames",
        "views/s",
        "ETA",
        "\x1b[",
        "6 frames written (60 views)",
    ] {
        assert!(
            shown.contains(needle),
            "terminal output lacks {needle:?}: {shown:?}"
        );
    }
    args.push("--quiet");
    args[3] = b.to_str().unwrap();
    assert_eq!(on_a_terminal(&args), "");
    // Not a terminal: plain lines, no escape sequences.
    let run = generate_ok(&fixtures(), &tmp.path().join("c"), &flags);
    assert!(!run.stderr.contains('\x1b'), "{:?}", run.stderr);
    assert!(
        run.stderr
            .contains("viewbank: wrote shard-00000.safetensors"),
        "{}",
        run.stderr
    );
}

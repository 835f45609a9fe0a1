//! `viewbank generate` over `fixtures/tabletop`: what the bank holds — files, `index.json`,
//! `inspect`'s report, shard contents checked against the manifest with independent formulas,
//! `--resize`, `--frames-per-shard`, seeds, views and bounds.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::math::*;
use common::*;
use serde_json::{Value, json};
use std::ffi::OsStr;

const SHARD0: &str = "shard-00000.safetensors";

#[test]
fn happy_path_builds_a_bank_that_verify_accepts() {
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
    assert_verifies(&bank);
}

#[test]
fn index_json_records_the_shards_the_defaults_and_the_coverage() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    generate_ok(&fixtures(), &bank, &[]);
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
        shards[0]["blake3"],
        viewbank::bank::index::file_blake3(&bank.join(SHARD0)).unwrap()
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
}

#[test]
fn inspect_reports_the_bank_as_text_and_json() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    generate_ok(&fixtures(), &bank, &[]);
    let index = read_index(&bank);
    let shard_bytes = std::fs::read(bank.join(SHARD0)).unwrap();
    let mut cov: Vec<f64> = Shard::of(&bank, 0)
        .f32s("coverage")
        .iter()
        .map(|&c| f64::from(c))
        .collect();
    cov.sort_by(f64::total_cmp);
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
        // docs/FORMAT.md ("Conventions"): sx = W'/W, fx' = fx·sx, s' = s·sx, cx' = (cx + 0.5)·sx − 0.5; same in y.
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

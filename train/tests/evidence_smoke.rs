#![allow(clippy::unwrap_used, clippy::expect_used)]
//! Issue 6: the camera-displacement benchmark (`scripts/evidence/run.sh`) in its `--smoke` size,
//! so the pipeline cannot silently rot. The datasets come from the script (make_data.py), the
//! banks from the `viewbank` library with the script's smoke settings (this package cannot see
//! the `viewbank` binary; the script reuses complete banks), and training, evaluation and the
//! report from the script with this build's `viewbank-train`.
//!
//! Needs the project's Python environment (`bash scripts/setup-venv.sh`).

use std::path::{Path, PathBuf};
use std::process::Command;
use viewbank::render::Renderer;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn python() -> PathBuf {
    let py = root().join(".venv/bin/python");
    assert!(
        py.is_file(),
        "{} is missing: run `bash scripts/setup-venv.sh`",
        py.display()
    );
    py
}

fn run_sh(out: &Path, extra: &[&str]) {
    let res = Command::new("bash")
        .arg(root().join("scripts/evidence/run.sh"))
        .args(["--smoke", "--no-build", "--out"])
        .arg(out)
        .args(extra)
        .env("PYTHON", python())
        .env_remove("EVIDENCE_STEPS")
        .env_remove("EVIDENCE_BATCH")
        .env_remove("EVIDENCE_LR")
        .env_remove("EVIDENCE_TRAIN_SCENES")
        .env_remove("EVIDENCE_EVAL_SCENES")
        .env_remove("EVIDENCE_SEEDS")
        .env_remove("EVIDENCE_ORACLE_SEEDS")
        .env("VIEWBANK_TRAIN", env!("CARGO_BIN_EXE_viewbank-train"))
        // Banks are made below with the library; a call of the binary would fail loudly.
        .env("VIEWBANK", "/nonexistent/viewbank")
        .output()
        .expect("running run.sh");
    assert!(
        res.status.success(),
        "run.sh {extra:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&res.stdout),
        String::from_utf8_lossy(&res.stderr)
    );
}

/// What run.sh --smoke runs `viewbank generate` with: `--resize 32x24 --seed 0
/// --max-translation 0.15 --max-rotation 10` and the CLI's default renderer (the mesh),
/// `--views 2` for training, `--views 1 --min-coverage 0` per eval position.
fn bank(data: &Path, out: &Path, views: u32, min_coverage: f64) {
    bank_with_bounds(data, out, views, min_coverage, 0.15, 10.0);
}

/// [`bank`] with other perturbation bounds (the bounds row's bank: 0.35 m, 25°).
fn bank_with_bounds(data: &Path, out: &Path, views: u32, min_coverage: f64, t_m: f64, r_deg: f64) {
    bank_full(
        data,
        out,
        views,
        min_coverage,
        (t_m, r_deg),
        None,
        Renderer::default(),
    );
}

/// [`bank`] with everything said: bounds, hole filling (the hole rows' bank) and renderer
/// (the points row's bank).
fn bank_full(
    data: &Path,
    out: &Path,
    views: u32,
    min_coverage: f64,
    (t_m, r_deg): (f64, f64),
    fill_holes: Option<viewbank::fill::FillHoles>,
    render: Renderer,
) {
    let defaults = viewbank::pipeline::GenerateOptions::new(data, out);
    let opts = viewbank::pipeline::GenerateOptions {
        resize: Some((32, 24)),
        views,
        min_coverage,
        threads: 1,
        fill_holes,
        render,
        bounds: viewbank::perturb::PerturbationBounds {
            max_translation_m: t_m,
            max_rotation_deg: r_deg,
            ..defaults.bounds
        },
        ..defaults
    }
    .checked()
    .unwrap_or_else(|e| panic!("bad options: {e}"));
    viewbank::pipeline::generate(
        &opts,
        &viewbank::geometry::DepthFiles,
        &viewbank::progress::NoProgress,
    )
    .unwrap_or_else(|e| panic!("generating {}: {e}", out.display()));
}

fn json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn evidence_smoke_run_writes_every_variant_and_position() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path();
    run_sh(out, &["--stop-after", "data"]);

    // The datasets: the paper's four poses with the offsets, one training camera.
    let data = json(&out.join("data/data.json"));
    let want = [(0.0, 0.0), (11.1, 5.1), (22.2, 14.0), (30.5, 23.4)];
    for (p, (cm, deg)) in data["positions"].as_array().unwrap().iter().zip(want) {
        assert!((p["offset_cm"].as_f64().unwrap() - cm).abs() < 0.06, "{p}");
        assert!(
            (p["offset_deg"].as_f64().unwrap() - deg).abs() < 0.06,
            "{p}"
        );
        let q: Vec<f64> = p["robot_from_cam"]["quaternion_xyzw"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let norm = q.iter().map(|x| x * x).sum::<f64>().sqrt();
        assert!((norm - 1.0).abs() < 1e-6, "normalized quaternion: {q:?}");
    }
    let cams = json(&out.join("data/train/cameras.json"));
    assert_eq!(
        cams.as_object().unwrap().keys().collect::<Vec<_>>(),
        ["pos0"]
    );

    bank(&out.join("data/train"), &out.join("banks/train"), 2, 0.6);
    bank_with_bounds(
        &out.join("data/train"),
        &out.join("banks/train-wide"),
        2,
        0.6,
        0.35,
        25.0,
    );
    bank_full(
        &out.join("data/train"),
        &out.join("banks/train-filled"),
        2,
        0.6,
        (0.15, 10.0),
        Some(viewbank::fill::FillHoles::PushPull),
        Renderer::default(),
    );
    bank_full(
        &out.join("data/train"),
        &out.join("banks/train-points"),
        2,
        0.6,
        (0.15, 10.0),
        None,
        Renderer::Points,
    );
    // The oracle bank as run.sh makes it: oracle.py renders every view of the training bank
    // exactly, replace-views (here the library's) puts them in a copy of the bank.
    let views = out.join("oracle-views");
    let res = Command::new(python())
        .arg(root().join("scripts/evidence/oracle.py"))
        .arg("--data")
        .arg(out.join("data"))
        .arg("--bank")
        .arg(out.join("banks/train"))
        .arg("--out")
        .arg(&views)
        .output()
        .unwrap();
    assert!(
        res.status.success(),
        "oracle.py: {}",
        String::from_utf8_lossy(&res.stderr)
    );
    viewbank::replace::replace_views(
        &out.join("banks/train"),
        &views,
        &out.join("banks/train-oracle"),
        &viewbank::progress::NoProgress,
    )
    .unwrap();
    let report = viewbank::verify::verify_bank(&out.join("banks/train-oracle")).unwrap();
    assert!(report.ok(), "{:?}", report.problems);
    for k in 0..4 {
        bank(
            &out.join(format!("data/eval-pos{k}")),
            &out.join(format!("banks/eval-pos{k}")),
            1,
            0.0,
        );
    }
    run_sh(out, &[]);

    let variants = ["robot-frame", "oc-vla", "oc-vla++"];
    for v in variants {
        for k in 0..4 {
            let r = json(&out.join(format!("eval/ddpm/{v}/seed0/pos{k}.json")));
            assert_eq!(r["split"], "all");
            assert_eq!(r["frames"], 2, "two held-out scenes per position");
            assert_eq!(r["success_radius_cm"], 2.0);
            for kind in ["original", "synthesized"] {
                let s = &r[kind];
                let rate = s["success_rate"].as_f64().unwrap();
                assert!((0.0..=1.0).contains(&rate), "{kind} {rate}");
                assert_eq!(s["chunks"], 2);
                assert!(s["final_translation_cm"].as_f64().unwrap().is_finite());
                assert!(s["final_rotation_deg"].as_f64().unwrap() >= 0.0);
            }
            // Every evaluation runs --diagnose (the report's "using the image?" table).
            assert_eq!(r["diagnose"]["correlation"].as_array().unwrap().len(), 4);
        }
        // Camera-frame variants see the state in the camera frame, robot-frame ones do not.
        let ck = json(&out.join(format!("runs/ddpm/{v}/seed0/step-00000002/checkpoint.json")));
        let frame = if v == "robot-frame" {
            "robot"
        } else {
            "camera"
        };
        assert_eq!(ck["train"]["state_frame"], frame);
        assert_eq!(ck["policy"]["pool"], "spatial-softmax");
    }

    let md = std::fs::read_to_string(out.join("EVIDENCE.md")).unwrap();
    assert!(md.contains("SMOKE RUN"), "{md}");
    assert!(md.contains("TODO (human)"), "{md}");
    assert!(md.contains("| ddpm | robot-frame | 1 |") && md.contains("| ddpm | oc-vla++ | 1 |"));
    for k in 0..4 {
        assert!(md.contains(&format!("pos {k}")), "{md}");
    }
    // Each table row has a cell per position, each "mean ± spread".
    let row = md
        .lines()
        .find(|l| l.starts_with("| ddpm | oc-vla++"))
        .unwrap();
    assert_eq!(row.matches('±').count(), 4, "{row}");
    let png = std::fs::read(out.join("evidence.png")).unwrap();
    assert!(png.starts_with(b"\x89PNG\r\n\x1a\n"));

    // Issue #16: the bounds row — oc-vla++ on a bank with perturbations covering the eval
    // offsets — and the median table; the robot is drawn in every image.
    let wide = json(&out.join("banks/train-wide/index.json"));
    assert_eq!(wide["config"]["max_translation_m"], 0.35);
    assert_eq!(wide["config"]["max_rotation_deg"], 25.0);
    for k in 0..4 {
        let r = json(&out.join(format!("eval/ddpm/oc-vla++@wide-bounds/seed0/pos{k}.json")));
        assert!(
            r["original"]["final_translation_cm_median"]
                .as_f64()
                .is_some()
        );
    }
    assert!(md.contains("| ddpm | oc-vla++@wide-bounds | 1 |"), "{md}");
    // Issue #26: the hole rows — a filled bank, and hole-shaped masks on the originals.
    let filled = json(&out.join("banks/train-filled/index.json"));
    assert_eq!(filled["config"]["fill_holes"], "push-pull");
    for label in ["oc-vla++@fill-holes", "oc-vla++@hole-augment"] {
        for k in 0..4 {
            let r = json(&out.join(format!("eval/ddpm/{label}/seed0/pos{k}.json")));
            assert_eq!(r["frames"], 2, "{label}");
        }
        assert!(md.contains(&format!("| ddpm | {label} | 1 |")), "{md}");
    }
    let ck = json(&out.join("runs/ddpm/oc-vla++@hole-augment/seed0/step-00000002/checkpoint.json"));
    assert_eq!(ck["train"]["hole_augment"], 0.5);
    let ck = json(&out.join("runs/ddpm/oc-vla++@fill-holes/seed0/step-00000002/checkpoint.json"));
    assert_eq!(ck["train"]["hole_augment"], 0.0);
    assert!(md.contains("Hole rows (issue #26)"), "{md}");
    assert!(md.contains("translation error, median (cm)"), "{md}");
    // The diagnose table and the targets, as arithmetic on the tables.
    assert!(md.contains("Is the policy using the image?"), "{md}");
    let check = md
        .lines()
        .find(|l| l.starts_with("- ddpm oc-vla++ at position 0:"))
        .unwrap_or_else(|| panic!("no target line: {md}"));
    assert!(check.contains("within 5)"), "{check}");
    let check = md
        .lines()
        .find(|l| l.starts_with("- ddpm robot-frame at position 0:"))
        .unwrap_or_else(|| panic!("no target line: {md}"));
    assert!(check.contains("60 %"), "{check}");
    assert!(
        md.lines()
            .any(|l| l.starts_with("- ddpm position 3: oc-vla++ ")
                && l.contains("more than the spread")),
        "{md}"
    );
    // Issue #26: the renderer rows — a points bank and the oracle bank (the same poses, exact
    // views: masks all 1) — and the oracle-minus-mesh line.
    let points = json(&out.join("banks/train-points/index.json"));
    assert!(
        points["config"].get("render").is_none(),
        "points banks record no render"
    );
    let oracle = json(&out.join("banks/train-oracle/index.json"));
    let train = json(&out.join("banks/train/index.json"));
    assert_eq!(oracle["coverage"]["min"], 1.0);
    assert!(oracle["config"]["replaced_views"]["blake3"].is_string());
    assert_eq!(oracle["frames_written"], train["frames_written"]);
    for label in ["oc-vla++@points", "oc-vla++@oracle"] {
        for k in 0..4 {
            let r = json(&out.join(format!("eval/ddpm/{label}/seed0/pos{k}.json")));
            assert_eq!(r["frames"], 2, "{label}");
        }
        assert!(md.contains(&format!("| ddpm | {label} | 1 |")), "{md}");
    }
    assert!(md.contains("Renderer rows (issue #26)"), "{md}");
    assert!(
        md.lines()
            .any(|l| l.starts_with("- ddpm oracle views minus mesh views")),
        "{md}"
    );
    assert_eq!(data["robot_drawn"], true);
}

//! `viewbank export --to lerobot` against the real clients (docs/EXPORT.md): the export of a
//! LeRobot bank and of a directory bank loads in lerobot 0.4.4 and 0.6.1 (each in its own venv,
//! installed by scripts/setup-lerobot.sh) with every column equal to the bank's and every
//! image within the codec; `lerobot-train --policy.type=act` runs on it; our own LeRobot reader
//! reads it back; bad input is refused with nothing written.
#![allow(clippy::unwrap_used, clippy::expect_used)]
mod common;

use common::{generate_ok, viewbank, viewbank_env};
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use viewbank::bank::{BankFrame, read_frames, read_index};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn lerobot_fixture() -> PathBuf {
    repo().join("fixtures/lerobot/v30")
}

fn plane_model() -> String {
    repo()
        .join("fixtures/models/plane.onnx")
        .display()
        .to_string()
}

/// The Python of a lerobot venv made by scripts/setup-lerobot.sh (`VIEWBANK_LEROBOT_<V>`
/// overrides it); a missing one fails the test with the command that installs it.
fn lerobot_python(version: &str) -> PathBuf {
    let var = format!("VIEWBANK_LEROBOT_{}", version.replace('.', "_"));
    let p = std::env::var_os(&var).map_or_else(
        || repo().join(format!(".venv-lerobot-{version}/bin/python")),
        PathBuf::from,
    );
    assert!(
        p.exists(),
        "{} is missing: run `bash scripts/setup-lerobot.sh` (installs lerobot {version}; or set {var})",
        p.display()
    );
    p
}

/// A LeRobot bank of the committed fixture: both cameras, 2 views unless `extra` says otherwise.
fn lerobot_bank(dir: &Path, extra: &[&str]) -> PathBuf {
    let bank = dir.join("bank");
    let cal = repo().join("fixtures/lerobot/cameras.json");
    generate_ok(
        &lerobot_fixture(),
        &bank,
        &[
            "--calibration",
            cal.to_str().unwrap(),
            "--model",
            &plane_model(),
            "--views",
            "2",
            "--min-coverage",
            "0.05",
            "-q",
        ]
        .into_iter()
        .chain(extra.iter().copied())
        .collect::<Vec<_>>(),
    );
    bank
}

fn export(bank: &Path, out: &Path, extra: &[&str]) -> Value {
    common::export_json(bank, "lerobot", out, extra)
}

fn write_png(path: &Path, rgb: &[u8], w: u32, h: u32) {
    image::RgbImage::from_raw(w, h, rgb.to_vec())
        .unwrap()
        .save(path)
        .unwrap();
}

fn mat(m: &nalgebra::Matrix4<f64>) -> Vec<f64> {
    (0..16).map(|i| m[(i / 4, i % 4)]).collect()
}

/// The expected rows, computed from the bank independently of the exporter: rows are
/// `cameras.len()` consecutive frames; copy c of row r is global index c·R + r.
fn expected(
    bank: &Path,
    cameras: &[&str],
    dir: &Path,
    fps: f64,
    tasks: &[String],
    masks: bool,
) -> Value {
    let index = read_index(bank).unwrap();
    let (w, h, k) = (index.width, index.height, index.views as usize);
    let frames: Vec<BankFrame> = read_frames(bank).unwrap().map(Result::unwrap).collect();
    let rows: Vec<&[BankFrame]> = frames.chunks(cameras.len()).collect();
    let n = rows.len();
    // Episode positions and each row's position within its episode.
    let mut episodes: Vec<String> = Vec::new();
    let mut pos_in_ep = Vec::new();
    for r in &rows {
        let name = r[0].episode.clone().unwrap();
        if episodes.last() != Some(&name) {
            episodes.push(name);
            pos_in_ep.push(0usize);
        } else {
            pos_in_ep.push(pos_in_ep.last().unwrap() + 1);
        }
    }
    let ep_of = |r: usize| {
        let name = rows[r][0].episode.clone().unwrap();
        episodes.iter().position(|e| *e == name).unwrap()
    };
    let mut samples = Vec::new();
    for copy in 0..=k {
        for r in [0, n / 2, n - 1] {
            let rec = &rows[r][0].record;
            let e = ep_of(r);
            let mut floats = BTreeMap::new();
            let mut images = BTreeMap::new();
            if let Some(a) = &rec.actions {
                floats.insert(
                    "action".to_string(),
                    json!(a[..a.len() / rec.action_valid.as_ref().unwrap().len()]),
                );
            }
            if let Some(s) = &rec.state {
                floats.insert("observation.state".to_string(), json!(s));
            }
            let ts = rec
                .lerobot
                .map_or(pos_in_ep[r] as f64 / fps, |l| l.timestamp as f64);
            floats.insert("timestamp".into(), json!(ts));
            for (c, cam) in cameras.iter().enumerate() {
                let f = &rows[r][c].record;
                let (rgb, m) = if copy == 0 {
                    (&f.source_image, f.cam_from_robot)
                } else {
                    (&f.views[copy - 1], f.cam_k_from_robot[copy - 1])
                };
                let png = |c2: usize| dir.join(format!("expect-{c2}-{r}-{c}.png"));
                let img_of = |c2: usize| {
                    if c2 == 0 {
                        &f.source_image
                    } else {
                        &f.views[c2 - 1]
                    }
                };
                for c2 in 0..=k {
                    write_png(&png(c2), img_of(c2), w, h);
                }
                let _ = rgb;
                images.insert(
                    cam.to_string(),
                    json!({"want": png(copy), "others": (0..=k).filter(|&o| o != copy).map(png).collect::<Vec<_>>()}),
                );
                if masks {
                    let mask_png = dir.join(format!("mask-{copy}-{r}-{c}.png"));
                    let rgb: Vec<u8> = if copy == 0 {
                        vec![255; f.source_image.len()]
                    } else {
                        f.masks[copy - 1]
                            .iter()
                            .flat_map(|&v| [if v != 0 { 255 } else { 0 }; 3])
                            .collect()
                    };
                    write_png(&mask_png, &rgb, w, h);
                    images.insert(
                        format!("viewbank.{cam}.mask"),
                        json!({"want": mask_png, "others": []}),
                    );
                }
                floats.insert(format!("viewbank.{cam}.cam_from_robot"), json!(mat(&m)));
                let km = f.intrinsics.matrix();
                floats.insert(
                    format!("viewbank.{cam}.intrinsics"),
                    json!((0..9).map(|i| km[(i / 3, i % 3)]).collect::<Vec<_>>()),
                );
            }
            let task_index = rec.lerobot.map_or_else(
                || {
                    tasks
                        .iter()
                        .position(|t| Some(t) == rows[r][0].instruction.as_ref())
                        .unwrap() as i64
                },
                |l| l.task_index,
            );
            samples.push(json!({
                "index": copy * n + r,
                "ints": {
                    "index": copy * n + r,
                    "episode_index": copy * episodes.len() + e,
                    "frame_index": pos_in_ep[r],
                    "task_index": task_index,
                    "viewbank.view": copy,
                    "viewbank.source_episode_index": rec.lerobot.map_or(e as i64, |l| l.episode_index),
                },
                "floats": floats,
                "task": tasks[task_index as usize],
                "images": images,
            }));
        }
    }
    json!({
        "repo_id": "local/viewbank-test",
        "frames": n * (k + 1),
        "episodes": episodes.len() * (k + 1),
        "samples": samples,
    })
}

fn check_with(version: &str, out: &Path, expected: &Path) -> Value {
    let py = lerobot_python(version);
    let script = repo().join("scripts/lerobot/check_export.py");
    let run = Command::new(&py)
        .arg(&script)
        .arg(out)
        .arg(expected)
        .arg(MIN_PSNR_DB.to_string())
        .env("HF_HUB_OFFLINE", "1")
        .env("HF_LEROBOT_HOME", out.parent().unwrap().join("hf-home"))
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "lerobot {version} check failed:\n{}\n{}",
        String::from_utf8_lossy(&run.stdout),
        String::from_utf8_lossy(&run.stderr)
    );
    let line = String::from_utf8_lossy(&run.stdout);
    let v: Value = serde_json::from_str(line.lines().last().unwrap()).unwrap();
    assert_eq!(v["lerobot"], version, "{v}");
    v
}

/// The PSNR an exported frame must reach against the bank's image. Not the 35 dB:
/// yuv420p alone (x264 lossless) caps the 96×72 fixture's textures at 32.7 dB and AV1 at CRF 30
/// gives 28.9–33 dB (docs/EXPORT.md, "Image fidelity"); the check also requires every frame to
/// be 3 dB closer to its own image than to any other copy's.
const MIN_PSNR_DB: f64 = 28.0;

fn fixture_tasks() -> Vec<String> {
    vec![
        "pick up the green block".to_string(),
        "pick up the yellow block".to_string(),
    ]
}

#[test]
fn lerobot_bank_exports_loads_trains_and_reads_back() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = lerobot_bank(tmp.path(), &[]);
    let out = tmp.path().join("exported");
    let summary = export(&bank, &out, &["--repo-id", "local/viewbank-test"]);
    assert_eq!(summary["episodes"], 6, "{summary}");
    assert_eq!(summary["frames"], 54, "{summary}");
    assert_eq!(summary["source_episodes"], 2);
    assert_eq!(summary["views"], 2);
    let cams = ["observation.images.front", "observation.images.side"];
    let exp = expected(&bank, &cams, tmp.path(), 10.0, &fixture_tasks(), false);
    let exp_path = tmp.path().join("expected.json");
    std::fs::write(&exp_path, exp.to_string()).unwrap();
    for v in ["0.4.4", "0.6.1"] {
        let got = check_with(v, &out, &exp_path);
        assert!(got["min_psnr_db"].as_f64().unwrap() >= MIN_PSNR_DB, "{got}");
        eprintln!("lerobot {v}: {got}");
    }

    // lerobot-train runs to the end on the export (lerobot 0.4.4; no download: no pretrained
    // backbone, no wandb).
    let py = lerobot_python("0.4.4");
    let train = py.parent().unwrap().join("lerobot-train");
    let run = Command::new(&py)
        .arg(&train)
        .args([
            "--policy.type=act",
            "--dataset.repo_id=local/viewbank-test",
            &format!("--dataset.root={}", out.display()),
            "--dataset.video_backend=pyav",
            "--steps=2",
            "--batch_size=2",
            "--num_workers=0",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            "--policy.pretrained_backbone_weights=null",
            "--wandb.enable=false",
            &format!("--output_dir={}", tmp.path().join("train").display()),
        ])
        .env("HF_HUB_OFFLINE", "1")
        .env("HF_LEROBOT_HOME", tmp.path().join("hf-home"))
        .output()
        .unwrap();
    let log =
        String::from_utf8_lossy(&run.stderr).into_owned() + &String::from_utf8_lossy(&run.stdout);
    assert!(run.status.success(), "lerobot-train failed:\n{log}");
    assert!(log.contains("End of training"), "{log}");

    // Our own LeRobot reader reads the export back: the front camera's frames and the
    // calibration columns give the bank's images (within the codec) and extrinsics.
    let back = tmp.path().join("back");
    generate_ok(
        &out,
        &back,
        &[
            "--camera",
            cams[0],
            "--intrinsics-column",
            "viewbank.observation.images.front.intrinsics",
            "--pose-column",
            "viewbank.observation.images.front.cam_from_robot",
            "--pose-convention",
            "cam_from_robot",
            "--model",
            &plane_model(),
            "--views",
            "1",
            "--min-coverage",
            "0.0",
            "-q",
        ],
    );
    let orig: Vec<BankFrame> = read_frames(&bank).unwrap().map(Result::unwrap).collect();
    let front: Vec<&BankFrame> = orig.iter().step_by(2).collect();
    let reread: Vec<BankFrame> = read_frames(&back).unwrap().map(Result::unwrap).collect();
    assert_eq!(reread.len(), front.len() * 3);
    for (i, f) in reread.iter().enumerate() {
        let (copy, r) = (i / front.len(), i % front.len());
        let src = &front[r].record;
        let (want_img, want_m) = if copy == 0 {
            (&src.source_image, src.cam_from_robot)
        } else {
            (&src.views[copy - 1], src.cam_k_from_robot[copy - 1])
        };
        let psnr = common::math::psnr(&f.record.source_image, want_img);
        assert!(psnr >= MIN_PSNR_DB, "frame {}: PSNR {psnr}", f.id);
        let err = (f.record.cam_from_robot - want_m).abs().max();
        assert!(err < 1e-5, "frame {}: cam_from_robot off by {err}", f.id);
        assert_eq!(f.record.state, src.state, "frame {}", f.id);
    }
}

#[test]
fn directory_bank_exports_with_fps_and_loads() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    generate_ok(
        &common::fixtures(),
        &bank,
        &["--views", "2", "--min-coverage", "0.05", "-q"],
    );
    let out = tmp.path().join("exported");
    // Without --fps: a usage error naming the flag, nothing written.
    let run = viewbank([
        "export",
        bank.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    run.expect_code(2);
    assert!(run.stderr.contains("--fps"), "{}", run.stderr);
    assert!(!out.exists());
    let summary = export(
        &bank,
        &out,
        &[
            "--fps",
            "10",
            "--repo-id",
            "local/viewbank-test",
            "--vcodec",
            "h264",
            "--masks",
        ],
    );
    let info: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("meta/info.json")).unwrap())
            .unwrap();
    assert_eq!(
        info["features"]["viewbank.observation.image.mask"]["dtype"], "video",
        "{info}"
    );
    assert_eq!(
        summary["cameras"],
        json!(["observation.image"]),
        "{summary}"
    );
    assert_eq!(summary["encoder"], "libx264");
    let tasks = {
        let mut t: Vec<String> = Vec::new();
        for f in read_frames(&bank).unwrap().map(Result::unwrap) {
            let i = f.instruction.unwrap_or_default();
            if !t.contains(&i) {
                t.push(i);
            }
        }
        t
    };
    let exp = expected(
        &bank,
        &["observation.image"],
        tmp.path(),
        10.0,
        &tasks,
        true,
    );
    let exp_path = tmp.path().join("expected.json");
    std::fs::write(&exp_path, exp.to_string()).unwrap();
    check_with("0.6.1", &out, &exp_path);
}

fn assert_refused(run: &common::Run, code: i32, words: &str, out: &Path) {
    common::assert_export_refused(run, code, words, out);
}

#[test]
fn bad_exports_are_refused_with_one_line_and_nothing_written() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = lerobot_bank(tmp.path(), &[]);
    let b = bank.to_str().unwrap();
    let out = tmp.path().join("o").join("exported");
    std::fs::create_dir(out.parent().unwrap()).unwrap();
    let o = out.to_str().unwrap();
    let run = viewbank([
        "export",
        b,
        "--out",
        o,
        "--camera",
        "observation.images.wrist",
    ]);
    assert_refused(
        &run,
        2,
        "--camera observation.images.wrist is not a camera of the bank",
        &out,
    );
    let run = viewbank(["export", b, "--out", o, "--views", "3"]);
    assert_refused(&run, 2, "--views 3 is more than the bank's 2", &out);
    let run = viewbank(["export", b, "--out", o, "--fps", "30"]);
    assert_refused(&run, 2, "--fps 30 differs from the dataset's 10", &out);
    // An ffmpeg without any AV1 or H.264 encoder.
    let fake = tmp.path().join("ffmpeg");
    std::fs::write(&fake, "#!/bin/sh\necho ' V....D rawvideo  raw video'\n").unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&fake, std::fs::Permissions::from_mode(0o755)).unwrap();
    let run = viewbank_env(
        ["export", b, "--out", o],
        &[("VIEWBANK_FFMPEG", fake.to_str().unwrap())],
    );
    assert_refused(
        &run,
        1,
        "has no av1 encoder (looked for libsvtav1, libaom-av1)",
        &out,
    );
    // ffmpeg failing mid-way (it dies on the first frame): exit 1, the temporary dir removed.
    std::fs::write(
        &fake,
        "#!/bin/sh\ncase \"$*\" in *-encoders*) echo ' V....D libsvtav1  SVT-AV1';; *) echo 'encoder exploded' >&2; exit 1;; esac\n",
    )
    .unwrap();
    let run = viewbank_env(
        ["export", b, "--out", o],
        &[("VIEWBANK_FFMPEG", fake.to_str().unwrap())],
    );
    assert_refused(&run, 1, "ffmpeg", &out);
    // An existing non-empty --out: refused, and left as it was.
    std::fs::create_dir(&out).unwrap();
    std::fs::write(out.join("keep.txt"), "mine").unwrap();
    let run = viewbank(["export", b, "--out", o]);
    run.expect_code(2);
    assert!(
        run.stderr.contains("exists and is not an empty directory"),
        "{}",
        run.stderr
    );
    assert_eq!(
        std::fs::read_to_string(out.join("keep.txt")).unwrap(),
        "mine"
    );
}

/// A bank of `fixtures/tabletop` (episodes ep0, ep1) whose frame `failed` has an all-invalid
/// depth map, so it fails at generation (`no geometry`, exit 3) and its episode is not whole.
fn bank_with_failed_frame(dir: &Path, failed: usize) -> PathBuf {
    let ds = common::copy_fixtures(dir);
    let depth = common::read_manifest(&ds)[failed]["depth"]
        .as_str()
        .unwrap()
        .to_string();
    image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::new(96, 72)
        .save(ds.join(depth))
        .unwrap();
    let bank = dir.join("bank");
    let run = common::generate(
        &ds,
        &bank,
        &["--views", "1", "--min-coverage", "0.05", "-q"],
    );
    run.expect_code(3);
    bank
}

#[test]
fn incomplete_episodes_are_refused_or_dropped() {
    let tmp = tempfile::tempdir().unwrap();
    // --every 2 makes every episode partial: a usage error.
    let bank = lerobot_bank(tmp.path(), &["--every", "2"]);
    let out = tmp.path().join("exported");
    let run = viewbank([
        "export",
        bank.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_refused(&run, 2, "made with --every 2", &out);

    // A frame that failed at generation: its episode is refused, or left out with
    // --drop-incomplete (the other episode is exported whole).
    let tmp = tempfile::tempdir().unwrap();
    let manifest = common::read_manifest(&common::fixtures());
    let failed = manifest.len() - 1;
    let episode = manifest[failed]["episode"].as_str().unwrap().to_string();
    let bank = bank_with_failed_frame(tmp.path(), failed);
    let b = bank.to_str().unwrap();
    let out = tmp.path().join("exported");
    let o = out.to_str().unwrap();
    let run = viewbank(["export", b, "--out", o, "--fps", "10"]);
    assert_refused(
        &run,
        1,
        &format!("episode {episode} is not whole in the bank"),
        &out,
    );
    let summary = export(&bank, &out, &["--fps", "10", "--drop-incomplete"]);
    assert_eq!(
        summary["dropped_episodes"][0]["episode"], episode,
        "{summary}"
    );
    let kept = manifest
        .iter()
        .filter(|f| f["episode"] != episode.as_str())
        .count();
    assert_eq!(summary["source_episodes"], 1, "{summary}");
    assert_eq!(summary["frames"], kept * 2, "{summary}");
}

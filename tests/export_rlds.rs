//! `viewbank export --to rlds` against the real client (docs/EXPORT.md, "RLDS"): the export of
//! an RLDS bank and of a LeRobot bank loads in tensorflow-datasets
//! (`tfds.builder_from_directory(...).as_dataset(split="train")`, in the venv
//! scripts/setup-tfds.sh installs) with every frame, mask and value equal to the bank's; our
//! own RLDS reader reads it back; the bytes are the same on a rerun; bad input is refused with
//! nothing written.
#![allow(clippy::unwrap_used, clippy::expect_used)]
mod common;

use common::{generate_ok, viewbank};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;
use viewbank::bank::{BankFrame, read_frames, read_index};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn plane_model() -> String {
    repo()
        .join("fixtures/models/plane.onnx")
        .display()
        .to_string()
}

/// The Python of the venv scripts/setup-tfds.sh makes (`VIEWBANK_TFDS_PYTHON` overrides it);
/// a missing one fails the test with the command that installs it.
fn tfds_python() -> PathBuf {
    let p = std::env::var_os("VIEWBANK_TFDS_PYTHON")
        .map_or_else(|| repo().join(".venv-tfds/bin/python"), PathBuf::from);
    assert!(
        p.exists(),
        "{} is missing: run `bash scripts/setup-tfds.sh` (installs tensorflow-cpu and tensorflow-datasets; or set VIEWBANK_TFDS_PYTHON)",
        p.display()
    );
    p
}

/// A bank of the committed RLDS fixture (both exterior cameras, the state, 2 views).
fn rlds_bank(dir: &Path) -> PathBuf {
    let bank = dir.join("bank");
    let ds = repo().join("fixtures/rlds/tabletop_sim/1.0.0");
    let cal = repo().join("fixtures/rlds/cameras.json");
    generate_ok(
        &ds,
        &bank,
        &[
            "--calibration",
            cal.to_str().unwrap(),
            "--model",
            &plane_model(),
            "--state-key",
            "steps/observation/cartesian_position",
            "--camera",
            "exterior_image_1_left",
            "--camera",
            "exterior_image_2_left",
            "--views",
            "2",
            "--min-coverage",
            "0.05",
            "-q",
        ],
    );
    bank
}

/// A bank of the committed LeRobot fixture (both cameras, 2 views).
fn lerobot_bank(dir: &Path) -> PathBuf {
    let bank = dir.join("bank-lerobot");
    let cal = repo().join("fixtures/lerobot/cameras.json");
    generate_ok(
        &repo().join("fixtures/lerobot/v30"),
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
        ],
    );
    bank
}

fn export(bank: &Path, out: &Path, extra: &[&str]) -> Value {
    common::export_json(bank, "rlds", out, extra)
}

/// What tfds decoded: the JSON and the image bytes (scripts/rlds/check_export.py).
fn load_with_tfds(out: &Path) -> (Value, Vec<u8>) {
    let prefix = out.parent().unwrap().join("tfds-decoded");
    let run = Command::new(tfds_python())
        .arg(repo().join("scripts/rlds/check_export.py"))
        .arg(out)
        .arg(&prefix)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "tfds could not load the export:\n{}\n{}",
        String::from_utf8_lossy(&run.stdout),
        String::from_utf8_lossy(&run.stderr)
    );
    let json = std::fs::read(prefix.with_extension("json")).unwrap();
    let bin = std::fs::read(prefix.with_extension("bin")).unwrap();
    (serde_json::from_slice(&json).unwrap(), bin)
}

/// One step of the bank: its frames, one per camera.
struct Step {
    episode: String,
    frames: Vec<BankFrame>,
}

/// The bank's steps in order (each `cameras` consecutive frames) and its episodes' lengths.
fn bank_steps(bank: &Path, cameras: usize) -> (Vec<Step>, Vec<(String, usize)>) {
    let frames: Vec<BankFrame> = read_frames(bank).unwrap().map(|f| f.unwrap()).collect();
    assert_eq!(frames.len() % cameras, 0);
    let mut steps = Vec::new();
    let mut episodes: Vec<(String, usize)> = Vec::new();
    for chunk in frames.chunks(cameras) {
        let episode = chunk[0].episode.clone().unwrap();
        match episodes.last_mut() {
            Some((e, n)) if *e == episode => *n += 1,
            _ => episodes.push((episode.clone(), 1)),
        }
        steps.push(Step {
            episode,
            frames: chunk.to_vec(),
        });
    }
    (steps, episodes)
}

fn f32s(v: &Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

fn mat4(m: &nalgebra::Matrix4<f64>) -> Vec<f32> {
    (0..16).map(|i| m[(i / 4, i % 4)] as f32).collect()
}

/// Checks everything tfds decoded against the bank: episodes in order (the originals, then
/// one copy per view slot), every step's image and mask byte for byte, extrinsics (the view's
/// `cam_k_from_robot`), intrinsics, action (the chunk's first step), state and instruction.
/// `names[i]` is the bank's camera i as the export names it.
fn assert_matches_bank(
    decoded: &Value,
    bin: &[u8],
    bank: &Path,
    names: &[&str],
    views: usize,
    texts: &dyn Fn(&Step) -> String,
) {
    let index = read_index(bank).unwrap();
    let (w, h) = (index.width as usize, index.height as usize);
    let (steps, episodes) = bank_steps(bank, names.len());
    let cams: Vec<String> = decoded["cameras"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_str().unwrap().to_string())
        .collect();
    let order: Vec<usize> = cams
        .iter()
        .map(|c| names.iter().position(|n| n == c).expect(c))
        .collect();
    assert_eq!(cams.len(), names.len());
    let data = decoded["data"].as_array().unwrap();
    assert_eq!(data.len(), episodes.len() * (views + 1));
    assert_eq!(decoded["episodes"], data.len());
    let masks = decoded["masks"].as_bool().unwrap();
    let total_steps = steps.len() * (views + 1);
    let image_bytes = total_steps * cams.len() * w * h * 3;
    let mask_bytes = if masks {
        total_steps * cams.len() * w * h
    } else {
        0
    };
    assert_eq!(bin.len(), image_bytes + mask_bytes);
    let (mut img_at, mut mask_at) = (0, image_bytes);
    for (i, ep) in data.iter().enumerate() {
        let (copy, e) = (i / episodes.len(), i % episodes.len());
        let (name, len) = &episodes[e];
        let first = episodes[..e].iter().map(|(_, n)| n).sum::<usize>();
        assert_eq!(ep["view"], copy, "episode {i}");
        assert_eq!(ep["source_episode"], name.as_str());
        assert_eq!(ep["source_episode_index"], e);
        let want_path = if copy == 0 {
            name.clone()
        } else {
            format!("{name}#view{copy}")
        };
        assert_eq!(ep["file_path"], want_path.as_str());
        let dsteps = ep["steps"].as_array().unwrap();
        assert_eq!(dsteps.len(), *len, "episode {i}");
        for (t, ds) in dsteps.iter().enumerate() {
            let step = &steps[first + t];
            assert_eq!(step.episode, *name);
            let where_ = format!("episode {i} step {t}");
            assert_eq!(ds["is_first"], t == 0, "{where_}");
            assert_eq!(ds["is_last"], t + 1 == *len, "{where_}");
            assert_eq!(ds["is_terminal"], false);
            assert_eq!(ds["view"], copy);
            assert_eq!(ds["language_instruction"], texts(step).as_str(), "{where_}");
            let rec = &step.frames[0].record;
            if let Some(a) = &rec.actions {
                let d = f32s(&ds["action"]);
                assert_eq!(d, a[..d.len()].to_vec(), "{where_}: action");
            }
            if let Some(s) = &rec.state {
                assert_eq!(f32s(&ds["state"]), *s, "{where_}: state");
            }
            for (c, &b) in cams.iter().zip(&order) {
                let rec = &step.frames[b].record;
                let (want_img, want_pose) = if copy == 0 {
                    (&rec.source_image, rec.cam_from_robot)
                } else {
                    (&rec.views[copy - 1], rec.cam_k_from_robot[copy - 1])
                };
                let got = &bin[img_at..img_at + w * h * 3];
                img_at += w * h * 3;
                assert!(got == &want_img[..], "{where_}: camera {c}: image differs");
                assert_eq!(f32s(&ds["cam_from_robot"][c]), mat4(&want_pose), "{where_}");
                let k = rec.intrinsics.matrix();
                let want_k: Vec<f32> = (0..9).map(|i| k[(i / 3, i % 3)] as f32).collect();
                assert_eq!(f32s(&ds["intrinsics"][c]), want_k, "{where_}");
                if masks {
                    let got = &bin[mask_at..mask_at + w * h];
                    mask_at += w * h;
                    let want: Vec<u8> = if copy == 0 {
                        vec![255; w * h]
                    } else {
                        rec.masks[copy - 1]
                            .iter()
                            .map(|&m| if m != 0 { 255 } else { 0 })
                            .collect()
                    };
                    assert!(got == &want[..], "{where_}: camera {c}: mask differs");
                }
            }
        }
    }
}

#[test]
fn rlds_bank_exports_and_tfds_loads_every_frame_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = rlds_bank(tmp.path());
    let out = tmp.path().join("exported");
    let summary = export(
        &bank,
        &out,
        &["--masks", "--shard-mb", "0.4", "--name", "tabletop_aug"],
    );
    assert_eq!(summary["format"], "rlds");
    assert_eq!(summary["name"], "tabletop_aug");
    assert_eq!(summary["episodes"], 6);
    assert_eq!(summary["frames"], 33);
    // 0.4 MiB shards: a file rolls over once it holds 0.4 MiB, so the 1.0 MB export of six
    // ~170 kB episodes takes two.
    let shards = summary["shards"]["shards"].as_u64().unwrap();
    assert_eq!(shards, 2, "{summary}");
    let lengths: Vec<u64> = summary["shards"]["shard_lengths"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    assert_eq!(lengths, [3, 3]);
    for i in 0..shards {
        let f = out.join(format!("tabletop_aug-train.tfrecord-{i:05}-of-{shards:05}"));
        assert!(f.is_file(), "{}", f.display());
    }
    let (decoded, bin) = load_with_tfds(&out);
    assert_eq!(decoded["name"], "tabletop_aug");
    assert_matches_bank(
        &decoded,
        &bin,
        &bank,
        &["exterior_image_1_left", "exterior_image_2_left"],
        2,
        &|s| s.frames[0].instruction.clone().unwrap_or_default(),
    );
    // The same bytes again.
    let again = tmp.path().join("again");
    export(
        &bank,
        &again,
        &["--masks", "--shard-mb", "0.4", "--name", "tabletop_aug"],
    );
    assert_eq!(common::file_names(&out), common::file_names(&again));
    for f in common::file_names(&out) {
        assert!(
            std::fs::read(out.join(&f)).unwrap() == std::fs::read(again.join(&f)).unwrap(),
            "{f} differs between two exports"
        );
    }
}

#[test]
fn lerobot_bank_exports_to_rlds_and_tfds_loads_it() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = lerobot_bank(tmp.path());
    let out = tmp.path().join("exported");
    let summary = export(&bank, &out, &["--views", "1"]);
    assert_eq!(summary["episodes"], 2 * 2, "{summary}");
    assert_eq!(
        summary["cameras"],
        serde_json::json!(["steps/observation/front", "steps/observation/side"])
    );
    let (decoded, bin) = load_with_tfds(&out);
    assert_eq!(decoded["name"], "viewbank_export");
    // The bank's tasks by task_index, as the LeRobot fixture has them.
    let cfg = read_index(&bank).unwrap().config.source.unwrap();
    let tasks = cfg["tasks"].clone();
    assert_matches_bank(&decoded, &bin, &bank, &["front", "side"], 1, &|s| {
        let ti = s.frames[0].record.lerobot.unwrap().task_index;
        tasks[ti.to_string()].as_str().unwrap().to_string()
    });
}

#[test]
fn rlds_export_reads_back_through_our_own_reader() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = rlds_bank(tmp.path());
    let out = tmp.path().join("exported");
    export(&bank, &out, &[]);
    // Camera 1 of the export, calibrated from the export's own per-step columns.
    let back = tmp.path().join("back");
    let cam = "exterior_image_1_left";
    generate_ok(
        &out,
        &back,
        &[
            "--camera",
            cam,
            "--intrinsics-column",
            &format!("steps/viewbank/{cam}/intrinsics"),
            "--pose-column",
            &format!("steps/viewbank/{cam}/cam_from_robot"),
            "--pose-convention",
            "cam_from_robot",
            "--state-key",
            "steps/observation/state",
            "--model",
            &plane_model(),
            "--views",
            "1",
            "--min-coverage",
            "0",
            "-q",
        ],
    );
    let (steps, _) = bank_steps(&bank, 2);
    let read: Vec<BankFrame> = read_frames(&back).unwrap().map(|f| f.unwrap()).collect();
    assert_eq!(read.len(), steps.len() * 3);
    for (i, f) in read.iter().enumerate() {
        let (copy, s) = (i / steps.len(), i % steps.len());
        let rec = &steps[s].frames[0].record;
        let (img, pose) = if copy == 0 {
            (&rec.source_image, rec.cam_from_robot)
        } else {
            (&rec.views[copy - 1], rec.cam_k_from_robot[copy - 1])
        };
        assert!(f.record.source_image == *img, "frame {}: image", f.id);
        let d = (f.record.cam_from_robot - pose).abs().max();
        assert!(d < 1e-6, "frame {}: extrinsics off by {d}", f.id);
        assert_eq!(f.record.state, rec.state, "frame {}", f.id);
        let want_ep = if copy == 0 {
            steps[s].episode.clone()
        } else {
            format!("{}#view{copy}", steps[s].episode)
        };
        assert_eq!(f.episode.as_deref(), Some(want_ep.as_str()));
        assert_eq!(f.instruction, steps[s].frames[0].instruction);
    }
}

fn assert_refused(run: &common::Run, code: i32, words: &str, out: &Path) {
    common::assert_export_refused(run, code, words, out);
}

#[test]
fn bad_rlds_exports_are_refused_with_one_line_and_nothing_written() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = rlds_bank(tmp.path());
    let out = tmp.path().join("out");
    let b = bank.to_str().unwrap();
    let o = out.to_str().unwrap();
    let run = |extra: &[&str]| {
        let mut args = vec!["export", b, "--to", "rlds", "--out", o];
        args.extend_from_slice(extra);
        viewbank(&args)
    };
    assert_refused(&run(&["--name", "Tabletop-Aug"]), 2, "--name", &out);
    assert_refused(&run(&["--fps", "15"]), 2, "--fps is for --to lerobot", &out);
    assert_refused(&run(&["--shard-mb", "0"]), 2, "--shard-mb", &out);
    assert_refused(
        &run(&["--camera", "wrist"]),
        2,
        "not a camera of the bank",
        &out,
    );
    assert_refused(&run(&["--views", "3"]), 2, "--views 3", &out);
    // An RLDS bank records no frame rate: a LeRobot export of it needs --fps.
    let lerobot = viewbank(["export", b, "--to", "lerobot", "--out", o]);
    assert_refused(
        &lerobot,
        2,
        "an RLDS dataset records no frame rate; pass --fps",
        &out,
    );
}

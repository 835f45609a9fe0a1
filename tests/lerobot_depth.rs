//! LeRobot 0.6 sensor depth (`generate --depth-key`), over the fixture written by the real
//! lerobot 0.6.1 (`fixtures/lerobot/v30-depth`, scripts/fixtures/make_lerobot_depth_fixture.py)
//! and lerobot's own reading of three of its rows (`v30-depth_decoded.npz`:
//! `LeRobotDataset(..., video_backend="pyav", depth_output_unit="m")`, the raw 12-bit codes, and
//! the depth the tabletop rendered).
//!
//! Tolerances. The depth video is lossless HEVC (x265 `lossless=1`), so Debian's ffmpeg and
//! lerobot's PyAV decode the same 12-bit codes; our metres then differ from lerobot's float32
//! `dequantize_depth` only by float32 rounding (an `exp` of another library: 1 µm allowed, the
//! codes are ~0.6 mm apart at 2 m). Against the rendered depth the bound is half a code, as
//! for lerobot's own reading. The depth image is uint16 millimetres: lerobot's
//! `float32(mm) / 1000` and our `f32(mm × 0.001)` agree within 1 µm, and both are within
//! 0.5 mm of the rendered depth (the rounding to mm).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::npz::read_npz;
use common::*;
use std::path::{Path, PathBuf};
use viewbank::input::decode::FrameDecoder;
use viewbank::input::lerobot::{self, LeRobotOptions};

const CAMERA: &str = "observation.images.front";
const DEPTH_VIDEO: &str = "observation.images.front_depth";
const DEPTH_IMAGE: &str = "observation.images.front_depth_image";
const ROWS: usize = 12;
const PIXELS: usize = 96 * 72;
/// The fixture's `video.depth_max` (lerobot's default depth_min 0.01, shift 3.5, log codes).
const DEPTH_MAX_M: f64 = 2.0;

fn lerobot_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/lerobot")
}

fn dataset() -> PathBuf {
    lerobot_dir().join("v30-depth")
}

fn calibration() -> String {
    lerobot_dir().join("cameras.json").display().to_string()
}

/// Our depth of every row (metres, 0 = missing) through the library, for `depth_key`.
fn our_depth(depth_key: &str) -> Vec<Vec<f32>> {
    let opts = LeRobotOptions {
        calibration: Some(lerobot_dir().join("cameras.json")),
        depth_keys: vec![depth_key.parse().unwrap()],
        ..LeRobotOptions::default()
    };
    let opened = lerobot::open(&dataset(), &opts).unwrap();
    assert_eq!(
        opened.total_frames(),
        ROWS,
        "one camera: depth is not a camera"
    );
    let ds = opened.load(0..ROWS).unwrap();
    let mut dec = FrameDecoder::new();
    ds.frames
        .iter()
        .map(|f| {
            let d = dec.decode_depth(f).unwrap();
            assert_eq!((d.width, d.height), (96, 72));
            d.depth_m
        })
        .collect()
}

/// Half a log code's width at depth d, metres (to first order; the tests allow 1% more for
/// the curvature of the log and lerobot's float32 quantization).
fn half_code_m(d: f64) -> f64 {
    let scale = ((DEPTH_MAX_M + 3.5).ln() - (0.01f64 + 3.5).ln()) / 4095.0;
    0.5 * scale * (d + 3.5)
}

#[test]
fn depth_video_decodes_to_lerobots_own_dequantization() {
    let ours = our_depth(DEPTH_VIDEO);
    let npz = read_npz(&lerobot_dir().join("v30-depth_decoded.npz"));
    let rows = &npz["index"].data;
    let (codes, theirs, truth) = (
        &npz["video_codes"].data,
        &npz["video_depth_m"].data,
        &npz["true_depth_m"].data,
    );
    let (mut missing, mut compared) = (0, 0);
    for (r, &row) in rows.iter().enumerate() {
        for (p, &o) in ours[row as usize].iter().enumerate() {
            let (i, o) = (r * PIXELS + p, f64::from(o));
            if codes[i] == 0.0 || codes[i] == 4095.0 {
                // lerobot clamps these to depth_min / depth_max; they are missing depth here
                assert_eq!(o, 0.0, "row {row} pixel {p}: clipped code {}", codes[i]);
                missing += 1;
                continue;
            }
            compared += 1;
            assert!(
                (o - theirs[i]).abs() <= 1e-6,
                "row {row} pixel {p}: ours {o}, lerobot {}",
                theirs[i]
            );
            assert!(
                (o - truth[i]).abs() <= half_code_m(truth[i]) * 1.01 + 1e-6,
                "row {row} pixel {p}: ours {o}, rendered {}",
                truth[i]
            );
        }
    }
    // The fixture has both kinds of clipped code: its hole (code 0) and, beyond 2 m, the
    // top of the back wall (code 4095).
    assert!(
        missing > 3 * 48 && compared > 3 * PIXELS * 3 / 4,
        "{missing} {compared}"
    );
    let zeros = codes.iter().filter(|&&c| c == 0.0).count();
    assert!(zeros >= 3 * 48 && zeros < missing, "{zeros} {missing}");
}

#[test]
fn depth_image_equals_lerobots_reading() {
    let ours = our_depth(DEPTH_IMAGE);
    let npz = read_npz(&lerobot_dir().join("v30-depth_decoded.npz"));
    let (theirs, truth) = (&npz["image_depth_m"].data, &npz["true_depth_m"].data);
    for (r, &row) in npz["index"].data.iter().enumerate() {
        for (p, &o) in ours[row as usize].iter().enumerate() {
            let (o, i) = (f64::from(o), r * PIXELS + p);
            if truth[i] == 0.0 {
                assert_eq!((o, theirs[i]), (0.0, 0.0), "row {row} pixel {p}: the hole");
                continue;
            }
            assert!((o - theirs[i]).abs() <= 1e-6, "row {row} pixel {p}");
            assert!((o - truth[i]).abs() <= 0.0005 + 1e-6, "row {row} pixel {p}");
        }
    }
}

/// Every frame's views in a bank, as (frame id, masks of its views).
fn masks(bank: &Path) -> Vec<(String, Vec<u8>)> {
    shard_names(bank)
        .iter()
        .flat_map(|n| {
            let s = Shard::open(&bank.join(n));
            let ids = s.frame_ids();
            (0..ids.len())
                .map(|i| (ids[i].clone(), s.frame_raw("masks", i).to_vec()))
                .collect::<Vec<_>>()
        })
        .collect()
}

#[test]
fn generate_with_a_depth_key_uses_the_sensor_depth_end_to_end() {
    let ours = our_depth(DEPTH_VIDEO);
    for (key, flag) in [
        (DEPTH_VIDEO, DEPTH_VIDEO.to_string()),
        (DEPTH_IMAGE, format!("{CAMERA}={DEPTH_IMAGE}")),
    ] {
        let tmp = tempfile::tempdir().unwrap();
        let bank = tmp.path().join("bank");
        // The identity camera with the point splat: each valid depth pixel lands on itself,
        // so a view's mask is the frame's valid depth.
        let args = [
            "--calibration",
            &calibration(),
            "--depth-key",
            &flag,
            "--views",
            "1",
            "--min-coverage",
            "0.5",
            "--max-translation",
            "0",
            "--max-rotation",
            "0",
            "--render",
            "points",
            "--frames-per-shard",
            "5",
        ];
        generate_ok(&dataset(), &bank, &args);
        assert_verifies(&bank);
        let views = masks(&bank);
        assert_eq!(views.len(), ROWS, "{key}");
        let image = (key == DEPTH_IMAGE).then(|| our_depth(DEPTH_IMAGE));
        for (row, (id, mask)) in views.iter().enumerate() {
            assert!(id.starts_with(CAMERA), "{id}");
            let depth = image.as_ref().map_or(&ours[row], |d| &d[row]);
            let valid: Vec<u8> = depth.iter().map(|&d| u8::from(d > 0.0)).collect();
            assert_eq!(mask, &valid, "{key}: {id}'s mask is not its valid depth");
        }
        let source = &read_index(&bank)["config"]["source"];
        assert_eq!(
            source["depth_keys"],
            serde_json::json!({ CAMERA: key }),
            "the config records the pairing"
        );
    }
}

#[test]
fn a_video_decoded_from_a_seek_gives_the_same_depth() {
    // Episode 1 alone: the depth decoder starts with one seek into the shared mp4.
    let all = our_depth(DEPTH_VIDEO);
    let opts = LeRobotOptions {
        calibration: Some(lerobot_dir().join("cameras.json")),
        depth_keys: vec![DEPTH_VIDEO.parse().unwrap()],
        episodes: Some("1".parse().unwrap()),
        every: 2,
        ..LeRobotOptions::default()
    };
    let opened = lerobot::open(&dataset(), &opts).unwrap();
    let ds = opened.load(0..opened.total_frames()).unwrap();
    let mut dec = FrameDecoder::new();
    for f in &ds.frames {
        let row = f.lerobot.unwrap().index as usize;
        assert_eq!(dec.decode_depth(f).unwrap().depth_m, all[row], "{}", f.id);
    }
}

fn one_line_error(run: &Run, code: i32, needles: &[&str]) {
    run.expect_code(code);
    let lines = run.stderr_lines();
    assert_eq!(lines.len(), 1, "one line: {lines:?}");
    for n in needles {
        assert!(lines[0].contains(n), "{n:?} not in {:?}", lines[0]);
    }
}

#[test]
fn usage_errors_and_bad_depth_keys_are_one_line() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("bank");
    let cal = calibration();
    let model = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fixtures/models/plane.onnx")
        .display()
        .to_string();
    let run = |extra: &[&str]| {
        let mut a = vec!["--calibration", cal.as_str()];
        a.extend_from_slice(extra);
        generate(&dataset(), &out, &a)
    };
    // Sensor depth replaces the model: both is a usage error.
    one_line_error(
        &run(&["--depth-key", DEPTH_VIDEO, "--model", &model]),
        2,
        &["--depth-key", "--model"],
    );
    one_line_error(
        &run(&["--depth-key", DEPTH_VIDEO, "--geometry", "moge"]),
        2,
        &["--depth-key"],
    );
    // Neither: the message names both ways.
    one_line_error(&run(&[]), 2, &["--depth-key", "--model"]);
    // A camera that is not in the run.
    one_line_error(
        &run(&[
            "--depth-key",
            &format!("observation.images.side={DEPTH_VIDEO}"),
        ]),
        2,
        &["observation.images.side", "not a camera of this run"],
    );
    // Not a depth feature: named, with what was expected and what the dataset has.
    one_line_error(
        &run(&["--depth-key", "observation.state"]),
        1,
        &[
            "observation.state",
            "expected depth map",
            DEPTH_VIDEO,
            DEPTH_IMAGE,
        ],
    );
    one_line_error(
        &run(&["--depth-key", "observation.images.nope"]),
        1,
        &["observation.images.nope", "not a feature"],
    );
    // A depth feature is not a camera.
    one_line_error(
        &run(&["--camera", DEPTH_VIDEO, "--depth-key", DEPTH_IMAGE]),
        1,
        &[DEPTH_VIDEO, "depth feature", CAMERA],
    );
    // Two depth keys for one camera.
    one_line_error(
        &run(&["--depth-key", DEPTH_VIDEO, "--depth-key", DEPTH_IMAGE]),
        2,
        &["two depth keys"],
    );
    // --depth-key on viewbank's directory format.
    let r = generate(&fixtures(), &out, &["--depth-key", DEPTH_VIDEO]);
    one_line_error(&r, 2, &["--depth-key", "LeRobot"]);
    assert!(!out.exists(), "no bank from a refused run");
}

#[test]
fn a_depth_feature_of_another_size_is_refused_naming_it() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = tmp.path().join("ds");
    copy_dir(&dataset(), &ds);
    let info_path = ds.join("meta/info.json");
    let mut info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&info_path).unwrap()).unwrap();
    info["features"][DEPTH_VIDEO]["shape"] = serde_json::json!([36, 48, 1]);
    std::fs::write(&info_path, serde_json::to_vec_pretty(&info).unwrap()).unwrap();
    let run = generate(
        &ds,
        &tmp.path().join("bank"),
        &["--calibration", &calibration(), "--depth-key", DEPTH_VIDEO],
    );
    one_line_error(&run, 1, &[DEPTH_VIDEO, "48x36", "96x72", CAMERA]);
}

//! RLDS datasets as `generate` input, over the fixture written by the real tensorflow-datasets
//! (`fixtures/rlds/tabletop_sim/1.0.0`, scripts/fixtures/make_rlds_fixture.py) and tfds's own
//! decode of it (`tabletop_sim_decoded.{npz,json}`, `as_dataset(shuffle_files=False)`).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::npz::{Array, read_npz};
use common::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

const FRONT: &str = "exterior_image_1_left";
const SIDE: &str = "exterior_image_2_left";
/// Steps of the fixture's records, in file order.
const STEPS: [usize; 2] = [5, 6];
const ROWS: usize = 11;
const IMG: usize = 72 * 96 * 3;

fn rlds_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/rlds")
}

fn dataset() -> PathBuf {
    rlds_dir().join("tabletop_sim/1.0.0")
}

fn calibration() -> String {
    rlds_dir().join("cameras.json").display().to_string()
}

fn decoded() -> BTreeMap<String, Array> {
    read_npz(&rlds_dir().join("tabletop_sim_decoded.npz"))
}

fn decoded_json() -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(rlds_dir().join("tabletop_sim_decoded.json")).unwrap())
        .unwrap()
}

fn run_generate(ds: &Path, out: &Path, extra: &[&str]) -> Run {
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/models/plane.onnx");
    let mut args: Vec<String> = ["--views", "2", "--min-coverage", "0.05", "--model"]
        .map(String::from)
        .to_vec();
    args.push(model.display().to_string());
    args.extend(extra.iter().map(|s| s.to_string()));
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    generate(ds, out, &refs)
}

fn shards(bank: &Path) -> Vec<Shard> {
    shard_names(bank)
        .iter()
        .map(|n| Shard::open(&bank.join(n)))
        .collect()
}

fn cat_raw(bank: &Path, name: &str) -> Vec<u8> {
    shards(bank)
        .iter()
        .flat_map(|s| s.raw(name).to_vec())
        .collect()
}

fn cat_f32(bank: &Path, name: &str) -> Vec<f32> {
    shards(bank).iter().flat_map(|s| s.f32s(name)).collect()
}

fn cat_f64(bank: &Path, name: &str) -> Vec<f64> {
    shards(bank).iter().flat_map(|s| s.f64s(name)).collect()
}

fn meta_strings(bank: &Path, key: &str) -> Vec<String> {
    shards(bank)
        .iter()
        .flat_map(|s| serde_json::from_value::<Vec<String>>(s.meta_json(key)).unwrap())
        .collect()
}

fn f32s(a: &Array) -> Vec<f32> {
    a.data.iter().map(|&x| x as f32).collect()
}

#[test]
fn a_bank_from_the_camera_table_equals_tfds_own_decode() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    run_generate(
        &dataset(),
        &bank,
        &[
            "--calibration",
            &calibration(),
            "--camera",
            FRONT,
            "--camera",
            &format!("steps/observation/{SIDE}"),
            "--state-key",
            "steps/observation/cartesian_position",
            "--chunk",
            "4",
        ],
    )
    .expect_code(0);
    assert_verifies(&bank);
    let npz = decoded();
    let ids = meta_strings(&bank, "frame_ids");
    let mut want_ids = Vec::new();
    for (e, &n) in STEPS.iter().enumerate() {
        for t in 0..n {
            want_ids.push(format!("{FRONT}/ep{e:06}/{t:06}"));
            want_ids.push(format!("{SIDE}/ep{e:06}/{t:06}"));
        }
    }
    assert_eq!(ids, want_ids);

    // Images: within a few levels (chroma upsampling, rounding) of TensorFlow's JPEG decode
    // with the accurate IDCT, and close to tfds's own (TensorFlow's default INTEGER_FAST
    // IDCT is a few levels further off at edges).
    let src = cat_raw(&bank, "source_image");
    assert_eq!(src.len(), 2 * ROWS * IMG);
    for (c, cam) in ["front", "side"].into_iter().enumerate() {
        let tfds = npz[cam].u8s();
        let delta = npz[&format!("{cam}_accurate_delta")].u8s();
        for row in 0..ROWS {
            let got = &src[(2 * row + c) * IMG..(2 * row + c + 1) * IMG];
            let r = row * IMG..(row + 1) * IMG;
            let accurate: Vec<u8> = tfds[r.clone()]
                .iter()
                .zip(&delta[r.clone()])
                .map(|(&t, &d)| (i32::from(t) + i32::from(d) - 128) as u8)
                .collect();
            let stats = |want: &[u8]| {
                let d: Vec<u8> = got.iter().zip(want).map(|(a, b)| a.abs_diff(*b)).collect();
                let mean = d.iter().map(|&x| f64::from(x)).sum::<f64>() / IMG as f64;
                (*d.iter().max().unwrap(), mean)
            };
            let (worst, mean) = stats(&accurate);
            assert!(
                worst <= 4 && mean < 0.5,
                "{cam} row {row}: {worst} / {mean:.3} from TF accurate"
            );
            let (worst, mean) = stats(&tfds[r]);
            assert!(
                worst <= 12 && mean < 2.0,
                "{cam} row {row}: {worst} / {mean:.3} from tfds"
            );
        }
    }

    // Actions: chunk of 4 from each step, the last repeated, action_valid marking it.
    let actions = cat_f32(&bank, "actions");
    let valid = cat_raw(&bank, "action_valid");
    let want_actions = f32s(&npz["action"]);
    let state = cat_f32(&bank, "state");
    let want_state = f32s(&npz["state"]);
    let mut row = 0;
    for &n in &STEPS {
        for t in 0..n {
            for cam in 0..2 {
                let f = 2 * row + cam;
                for k in 0..4 {
                    let src_row = row - t + (t + k).min(n - 1);
                    assert_eq!(
                        &actions[(f * 4 + k) * 8..(f * 4 + k + 1) * 8],
                        &want_actions[src_row * 8..(src_row + 1) * 8],
                        "frame {f} chunk {k}"
                    );
                    assert_eq!(valid[f * 4 + k] != 0, t + k < n, "frame {f} chunk {k}");
                }
                assert_eq!(
                    &state[f * 8..(f + 1) * 8],
                    &want_state[row * 8..(row + 1) * 8]
                );
            }
            row += 1;
        }
    }

    // Instructions and episode names from the records.
    let j = decoded_json();
    let tasks: Vec<String> = serde_json::from_value(j["language_instruction"].clone()).unwrap();
    let paths: Vec<String> = serde_json::from_value(j["file_path"].clone()).unwrap();
    let instr = meta_strings(&bank, "instructions");
    let episodes = meta_strings(&bank, "episodes");
    for f in 0..2 * ROWS {
        assert_eq!(instr[f], tasks[f / 2]);
    }
    assert!(
        episodes.contains(&paths[0]) && episodes.contains(&paths[1]),
        "{episodes:?}"
    );
}

/// cam_from_robot and intrinsics of every frame of a bank.
fn calibration_of(bank: &Path) -> (Vec<f64>, Vec<f64>) {
    (cat_f64(bank, "cam_from_robot"), cat_f64(bank, "intrinsics"))
}

fn assert_close(a: &[f64], b: &[f64], tol: f64, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}");
    let worst = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    assert!(worst < tol, "{what}: differs by {worst}");
}

#[test]
fn step_and_episode_columns_give_the_table_calibration() {
    let tmp = tempfile::tempdir().unwrap();
    for cam in [FRONT, SIDE] {
        run_generate(
            &dataset(),
            &tmp.path().join(format!("table-{cam}")),
            &["--calibration", &calibration(), "--camera", cam],
        )
        .expect_code(0);
    }
    // The side camera from its per-step 3x3 K and 4x4 extrinsics (no file).
    let side = tmp.path().join("side");
    run_generate(
        &dataset(),
        &side,
        &[
            "--camera",
            SIDE,
            "--intrinsics-column",
            "steps/observation/exterior_2_intrinsics",
            "--pose-column",
            "steps/observation/exterior_2_extrinsic_cv",
            "--pose-convention",
            "cam_from_robot",
        ],
    )
    .expect_code(0);
    assert_verifies(&side);
    // The front camera: K from the file, the pose from DROID's episode 6-vector.
    let front = tmp.path().join("front");
    run_generate(
        &dataset(),
        &front,
        &[
            "--camera",
            FRONT,
            "--calibration",
            &calibration(),
            "--pose-column",
            "episode_metadata/extrinsics_exterior_cam_1",
            "--pose-convention",
            "droid-xyz-euler",
        ],
    )
    .expect_code(0);
    assert_verifies(&front);
    for (bank, cam) in [(&side, SIDE), (&front, FRONT)] {
        let (pose, k) = calibration_of(bank);
        let (want_pose, want_k) = calibration_of(&tmp.path().join(format!("table-{cam}")));
        assert_eq!(pose.len(), ROWS * 16);
        // float32 in the records, float64 in the table
        assert_close(&pose, &want_pose, 1e-5, cam);
        assert_close(&k, &want_k, 1e-4, cam);
    }
}

#[test]
fn usage_errors_name_the_ways_and_exit_2() {
    let tmp = tempfile::tempdir().unwrap();
    // Every step image by default: the uncalibrated wrist camera (as DROID's) is refused,
    // naming it and the ways out, --camera among them.
    let run = run_generate(
        &dataset(),
        &tmp.path().join("w"),
        &["--calibration", &calibration()],
    );
    run.expect_code(2);
    assert!(
        run.stderr
            .contains("camera `wrist_image_left` has no calibration")
            && run.stderr.contains("--camera"),
        "{}",
        run.stderr
    );
    let run = run_generate(&dataset(), &tmp.path().join("a"), &["--camera", FRONT]);
    run.expect_code(2);
    assert!(
        run.stderr.contains("--calibration") && run.stderr.contains("--pose-column"),
        "{}",
        run.stderr
    );
    let run = run_generate(
        &dataset(),
        &tmp.path().join("b"),
        &["--camera", "wrist", "--calibration", &calibration()],
    );
    run.expect_code(2);
    assert!(
        run.stderr.contains("wrist") && run.stderr.contains(FRONT),
        "{}",
        run.stderr
    );
    let run = run_generate(
        &dataset(),
        &tmp.path().join("c"),
        &[
            "--calibration",
            &calibration(),
            "--camera",
            FRONT,
            "--action-key",
            "steps/nope",
        ],
    );
    run.expect_code(2);
    assert!(run.stderr.contains("steps/nope"), "{}", run.stderr);
}

fn shard_file(ds: &Path) -> PathBuf {
    ds.join("tabletop_sim-train.tfrecord-00000-of-00001")
}

#[test]
fn crc_corruption_and_truncation_are_refused_in_one_line() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = tmp.path().join("ds");
    copy_dir(&dataset(), &ds);
    let file = shard_file(&ds);
    let good = std::fs::read(&file).unwrap();

    let mut bad = good.clone();
    bad[100] ^= 0x40; // inside the first record's data
    std::fs::write(&file, &bad).unwrap();
    let run = run_generate(
        &ds,
        &tmp.path().join("b1"),
        &["--calibration", &calibration(), "--camera", FRONT],
    );
    run.expect_code(1);
    let lines = run.stderr_lines();
    assert_eq!(lines.len(), 1, "{}", run.stderr);
    assert!(
        lines[0].contains("data CRC mismatch in the record at byte 0")
            && lines[0].contains("record 0")
            && lines[0].contains("tfrecord-00000-of-00001"),
        "{}",
        lines[0]
    );

    std::fs::write(&file, &good[..good.len() - 100]).unwrap();
    let run = run_generate(
        &ds,
        &tmp.path().join("b2"),
        &["--calibration", &calibration(), "--camera", FRONT],
    );
    run.expect_code(1);
    let lines = run.stderr_lines();
    assert_eq!(lines.len(), 1, "{}", run.stderr);
    assert!(
        lines[0].contains("truncated") && lines[0].contains("tfrecord-00000-of-00001"),
        "{}",
        lines[0]
    );
}

#[test]
fn episodes_and_every_select_steps_as_for_lerobot() {
    let tmp = tempfile::tempdir().unwrap();
    let cal = calibration();
    let base = [
        "--calibration",
        cal.as_str(),
        "--camera",
        SIDE,
        "--chunk",
        "3",
    ];
    let full = tmp.path().join("full");
    run_generate(&dataset(), &full, &base).expect_code(0);
    let part = tmp.path().join("part");
    let mut flags = base.to_vec();
    flags.extend(["--episodes", "1", "--every", "2"]);
    run_generate(&dataset(), &part, &flags).expect_code(0);
    let frames = |bank: &Path| -> Vec<viewbank::bank::BankFrame> {
        viewbank::bank::read_frames(bank)
            .unwrap()
            .map(|f| f.unwrap())
            .collect()
    };
    let (all, some) = (frames(&full), frames(&part));
    // Episode 1 of the split (6 steps): steps 0, 2, 4, numbered 0..3 in the bank.
    let ids: Vec<&str> = some.iter().map(|f| f.id.as_str()).collect();
    assert_eq!(
        ids,
        [
            format!("{SIDE}/ep000001/000000"),
            format!("{SIDE}/ep000001/000002"),
            format!("{SIDE}/ep000001/000004")
        ]
    );
    for (i, f) in some.iter().enumerate() {
        assert_eq!(f.record.frame_index, i);
        let same = all.iter().find(|g| g.id == f.id).unwrap();
        // The same frame: image, views (seeded by the frame id), calibration, and the action
        // chunk over the episode's real steps.
        assert!(
            f.record.source_image == same.record.source_image,
            "{}",
            f.id
        );
        assert!(f.record.views == same.record.views, "{}", f.id);
        assert_eq!(f.record.cam_k_from_robot, same.record.cam_k_from_robot);
        assert_eq!(f.record.actions, same.record.actions, "{}", f.id);
        assert_eq!(f.record.action_valid, same.record.action_valid, "{}", f.id);
        assert_eq!(f.episode, same.episode);
    }
    let source = viewbank::bank::read_index(&part)
        .unwrap()
        .config
        .source
        .unwrap();
    assert_eq!(source["every"], 2);
    assert_eq!(source["episodes"], serde_json::json!([1, 2]));
    // A range that holds no episode is a usage error naming the split's.
    let mut flags = base.to_vec();
    flags.extend(["--episodes", "5.."]);
    let run = run_generate(&dataset(), &tmp.path().join("none"), &flags);
    run.expect_code(2);
    assert!(
        run.stderr
            .contains("--episodes 5.. matches none of the split's 2 episodes"),
        "{}",
        run.stderr
    );
}

/// fixtures/rlds/ragged_sim (written by tensorflow-datasets, with its decode): a ragged step
/// feature `objects` (Sequence(Tensor((3,)))) and a variable-length episode list `tags`.
fn ragged_dataset() -> PathBuf {
    rlds_dir().join("ragged_sim/1.0.0")
}

#[test]
fn ragged_features_read_as_tfds_decodes_them() {
    use viewbank::input::rlds::{episode::Episode, features, tfrecord};
    let ds = ragged_dataset();
    let specs = features::parse(&std::fs::read(ds.join("features.json")).unwrap()).unwrap();
    let objects = &specs["steps/observation/objects"];
    assert!(objects.per_step);
    assert!(matches!(objects.kind, features::Kind::Ragged { ref shape, .. } if shape == &[3]));
    // The episode's `tags` list is not a step feature (it would count the steps wrongly).
    assert!(!specs["episode_metadata/tags"].per_step);
    assert!(matches!(
        specs["episode_metadata/tags"].kind,
        features::Kind::Other(_)
    ));
    let file = std::fs::read(ds.join("ragged_sim-train.tfrecord-00000-of-00001")).unwrap();
    let n = file.len() as u64;
    let mut cur = std::io::Cursor::new(&file[..]);
    let at = tfrecord::scan(&mut cur, n).unwrap();
    let want: serde_json::Value =
        serde_json::from_slice(&std::fs::read(rlds_dir().join("ragged_sim_decoded.json")).unwrap())
            .unwrap();
    assert_eq!(at.len(), 2);
    for (a, w) in at.iter().zip(want.as_array().unwrap()) {
        let bytes = tfrecord::read_record(&mut cur, *a, n).unwrap();
        let ep = Episode::decode(&bytes, &specs).unwrap();
        let rows = ep.ragged(objects).unwrap();
        let want_rows: Vec<Vec<f64>> = w["objects"]
            .as_array()
            .unwrap()
            .iter()
            .map(|items| {
                items
                    .as_array()
                    .unwrap()
                    .iter()
                    .flat_map(|i| i.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()))
                    .collect()
            })
            .collect();
        assert_eq!(ep.steps, want_rows.len());
        assert_eq!(rows, want_rows);
    }
    // Corrupt row lengths (one more item than the flat values hold) are refused by name.
    let mut features =
        viewbank::input::rlds::example::decode(&tfrecord::read_record(&mut cur, at[1], n).unwrap())
            .unwrap();
    let rows_key = "steps/observation/objects/ragged_row_lengths_0";
    let mut lengths: Vec<i64> = features[rows_key]
        .numbers()
        .unwrap()
        .iter()
        .map(|&x| x as i64)
        .collect();
    lengths[0] += 1;
    features.insert(
        rows_key.into(),
        viewbank::input::rlds::example::Feature::from_ints(lengths),
    );
    let err = Episode::decode(&viewbank::input::rlds::example::encode(features), &specs)
        .err()
        .unwrap();
    assert!(
        err.contains("ragged_flat_values") && err.contains("says"),
        "{err}"
    );
}

#[test]
fn a_dataset_with_ragged_features_generates_and_a_ragged_state_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let cal = tmp.path().join("cameras.json");
    std::fs::write(
        &cal,
        serde_json::json!({"image": {"width": 16, "height": 12,
            "K": [[14.0, 0.0, 8.0], [0.0, 14.0, 6.0], [0.0, 0.0, 1.0]],
            "cam_from_robot": [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 1.0], [0.0, 0.0, 0.0, 1.0]]}})
        .to_string(),
    )
    .unwrap();
    let cal = cal.display().to_string();
    let bank = tmp.path().join("bank");
    run_generate(
        &ragged_dataset(),
        &bank,
        &["--calibration", &cal, "--chunk", "1"],
    )
    .expect_code(0);
    // 3 + 4 steps, the actions as tfds decodes them (file order).
    let want: serde_json::Value =
        serde_json::from_slice(&std::fs::read(rlds_dir().join("ragged_sim_decoded.json")).unwrap())
            .unwrap();
    let want_actions: Vec<f32> = want
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|e| e["action"].as_array().unwrap().clone())
        .flat_map(|a| {
            a.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap() as f32)
                .collect::<Vec<_>>()
        })
        .collect();
    assert_eq!(cat_f32(&bank, "actions"), want_actions);
    let run = run_generate(
        &ragged_dataset(),
        &tmp.path().join("b2"),
        &[
            "--calibration",
            &cal,
            "--state-key",
            "steps/observation/objects",
        ],
    );
    run.expect_code(2);
    assert!(
        run.stderr.contains("ragged") && run.stderr.contains("expected a float vector per step"),
        "{}",
        run.stderr
    );
}

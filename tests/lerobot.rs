//! LeRobot datasets as `generate` input, over the fixtures written by the real lerobot library
//! (`fixtures/lerobot/{v30,v21}`, scripts/fixtures/make_lerobot_fixture.py) and LeRobot's own
//! decode of them (`*_decoded.npz`, `LeRobotDataset(..., video_backend="pyav")`).

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::npz::{Array, read_npz};
use common::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

const FRONT: &str = "observation.images.front";
const SIDE: &str = "observation.images.side";
/// Rows of the fixture: episodes of 10 and 8 frames.
const EPISODE_LENGTHS: [usize; 2] = [10, 8];
const ROWS: usize = 18;

fn lerobot_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/lerobot")
}

fn dataset(version: &str) -> PathBuf {
    lerobot_dir().join(version)
}

fn calibration() -> String {
    lerobot_dir().join("cameras.json").display().to_string()
}

fn plane_model() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fixtures/models/plane.onnx")
        .display()
        .to_string()
}

fn decoded(version: &str) -> BTreeMap<String, Array> {
    read_npz(&lerobot_dir().join(format!("{version}_decoded.npz")))
}

/// Fast settings: 2 views, any coverage, the constant-depth test model.
fn base_args(extra: &[&str]) -> Vec<String> {
    let mut a: Vec<String> = ["--views", "2", "--min-coverage", "0.05", "--model"]
        .map(String::from)
        .to_vec();
    a.push(plane_model());
    a.extend(extra.iter().map(|s| s.to_string()));
    a
}

fn run_generate(version: &str, out: &Path, extra: &[&str]) -> Run {
    let args = base_args(extra);
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    generate(&dataset(version), out, &refs)
}

/// Every shard of a bank, in order.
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

fn cat_i64(bank: &Path, name: &str) -> Vec<i64> {
    shards(bank).iter().flat_map(|s| s.i64s(name)).collect()
}

fn cat_f32(bank: &Path, name: &str) -> Vec<f32> {
    shards(bank).iter().flat_map(|s| s.f32s(name)).collect()
}

fn cat_f64(bank: &Path, name: &str) -> Vec<f64> {
    shards(bank).iter().flat_map(|s| s.f64s(name)).collect()
}

fn frame_ids(bank: &Path) -> Vec<String> {
    shards(bank)
        .iter()
        .flat_map(|s| serde_json::from_value::<Vec<String>>(s.meta_json("frame_ids")).unwrap())
        .collect()
}

fn instructions(bank: &Path) -> Vec<String> {
    shards(bank)
        .iter()
        .flat_map(|s| serde_json::from_value::<Vec<String>>(s.meta_json("instructions")).unwrap())
        .collect()
}

const IMG: usize = 72 * 96 * 3;

#[test]
fn source_images_equal_lerobots_own_decode_for_both_versions() {
    for version in ["v30", "v21"] {
        let tmp = tempfile::tempdir().unwrap();
        let bank = tmp.path().join("bank");
        run_generate(version, &bank, &["--calibration", &calibration()]).expect_code(0);
        assert_verifies(&bank);
        let npz = decoded(version);
        let src = cat_raw(&bank, "source_image");
        assert_eq!(src.len(), 2 * ROWS * IMG, "{version}: two cameras per row");
        let ids = frame_ids(&bank);
        let (front, side) = (npz["front"].u8s(), npz["side"].u8s());
        for row in 0..ROWS {
            assert!(ids[2 * row].starts_with(FRONT) && ids[2 * row + 1].starts_with(SIDE));
            let f = &src[2 * row * IMG..(2 * row + 1) * IMG];
            let s = &src[(2 * row + 1) * IMG..(2 * row + 2) * IMG];
            let worst = f
                .iter()
                .zip(&front[row * IMG..(row + 1) * IMG])
                .map(|(a, b)| a.abs_diff(*b))
                .max()
                .unwrap();
            assert!(
                worst <= 1,
                "{version} row {row}: video frame differs by {worst}"
            );
            assert_eq!(
                s,
                &side[row * IMG..(row + 1) * IMG],
                "{version} row {row}: image feature"
            );
        }
    }
}

#[test]
fn rows_join_back_to_the_parquet_and_chunks_pad_at_episode_ends() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    run_generate(
        "v30",
        &bank,
        &[
            "--calibration",
            &calibration(),
            "--camera",
            FRONT,
            "--chunk",
            "4",
        ],
    )
    .expect_code(0);
    let npz = decoded("v30");
    let col = |k: &str| npz[k].data.clone();
    assert_eq!(
        cat_i64(&bank, "lerobot_index"),
        col("index").iter().map(|&x| x as i64).collect::<Vec<_>>()
    );
    assert_eq!(
        cat_i64(&bank, "lerobot_episode_index"),
        col("episode_index")
            .iter()
            .map(|&x| x as i64)
            .collect::<Vec<_>>()
    );
    assert_eq!(
        cat_i64(&bank, "lerobot_frame_index"),
        col("frame_index")
            .iter()
            .map(|&x| x as i64)
            .collect::<Vec<_>>()
    );
    assert_eq!(
        cat_i64(&bank, "lerobot_task_index"),
        col("task_index")
            .iter()
            .map(|&x| x as i64)
            .collect::<Vec<_>>()
    );
    assert_eq!(
        cat_f32(&bank, "lerobot_timestamp"),
        col("timestamp")
            .iter()
            .map(|&x| x as f32)
            .collect::<Vec<_>>()
    );
    assert_eq!(
        cat_i64(&bank, "frame_index"),
        (0..ROWS as i64).collect::<Vec<_>>()
    );
    let state = cat_f32(&bank, "state");
    assert_eq!(
        state,
        col("state").iter().map(|&x| x as f32).collect::<Vec<_>>()
    );
    // actions[f, t] = action of row f + t within the episode, the last one repeated past its end.
    let actions = cat_f32(&bank, "actions");
    let valid = cat_raw(&bank, "action_valid");
    let action = col("action");
    let mut row = 0;
    for len in EPISODE_LENGTHS {
        for j in 0..len {
            for t in 0..4 {
                let src = row - j + (j + t).min(len - 1);
                let f = row;
                assert_eq!(
                    &actions[(f * 4 + t) * 8..(f * 4 + t + 1) * 8],
                    &action[src * 8..src * 8 + 8]
                        .iter()
                        .map(|&x| x as f32)
                        .collect::<Vec<_>>()[..],
                    "frame {f} position {t}"
                );
                assert_eq!(
                    valid[f * 4 + t],
                    u8::from(j + t < len),
                    "frame {f} position {t}"
                );
            }
            row += 1;
        }
    }
    let tasks = instructions(&bank);
    assert_eq!(tasks[0], "pick up the green block");
    assert_eq!(tasks[ROWS - 1], "pick up the yellow block");
    let config = &read_index(&bank)["config"]["source"];
    assert_eq!(config["kind"], "lerobot");
    assert_eq!(config["tasks"]["0"], "pick up the green block");
    assert_eq!(frame_ids(&bank)[13], format!("{FRONT}/ep000001/000003"));
}

#[test]
fn every_and_episodes_select_rows() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    run_generate(
        "v30",
        &bank,
        &[
            "--calibration",
            &calibration(),
            "--camera",
            FRONT,
            "--every",
            "3",
        ],
    )
    .expect_code(0);
    let want: Vec<String> = [(0, 0), (0, 3), (0, 6), (0, 9), (1, 0), (1, 3), (1, 6)]
        .iter()
        .map(|(e, f)| format!("{FRONT}/ep{e:06}/{f:06}"))
        .collect();
    assert_eq!(frame_ids(&bank), want);
    assert_eq!(cat_i64(&bank, "frame_index"), (0..7).collect::<Vec<_>>());
    assert_eq!(
        cat_i64(&bank, "lerobot_index"),
        vec![0, 3, 6, 9, 10, 13, 16]
    );
    let bank2 = tmp.path().join("bank2");
    run_generate(
        "v21",
        &bank2,
        &["--calibration", &calibration(), "--episodes", "1..2"],
    )
    .expect_code(0);
    let ids = frame_ids(&bank2);
    assert_eq!(ids.len(), 2 * 8);
    assert!(ids.iter().all(|id| id.contains("/ep000001/")), "{ids:?}");
    assert_eq!(cat_i64(&bank2, "lerobot_index")[0], 10);
    // Frames of episode 1 equal LeRobot's decode of rows 10.. .
    let npz = decoded("v21");
    let src = cat_raw(&bank2, "source_image");
    assert_eq!(&src[IMG..2 * IMG], &npz["side"].u8s()[10 * IMG..11 * IMG]);
}

/// cam_from_robot and intrinsics of every frame of a bank.
fn calibration_of(bank: &Path) -> (Vec<f64>, Vec<f64>) {
    (cat_f64(bank, "cam_from_robot"), cat_f64(bank, "intrinsics"))
}

#[test]
fn per_frame_columns_give_the_table_calibration() {
    let tmp = tempfile::tempdir().unwrap();
    let table = tmp.path().join("table");
    run_generate("v30", &table, &["--calibration", &calibration()]).expect_code(0);
    // One convention covers all pose columns: the front's 4x4 is not a 6-vector.
    let run = run_generate(
        "v30",
        &tmp.path().join("mixed"),
        &[
            "--intrinsics-column",
            &format!("{FRONT}=observation.front.intrinsics"),
            "--pose-column",
            &format!("{FRONT}=observation.front.robot_from_cam"),
            "--pose-convention",
            "droid-xyz-euler",
            "--camera",
            FRONT,
        ],
    );
    run.expect_code(1);
    assert!(
        run.stderr.contains("observation.front.robot_from_cam"),
        "{}",
        run.stderr
    );
    // Side alone from its DROID column, front alone from its 4x4 column.
    let side = tmp.path().join("side");
    run_generate(
        "v30",
        &side,
        &[
            "--camera",
            SIDE,
            "--intrinsics-column",
            "observation.side.intrinsics",
            "--pose-column",
            "observation.side.extrinsics",
            "--pose-convention",
            "droid-xyz-euler",
        ],
    )
    .expect_code(0);
    let front = tmp.path().join("front");
    run_generate(
        "v30",
        &front,
        &[
            "--camera",
            FRONT,
            "--intrinsics-column",
            "observation.front.intrinsics",
            "--pose-column",
            "observation.front.robot_from_cam",
        ],
    )
    .expect_code(0);
    let (t_pose, t_k) = calibration_of(&table);
    for (bank, offset) in [(&front, 0), (&side, 1)] {
        let (pose, k) = calibration_of(bank);
        for row in 0..ROWS {
            let tf = 2 * row + offset;
            for i in 0..16 {
                let (a, b) = (pose[row * 16 + i], t_pose[tf * 16 + i]);
                assert!(
                    (a - b).abs() < 2e-6,
                    "{} row {row} [{i}]: {a} vs {b}",
                    bank.display()
                );
            }
            for i in 0..9 {
                assert!((k[row * 9 + i] - t_k[tf * 9 + i]).abs() < 1e-5);
            }
        }
    }
}

#[test]
fn missing_calibration_and_geometry_are_usage_errors_naming_every_way() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("bank");
    let run = run_generate("v30", &out, &[]);
    run.expect_code(2);
    let err = run.stderr_lines().join("\n");
    for way in [
        "--calibration",
        "--intrinsics-column",
        "--pose-column",
        "--pose-convention",
    ] {
        assert!(err.contains(way), "{way} missing from: {err}");
    }
    assert_eq!(run.stderr_lines().len(), 1, "{err}");
    let run = generate(&dataset("v30"), &out, &["--calibration", &calibration()]);
    run.expect_code(2);
    assert!(run.stderr.contains("--model"), "{}", run.stderr);
    // LeRobot flags on viewbank's own format.
    let run = generate(&fixtures(), &out, &["--every", "2"]);
    run.expect_code(2);
    assert!(
        run.stderr.contains("--every") && run.stderr.contains("LeRobot"),
        "{}",
        run.stderr
    );
    assert!(!out.join("shard-00000.safetensors").exists());
}

#[test]
fn calibration_size_rescales_k_and_a_mismatch_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let mut cams: serde_json::Map<String, serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(calibration()).unwrap()).unwrap();
    for cam in cams.values_mut() {
        cam["width"] = 192.into();
        cam["height"] = 144.into();
        cam["K"] = serde_json::json!([[180.0, 0.0, 95.5], [0.0, 180.0, 71.5], [0.0, 0.0, 1.0]]);
    }
    let big = tmp.path().join("cameras_192x144.json");
    std::fs::write(&big, serde_json::to_string(&cams).unwrap()).unwrap();
    let big = big.display().to_string();
    let run = run_generate("v30", &tmp.path().join("refused"), &["--calibration", &big]);
    run.expect_code(1);
    assert!(
        run.stderr.contains("192x144") && run.stderr.contains("--calibration-size"),
        "{}",
        run.stderr
    );
    let scaled = tmp.path().join("scaled");
    run_generate(
        "v30",
        &scaled,
        &["--calibration", &big, "--calibration-size", "192x144"],
    )
    .expect_code(0);
    let plain = tmp.path().join("plain");
    run_generate("v30", &plain, &["--calibration", &calibration()]).expect_code(0);
    assert_eq!(
        cat_f64(&scaled, "intrinsics"),
        cat_f64(&plain, "intrinsics")
    );
}

#[test]
fn bad_inputs_are_one_line_errors_naming_the_file_episode_and_frame() {
    let tmp = tempfile::tempdir().unwrap();
    // A camera that is not a feature.
    let run = run_generate(
        "v30",
        &tmp.path().join("a"),
        &[
            "--calibration",
            &calibration(),
            "--camera",
            "observation.images.nope",
        ],
    );
    run.expect_code(1);
    assert!(
        run.stderr.contains("observation.images.nope") && run.stderr.contains(FRONT),
        "{}",
        run.stderr
    );
    // A calibration column of the wrong shape.
    let run = run_generate(
        "v30",
        &tmp.path().join("b"),
        &[
            "--camera",
            FRONT,
            "--intrinsics-column",
            "observation.state",
            "--pose-column",
            "observation.front.robot_from_cam",
        ],
    );
    run.expect_code(1);
    assert!(
        run.stderr.contains("observation.state") && run.stderr.contains("9 values"),
        "{}",
        run.stderr
    );
    // A video that is not a video.
    let ds = tmp.path().join("v30");
    copy_dir(&dataset("v30"), &ds);
    let mp4 = ds.join("videos").join(FRONT).join("chunk-000/file-000.mp4");
    std::fs::write(&mp4, b"not an mp4").unwrap();
    let out = tmp.path().join("c");
    let args = base_args(&["--calibration", &calibration(), "--quiet"]);
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    let run = generate(&ds, &out, &refs);
    run.expect_code(1);
    assert_eq!(run.stderr_lines().len(), 1, "{}", run.stderr);
    assert!(
        run.stderr.contains("file-000.mp4") && run.stderr.contains("episode 0, frame 0"),
        "{}",
        run.stderr
    );
    assert!(shard_names(&out).is_empty());
    // A timestamp with no frame: episode 0's video replaced by episode 1's (8 of 10 frames).
    let ds = tmp.path().join("v21");
    copy_dir(&dataset("v21"), &ds);
    let videos = ds.join("videos/chunk-000").join(FRONT);
    std::fs::copy(
        videos.join("episode_000001.mp4"),
        videos.join("episode_000000.mp4"),
    )
    .unwrap();
    let out = tmp.path().join("d");
    let run = generate(&ds, &out, &refs);
    run.expect_code(1);
    assert!(
        run.stderr.contains("episode 0, frame 8") && run.stderr.contains("no frame at 0.8"),
        "{}",
        run.stderr
    );
    assert!(run.stderr.contains("episode_000000.mp4"), "{}", run.stderr);
    assert!(
        shard_names(&out).is_empty(),
        "the shard holding frame 8 must not exist"
    );
}

#[test]
fn partitions_threads_and_resume_give_the_same_bank() {
    let tmp = tempfile::tempdir().unwrap();
    let whole = tmp.path().join("whole");
    let common = [
        "--calibration",
        calibration().leak(),
        "--frames-per-shard",
        "5",
    ];
    run_generate("v30", &whole, &common).expect_code(0);
    let parts = tmp.path().join("parts");
    for p in ["0/3", "1/3", "2/3"] {
        let mut a = common.to_vec();
        a.extend(["--partition", p, "--threads", "1"]);
        run_generate("v30", &parts, &a).expect_code(0);
    }
    viewbank(["index", parts.to_str().unwrap()]).expect_code(0);
    assert_same_bank(&whole, &parts);
    // Rerun: every shard kept.
    let run = run_generate("v30", &whole, &[&common[..], &["--json"]].concat());
    run.expect_code(0);
    assert_eq!(run.json()["shards_kept"], 8);
}

#[test]
fn preview_tiles_are_the_banks_views_with_holes_coloured() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    run_generate("v30", &bank, &["--calibration", &calibration()]).expect_code(0);
    let sheet = tmp.path().join("sheet.png");
    viewbank([
        "preview",
        bank.to_str().unwrap(),
        "--index",
        "1",
        "--frames",
        "2",
        "--masks",
        "--out",
        sheet.to_str().unwrap(),
    ])
    .expect_code(0);
    let img = image::open(&sheet).unwrap().to_rgb8();
    let img = &img;
    let layout = viewbank::preview::SheetLayout {
        tile_w: 96,
        tile_h: 72,
        columns: 3,
        rows_per_frame: 2,
        frames: 2,
    };
    assert_eq!(
        (img.width(), img.height()),
        (layout.width(), layout.height())
    );
    let shard = Shard::of(&bank, 0);
    for f in 0..2u32 {
        let i = 1 + f as usize;
        let tile = |row: u32, col: u32| -> Vec<u8> {
            let (x0, y0) = layout.tile_origin(f, row, col);
            (0..72)
                .flat_map(|y| (0..96).flat_map(move |x| img.get_pixel(x0 + x, y0 + y).0))
                .collect()
        };
        assert_eq!(tile(0, 0), shard.frame_raw("source_image", i));
        let views = shard.frame_raw("views", i);
        let masks = shard.frame_raw("masks", i);
        for k in 0..2 {
            let view = &views[k * IMG..(k + 1) * IMG];
            let mask = &masks[k * 72 * 96..(k + 1) * 72 * 96];
            let want: Vec<u8> = (0..72 * 96)
                .flat_map(|p| {
                    if mask[p] == 1 {
                        [view[3 * p], view[3 * p + 1], view[3 * p + 2]]
                    } else {
                        viewbank::preview::HOLE_RGB
                    }
                })
                .collect();
            assert!(mask.contains(&0) && mask.contains(&1));
            assert_eq!(tile(0, k as u32 + 1), want, "frame {i} view {k}");
            let mask_rgb: Vec<u8> = mask.iter().flat_map(|&m| [m * 255; 3]).collect();
            assert_eq!(tile(1, k as u32 + 1), mask_rgb, "frame {i} mask {k}");
        }
    }
    // By id: the same first tile.
    let by_id = tmp.path().join("by_id.png");
    viewbank([
        "preview",
        bank.to_str().unwrap(),
        "--frame",
        &format!("{SIDE}/ep000000/000000"),
        "--out",
        by_id.to_str().unwrap(),
    ])
    .expect_code(0);
    let a = image::open(&by_id).unwrap().to_rgb8();
    let (x0, y0) = layout.tile_origin(0, 0, 0);
    assert_eq!(a.get_pixel(x0 + 5, y0 + 5), img.get_pixel(x0 + 5, y0 + 5));
    let run = viewbank([
        "preview",
        bank.to_str().unwrap(),
        "--frame",
        "nope",
        "--out",
        by_id.to_str().unwrap(),
    ]);
    run.expect_code(2);
    assert!(run.stderr.contains("nope"));
}

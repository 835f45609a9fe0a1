//! Every bad-input case of issue 2 ("Bad input"): a copy of `fixtures/tabletop` is corrupted in
//! a temporary directory and `viewbank generate` must
//! - exit non-zero (1; usage errors are covered in generate_cli.rs),
//! - print exactly one line on stderr (with `--quiet`, so no progress lines) that names the
//!   offending file and the manifest line or the frame id (or, for cameras.json, the line and
//!   the camera),
//! - leave no `shard-*.safetensors` of the affected range under its final name, and no
//!   temporary file.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use serde_json::{Map, Value, json};
use std::path::{Path, PathBuf};

/// A dataset copy in its own temporary directory; `bank` is where the output goes.
struct Fixture {
    _tmp: tempfile::TempDir,
    ds: PathBuf,
    bank: PathBuf,
}

impl Fixture {
    fn new() -> Fixture {
        let tmp = tempfile::tempdir().unwrap();
        let ds = copy_fixtures(tmp.path());
        let bank = tmp.path().join("bank");
        Fixture {
            _tmp: tmp,
            ds,
            bank,
        }
    }

    fn path(&self, rel: &str) -> PathBuf {
        self.ds.join(rel)
    }

    fn frames_jsonl(&self) -> String {
        self.path("frames.jsonl").display().to_string()
    }

    fn cameras_json(&self) -> String {
        self.path("cameras.json").display().to_string()
    }

    /// Replaces line `n` (1-based) of frames.jsonl with `text`.
    fn set_line(&self, n: usize, text: &str) {
        let mut lines = manifest_lines(&self.ds);
        lines[n - 1] = text.to_owned();
        std::fs::write(self.path("frames.jsonl"), lines.join("\n") + "\n").unwrap();
    }

    /// Line `n` (1-based) of frames.jsonl as JSON, edited, with `"__INF__"` written as `1e999`
    /// (JSON has no literal for infinity; 1e999 overflows an f64).
    fn edit_line_raw(&self, n: usize, edit: impl FnOnce(&mut Map<String, Value>)) {
        let lines = manifest_lines(&self.ds);
        let Value::Object(mut m) = serde_json::from_str(&lines[n - 1]).unwrap() else {
            panic!("line {n} is not an object");
        };
        edit(&mut m);
        self.set_line(
            n,
            &Value::Object(m).to_string().replace("\"__INF__\"", "1e999"),
        );
    }

    /// Runs `generate --quiet EXTRA`, expects a rejection with exit code `code`, one stderr
    /// line holding every needle, and no shard or temp file in the bank. Returns the line.
    fn rejected(&self, extra: &[&str], code: i32, needles: &[&str]) -> String {
        let mut args = vec!["--quiet"];
        args.extend_from_slice(extra);
        let run = generate(&self.ds, &self.bank, &args);
        run.expect_code(code);
        assert!(run.stdout.is_empty(), "stdout: {}", run.stdout);
        let lines: Vec<&str> = run.stderr.lines().collect();
        assert_eq!(lines.len(), 1, "expected one stderr line, got {lines:#?}");
        let line = lines[0];
        assert!(line.starts_with("viewbank: error: "), "{line}");
        for needle in needles {
            assert!(line.contains(needle), "error lacks {needle:?}: {line}");
        }
        assert!(
            shard_names(&self.bank).is_empty(),
            "shards written: {:?}",
            shard_names(&self.bank)
        );
        assert!(!self.bank.join("index.json").exists(), "index.json written");
        assert_no_temp_files(&self.bank);
        line.to_owned()
    }

    /// `rejected` with exit code 1.
    fn error(&self, needles: &[&str]) -> String {
        self.rejected(&[], 1, needles)
    }

    fn accepted(&self, extra: &[&str]) {
        let mut args = vec!["--quiet"];
        args.extend_from_slice(extra);
        generate_ok(&self.ds, &self.bank, &args);
        assert_verifies(&self.bank);
    }
}

/// The 1-based line of the first occurrence of `needle` in `text`.
fn line_of(text: &str, needle: &str) -> usize {
    text[..text.find(needle).expect("needle")]
        .matches('\n')
        .count()
        + 1
}

fn s(p: PathBuf) -> String {
    p.display().to_string()
}

// ---- images -------------------------------------------------------------------------------

#[test]
fn missing_image() {
    let fx = Fixture::new();
    std::fs::remove_file(fx.path("rgb/ep0_001.png")).unwrap();
    fx.error(&[
        &s(fx.path("rgb/ep0_001.png")),
        "ep0/001",
        "line 2",
        "not found",
    ]);
}

#[test]
fn undecodable_image() {
    let fx = Fixture::new();
    std::fs::write(fx.path("rgb/ep0_001.png"), b"this is not a PNG").unwrap();
    fx.error(&[&s(fx.path("rgb/ep0_001.png")), "ep0/001"]);

    let fx = Fixture::new();
    let png = std::fs::read(fx.path("rgb/ep0_001.png")).unwrap();
    std::fs::write(fx.path("rgb/ep0_001.png"), &png[..png.len() / 3]).unwrap();
    fx.error(&[&s(fx.path("rgb/ep0_001.png")), "ep0/001"]);

    let fx = Fixture::new();
    let jpg = std::fs::read(fx.path("rgb/ep1_002.jpg")).unwrap();
    std::fs::write(fx.path("rgb/ep1_002.jpg"), &jpg[..40]).unwrap();
    fx.error(&[&s(fx.path("rgb/ep1_002.jpg")), "ep1/002"]);

    // A directory where the image should be.
    let fx = Fixture::new();
    std::fs::remove_file(fx.path("rgb/ep0_000.png")).unwrap();
    std::fs::create_dir(fx.path("rgb/ep0_000.png")).unwrap();
    fx.error(&[&s(fx.path("rgb/ep0_000.png")), "ep0/000"]);
}

#[test]
fn image_size_differs_from_the_camera() {
    let fx = Fixture::new();
    write_rgb_png(&fx.path("rgb/ep0_001.png"), 48, 36);
    fx.error(&[&s(fx.path("rgb/ep0_001.png")), "ep0/001", "48x36", "96x72"]);
}

// ---- depth --------------------------------------------------------------------------------

#[test]
fn missing_depth() {
    let fx = Fixture::new();
    std::fs::remove_file(fx.path("depth/ep0_002.png")).unwrap();
    fx.error(&[&s(fx.path("depth/ep0_002.png")), "ep0/002", "line 3"]);

    let fx = Fixture::new();
    std::fs::remove_file(fx.path("depth/ep1_000.npy")).unwrap();
    fx.error(&[&s(fx.path("depth/ep1_000.npy")), "ep1/000", "line 4"]);
}

#[test]
fn undecodable_depth() {
    let fx = Fixture::new();
    std::fs::write(fx.path("depth/ep0_002.png"), b"garbage").unwrap();
    fx.error(&[&s(fx.path("depth/ep0_002.png")), "ep0/002"]);

    // An 8-bit PNG is not a depth map in depth units.
    let fx = Fixture::new();
    image::GrayImage::new(96, 72)
        .save(fx.path("depth/ep0_002.png"))
        .unwrap();
    fx.error(&[&s(fx.path("depth/ep0_002.png")), "ep0/002", "16-bit"]);

    let fx = Fixture::new();
    std::fs::write(fx.path("depth/ep1_000.npy"), b"\x93NUMPY garbage").unwrap();
    fx.error(&[&s(fx.path("depth/ep1_000.npy")), "ep1/000"]);

    // Truncated data.
    let fx = Fixture::new();
    let npy = std::fs::read(fx.path("depth/ep1_000.npy")).unwrap();
    std::fs::write(fx.path("depth/ep1_000.npy"), &npy[..npy.len() - 4]).unwrap();
    fx.error(&[&s(fx.path("depth/ep1_000.npy")), "ep1/000"]);

    // An integer dtype.
    let fx = Fixture::new();
    let mut npy = std::fs::read(fx.path("depth/ep1_000.npy")).unwrap();
    let at = npy
        .windows(3)
        .position(|w| w == b"<f4")
        .expect("float32 .npy");
    npy[at + 1] = b'i';
    std::fs::write(fx.path("depth/ep1_000.npy"), &npy).unwrap();
    fx.error(&[&s(fx.path("depth/ep1_000.npy")), "ep1/000", "float32"]);
}

#[test]
fn depth_size_differs_from_the_camera() {
    let fx = Fixture::new();
    write_depth_png(&fx.path("depth/ep0_002.png"), 95, 72, |_, _| 1000);
    fx.error(&[
        &s(fx.path("depth/ep0_002.png")),
        "ep0/002",
        "95x72",
        "96x72",
    ]);

    let fx = Fixture::new();
    let data = vec![1.0f32; 72 * 95];
    std::fs::write(
        fx.path("depth/ep1_000.npy"),
        viewbank::npy::write_f32_2d(72, 95, &data),
    )
    .unwrap();
    fx.error(&[&s(fx.path("depth/ep1_000.npy")), "ep1/000", "95x72"]);
}

#[test]
fn a_frame_without_depth_needs_a_geometry_model() {
    let fx = Fixture::new();
    edit_frame(&fx.ds, 1, |m| {
        m.remove("depth");
    });
    fx.error(&["ep0/001", "line 2", "depth"]);
}

// ---- manifest structure ---------------------------------------------------------------------

#[test]
fn unknown_camera() {
    let fx = Fixture::new();
    edit_frame(&fx.ds, 2, |m| {
        m.insert("camera".into(), json!("top"));
    });
    fx.error(&[&fx.frames_jsonl(), "line 3", "ep0/002", "`top`"]);
}

#[test]
fn duplicate_id() {
    let fx = Fixture::new();
    edit_frame(&fx.ds, 3, |m| {
        m.insert("id".into(), json!("ep0/000"));
    });
    fx.error(&[&fx.frames_jsonl(), "line 4", "ep0/000", "duplicate"]);
}

#[test]
fn line_numbers_count_blank_lines() {
    // Blank lines are skipped but still counted: the 3rd frame sits on line 5 here.
    let fx = Fixture::new();
    let mut lines = manifest_lines(&fx.ds);
    lines.insert(0, String::new());
    lines.insert(2, "   ".into());
    std::fs::write(fx.path("frames.jsonl"), lines.join("\n") + "\n").unwrap();
    fx.edit_line_raw(5, |m| {
        m.insert("camera".into(), json!("top"));
    });
    fx.error(&[&fx.frames_jsonl(), "line 5", "ep0/002"]);
}

#[test]
fn malformed_lines() {
    let fx = Fixture::new();
    fx.set_line(2, "{\"id\": \"ep0/001\", ");
    fx.error(&[&fx.frames_jsonl(), "line 2", "JSON"]);

    let fx = Fixture::new();
    fx.set_line(2, "[1, 2]");
    fx.error(&[&fx.frames_jsonl(), "line 2"]);

    let fx = Fixture::new();
    fx.edit_line_raw(2, |m| {
        m.remove("id");
    });
    fx.error(&[&fx.frames_jsonl(), "line 2", "`id`"]);

    let fx = Fixture::new();
    fx.edit_line_raw(2, |m| {
        m.remove("image");
    });
    fx.error(&[&fx.frames_jsonl(), "line 2", "ep0/001", "`image`"]);

    let fx = Fixture::new();
    fx.edit_line_raw(2, |m| {
        m.remove("camera");
    });
    fx.error(&[&fx.frames_jsonl(), "line 2", "ep0/001", "`camera`"]);

    let fx = Fixture::new();
    fx.edit_line_raw(2, |m| {
        m.insert("image".into(), json!(7));
    });
    fx.error(&[&fx.frames_jsonl(), "line 2", "ep0/001", "`image`"]);
}

#[test]
fn empty_manifest() {
    for text in ["", "\n", "\n  \n\t\n"] {
        let fx = Fixture::new();
        std::fs::write(fx.path("frames.jsonl"), text).unwrap();
        fx.error(&[&fx.frames_jsonl(), "empty manifest"]);
    }
}

#[test]
fn missing_dataset_files() {
    let fx = Fixture::new();
    std::fs::remove_file(fx.path("frames.jsonl")).unwrap();
    fx.error(&[&fx.frames_jsonl()]);
    let fx = Fixture::new();
    std::fs::remove_file(fx.path("cameras.json")).unwrap();
    fx.error(&[&fx.cameras_json()]);
}

// ---- paths --------------------------------------------------------------------------------

#[test]
fn absolute_paths_are_refused() {
    // The file exists: it is refused for being absolute, not for being missing.
    let fx = Fixture::new();
    let abs = s(fx.path("rgb/ep0_001.png"));
    edit_frame(&fx.ds, 1, |m| {
        m.insert("image".into(), json!(abs));
    });
    fx.error(&[&fx.frames_jsonl(), "line 2", "ep0/001", "absolute"]);

    let fx = Fixture::new();
    let abs = s(fx.path("depth/ep0_001.png"));
    edit_frame(&fx.ds, 1, |m| {
        m.insert("depth".into(), json!(abs));
    });
    fx.error(&[&fx.frames_jsonl(), "line 2", "ep0/001", "absolute"]);
}

#[test]
fn paths_leaving_the_dataset_are_refused() {
    for rel in [
        "../ds/rgb/ep0_001.png",
        "rgb/../../ds/rgb/ep0_001.png",
        "./../ds/rgb/ep0_001.png",
    ] {
        let fx = Fixture::new();
        assert!(
            fx.ds.join(rel).is_file(),
            "{rel} should name an existing file"
        );
        edit_frame(&fx.ds, 1, |m| {
            m.insert("image".into(), json!(rel));
        });
        fx.error(&[&fx.frames_jsonl(), "line 2", "ep0/001", "leaves"]);
    }
    let fx = Fixture::new();
    edit_frame(&fx.ds, 0, |m| {
        m.insert("depth".into(), json!("../ds/depth/ep0_000.png"));
    });
    fx.error(&[&fx.frames_jsonl(), "line 1", "ep0/000", "leaves"]);
    // `..` that stays inside is fine.
    let fx = Fixture::new();
    edit_frame(&fx.ds, 1, |m| {
        m.insert("image".into(), json!("depth/../rgb/ep0_001.png"));
    });
    fx.accepted(&[]);
}

// ---- intrinsics ---------------------------------------------------------------------------

#[test]
fn non_finite_numbers_in_k() {
    // cameras.json: the JSON parser rejects the overflowing number, with its line.
    let fx = Fixture::new();
    let text = std::fs::read_to_string(fx.path("cameras.json")).unwrap();
    let bad = text.replacen("[90.0, 0.0, 47.5]", "[1e999, 0.0, 47.5]", 1);
    assert_ne!(bad, text);
    std::fs::write(fx.path("cameras.json"), bad).unwrap();
    let line = format!("line {}", line_of(&text, "[90.0, 0.0, 47.5]"));
    fx.error(&[&fx.cameras_json(), &line, "out of range"]);

    let fx = Fixture::new();
    fx.edit_line_raw(5, |m| {
        m.insert(
            "K".into(),
            json!([[99.0, 0.0, "__INF__"], [0.0, 99.0, 35.5], [0.0, 0.0, 1.0]]),
        );
    });
    fx.error(&[&fx.frames_jsonl(), "line 5", "out of range"]);

    // -1e999 too; and NaN, which is not JSON.
    let fx = Fixture::new();
    let line = manifest_lines(&fx.ds)[4].replacen("[[99.0", "[[-1e999", 1);
    fx.set_line(5, &line);
    fx.error(&[&fx.frames_jsonl(), "line 5"]);
    let fx = Fixture::new();
    let line = manifest_lines(&fx.ds)[4].replacen("[[99.0", "[[NaN", 1);
    fx.set_line(5, &line);
    fx.error(&[&fx.frames_jsonl(), "line 5"]);
}

#[test]
fn k_of_the_wrong_form() {
    let bad_ks = [
        json!([[90.0, 0.0, 47.5], [0.0, 90.0, 35.5], [0.0, 0.0, 2.0]]),
        json!([[90.0, 0.0, 47.5], [0.5, 90.0, 35.5], [0.0, 0.0, 1.0]]),
        json!([[90.0, 0.0, 47.5], [0.0, 90.0, 35.5], [0.1, 0.0, 1.0]]),
        json!([[90.0, 0.0, 47.5], [0.0, 90.0, 35.5], [0.0, 0.1, 1.0]]),
        json!([[90.0, 0.0, 47.5], [0.0, 90.0, 35.5]]),
        json!([[90.0, 0.0], [0.0, 90.0], [0.0, 0.0]]),
        json!([90.0, 90.0, 47.5, 35.5]),
        json!("K"),
        json!([[90.0, 0.0, "47.5"], [0.0, 90.0, 35.5], [0.0, 0.0, 1.0]]),
    ];
    for k in &bad_ks {
        let fx = Fixture::new();
        edit_frame(&fx.ds, 4, |m| {
            m.insert("K".into(), k.clone());
        });
        fx.error(&[&fx.frames_jsonl(), "line 5", "ep1/001", "K"]);

        let fx = Fixture::new();
        edit_camera(&fx.ds, "side", |m| {
            m.insert("K".into(), k.clone());
        });
        let line = fx.error(&[&fx.cameras_json(), "`side`", "K"]);
        assert!(
            line.contains(&format!("line {}", camera_line(&fx.ds, "side"))),
            "{line}"
        );
    }
    // A skew is allowed.
    let fx = Fixture::new();
    edit_frame(&fx.ds, 4, |m| {
        m.insert(
            "K".into(),
            json!([[99.0, 0.5, 47.5], [0.0, 99.0, 35.5], [0.0, 0.0, 1.0]]),
        );
    });
    fx.accepted(&[]);
}

#[test]
fn non_positive_focal_lengths() {
    for (fx_, fy_) in [(0.0, 90.0), (90.0, 0.0), (-90.0, 90.0), (90.0, -1.0)] {
        let k = json!([[fx_, 0.0, 47.5], [0.0, fy_, 35.5], [0.0, 0.0, 1.0]]);
        let fx = Fixture::new();
        edit_frame(&fx.ds, 4, |m| {
            m.insert("K".into(), k.clone());
        });
        fx.error(&[&fx.frames_jsonl(), "line 5", "ep1/001", "positive"]);

        let fx = Fixture::new();
        edit_camera(&fx.ds, "front", |m| {
            m.insert("K".into(), k.clone());
        });
        let line = fx.error(&[&fx.cameras_json(), "`front`", "positive"]);
        assert!(
            line.contains(&format!("line {}", camera_line(&fx.ds, "front"))),
            "{line}"
        );
    }
}

// ---- poses --------------------------------------------------------------------------------

/// The 1-based line of camera `name`'s key in the pretty cameras.json the helpers write.
fn camera_line(ds: &Path, name: &str) -> usize {
    let text = std::fs::read_to_string(ds.join("cameras.json")).unwrap();
    let key = format!("\n  \"{name}\":");
    text[..text.find(&key).expect("camera key")]
        .matches('\n')
        .count()
        + 2
}

fn side_cam_from_robot(ds: &Path) -> Vec<Vec<f64>> {
    serde_json::from_value(read_cameras(ds)["side"]["cam_from_robot"].clone()).unwrap()
}

#[test]
fn non_finite_numbers_in_a_pose() {
    let fx = Fixture::new();
    let text = std::fs::read_to_string(fx.path("cameras.json")).unwrap();
    let bad = text.replacen("1.2325094247", "1e999", 1);
    assert_ne!(bad, text);
    std::fs::write(fx.path("cameras.json"), bad).unwrap();
    let line = format!("line {}", line_of(&text, "1.2325094247"));
    fx.error(&[&fx.cameras_json(), &line, "out of range"]);

    let fx = Fixture::new();
    fx.edit_line_raw(2, |m| {
        m.insert(
            "robot_from_cam".into(),
            json!({"translation": [0.1, "__INF__", 0.3], "quaternion_xyzw": [0.0, 0.0, 0.0, 1.0]}),
        );
    });
    fx.error(&[&fx.frames_jsonl(), "line 2", "out of range"]);

    let fx = Fixture::new();
    let mut pose = side_cam_from_robot(&fx.ds);
    fx.edit_line_raw(4, |m| {
        pose[1][3] = 0.0;
        let mut v = serde_json::to_value(&pose).unwrap();
        v[1][3] = json!("__INF__");
        m.insert("cam_from_robot".into(), v);
    });
    fx.error(&[&fx.frames_jsonl(), "line 4", "out of range"]);
}

#[test]
fn rotation_not_orthonormal() {
    // Off by 1e-5 (> 1e-6): refused, in cameras.json and as a per-frame override.
    let fx = Fixture::new();
    edit_camera(&fx.ds, "side", |m| {
        let mut r = side_cam_from_robot(&fx.ds);
        r[0][0] += 1e-5;
        m.insert("cam_from_robot".into(), json!(r));
    });
    let line = fx.error(&[&fx.cameras_json(), "`side`", "orthonormal"]);
    assert!(
        line.contains(&format!("line {}", camera_line(&fx.ds, "side"))),
        "{line}"
    );

    let fx = Fixture::new();
    let mut r = side_cam_from_robot(&fx.ds);
    r[1][2] -= 3e-6;
    edit_frame(&fx.ds, 3, |m| {
        m.insert("cam_from_robot".into(), json!(r));
    });
    fx.error(&[&fx.frames_jsonl(), "line 4", "ep1/000", "orthonormal"]);

    // A reflection is orthonormal but not a rotation.
    let fx = Fixture::new();
    let mut r = side_cam_from_robot(&fx.ds);
    for x in &mut r[0][..3] {
        *x = -*x;
    }
    edit_frame(&fx.ds, 3, |m| {
        m.insert("cam_from_robot".into(), json!(r));
    });
    fx.error(&[&fx.frames_jsonl(), "line 4", "ep1/000"]);

    // A bottom row other than [0, 0, 0, 1].
    let fx = Fixture::new();
    let mut r = side_cam_from_robot(&fx.ds);
    r[3][0] = 0.1;
    edit_frame(&fx.ds, 3, |m| {
        m.insert("cam_from_robot".into(), json!(r));
    });
    fx.error(&[&fx.frames_jsonl(), "line 4", "ep1/000", "bottom row"]);
}

#[test]
fn rotation_within_tolerance_is_accepted() {
    // Off by 5e-7 (< 1e-6): accepted, and the bank it makes verifies.
    let fx = Fixture::new();
    edit_camera(&fx.ds, "side", |m| {
        let mut r = side_cam_from_robot(&fx.ds);
        r[0][0] += 5e-7;
        m.insert("cam_from_robot".into(), json!(r));
    });
    fx.accepted(&[]);
}

fn front_quaternion(ds: &Path) -> Vec<f64> {
    serde_json::from_value(read_cameras(ds)["front"]["robot_from_cam"]["quaternion_xyzw"].clone())
        .unwrap()
}

#[test]
fn quaternion_norm_off_by_more_than_1e_3() {
    for scale in [1.0015, 0.998, 2.0, 0.0] {
        let fx = Fixture::new();
        let q: Vec<f64> = front_quaternion(&fx.ds).iter().map(|x| x * scale).collect();
        edit_camera(&fx.ds, "front", |m| {
            m["robot_from_cam"]["quaternion_xyzw"] = json!(q);
        });
        let line = fx.error(&[&fx.cameras_json(), "`front`", "norm"]);
        assert!(
            line.contains(&format!("line {}", camera_line(&fx.ds, "front"))),
            "{line}"
        );

        let fx = Fixture::new();
        let q: Vec<f64> = front_quaternion(&fx.ds).iter().map(|x| x * scale).collect();
        edit_frame(&fx.ds, 1, |m| {
            m.insert(
                "robot_from_cam".into(),
                json!({"translation": [1.1, 0.6, 0.9], "quaternion_xyzw": q}),
            );
        });
        fx.error(&[&fx.frames_jsonl(), "line 2", "ep0/001", "norm"]);
    }
    // Malformed quaternion forms.
    for pose in [
        json!({"translation": [1.1, 0.6, 0.9], "quaternion_xyzw": [0.0, 0.0, 1.0]}),
        json!({"translation": [1.1, 0.6], "quaternion_xyzw": [0.0, 0.0, 0.0, 1.0]}),
        json!({"quaternion_xyzw": [0.0, 0.0, 0.0, 1.0]}),
        json!({"translation": [1.1, 0.6, 0.9], "quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}),
        json!("identity"),
    ] {
        let fx = Fixture::new();
        edit_frame(&fx.ds, 1, |m| {
            m.insert("robot_from_cam".into(), pose.clone());
        });
        fx.error(&[&fx.frames_jsonl(), "line 2", "ep0/001", "robot_from_cam"]);
    }
}

#[test]
fn quaternion_norm_within_1e_3_is_normalised() {
    let tmp = tempfile::tempdir().unwrap();
    let reference = tmp.path().join("reference");
    generate_ok(&fixtures(), &reference, &["--quiet", "--views", "1"]);
    for scale in [1.0009, 0.9991] {
        let fx = Fixture::new();
        let q: Vec<f64> = front_quaternion(&fx.ds).iter().map(|x| x * scale).collect();
        edit_camera(&fx.ds, "front", |m| {
            m["robot_from_cam"]["quaternion_xyzw"] = json!(q);
        });
        fx.accepted(&["--views", "1"]);
        // The same rotation as the (unit) fixture quaternion.
        let got = Shard::of(&fx.bank, 0).f64s("cam_from_robot");
        let want = Shard::of(&reference, 0).f64s("cam_from_robot");
        for (a, b) in got.iter().zip(&want) {
            assert!((a - b).abs() < 1e-12, "scale {scale}: {a} vs {b}");
        }
    }
}

#[test]
fn both_pose_keys() {
    let fx = Fixture::new();
    let side = side_cam_from_robot(&fx.ds);
    edit_camera(&fx.ds, "front", |m| {
        m.insert("cam_from_robot".into(), json!(side));
    });
    let line = fx.error(&[&fx.cameras_json(), "`front`", "both"]);
    assert!(
        line.contains(&format!("line {}", camera_line(&fx.ds, "front"))),
        "{line}"
    );

    let fx = Fixture::new();
    let side = side_cam_from_robot(&fx.ds);
    edit_frame(&fx.ds, 2, |m| {
        m.insert("cam_from_robot".into(), json!(side));
        m.insert(
            "robot_from_cam".into(),
            json!({"translation": [0.0, 0.0, 0.0], "quaternion_xyzw": [0.0, 0.0, 0.0, 1.0]}),
        );
    });
    fx.error(&[&fx.frames_jsonl(), "line 3", "ep0/002", "both"]);
}

#[test]
fn neither_pose_key() {
    let fx = Fixture::new();
    edit_camera(&fx.ds, "front", |m| {
        m.remove("robot_from_cam");
    });
    let line = fx.error(&[&fx.cameras_json(), "`front`", "neither"]);
    assert!(
        line.contains(&format!("line {}", camera_line(&fx.ds, "front"))),
        "{line}"
    );
}

#[test]
fn a_per_frame_pose_overrides_the_camera() {
    // Not bad input: a frame's own cam_from_robot is stored for that frame only.
    let fx = Fixture::new();
    let pose = json!([
        [1.0, 0.0, 0.0, 0.1],
        [0.0, -1.0, 0.0, 0.2],
        [0.0, 0.0, -1.0, 1.5],
        [0.0, 0.0, 0.0, 1.0]
    ]);
    edit_frame(&fx.ds, 2, |m| {
        m.insert("cam_from_robot".into(), pose.clone());
    });
    fx.accepted(&[]);
    let c_r = Shard::of(&fx.bank, 0).f64s("cam_from_robot");
    let want: Vec<f64> = serde_json::from_value::<Vec<Vec<f64>>>(pose)
        .unwrap()
        .concat();
    assert_eq!(&c_r[32..48], want.as_slice());
    assert_ne!(&c_r[16..32], want.as_slice());
}

// ---- other cameras.json errors --------------------------------------------------------------

#[test]
fn malformed_camera_table() {
    let fx = Fixture::new();
    std::fs::write(
        fx.path("cameras.json"),
        "{\n  \"front\": {\n    \"width\": 96,\n",
    )
    .unwrap();
    fx.error(&[&fx.cameras_json(), "line"]);

    let fx = Fixture::new();
    std::fs::write(fx.path("cameras.json"), "[]\n").unwrap();
    fx.error(&[&fx.cameras_json()]);

    let fx = Fixture::new();
    std::fs::write(fx.path("cameras.json"), "{}\n").unwrap();
    fx.error(&[&fx.cameras_json(), "empty"]);

    for (key, value) in [
        ("width", json!(0)),
        ("height", json!(-72)),
        ("width", json!(96.5)),
        ("depth_scale", json!(0.0)),
        ("depth_scale", json!("mm")),
    ] {
        let fx = Fixture::new();
        edit_camera(&fx.ds, "side", |m| {
            m.insert(key.into(), value.clone());
        });
        let line = fx.error(&[&fx.cameras_json(), "`side`", key]);
        assert!(
            line.contains(&format!("line {}", camera_line(&fx.ds, "side"))),
            "{line}"
        );
    }
}

// ---- unknown keys -------------------------------------------------------------------------

#[test]
fn unknown_keys_only_with_strict_manifest() {
    let fx = Fixture::new();
    edit_frame(&fx.ds, 1, |m| {
        m.insert("camera_serial".into(), json!("D435i-0042"));
    });
    fx.accepted(&[]);
    let fx2 = Fixture::new();
    edit_frame(&fx2.ds, 1, |m| {
        m.insert("camera_serial".into(), json!("D435i-0042"));
    });
    fx2.rejected(
        &["--strict-manifest"],
        1,
        &[&fx2.frames_jsonl(), "line 2", "ep0/001", "camera_serial"],
    );

    let fx = Fixture::new();
    edit_camera(&fx.ds, "side", |m| {
        m.insert("serial".into(), json!("D435i-0042"));
    });
    fx.accepted(&[]);
    let fx2 = Fixture::new();
    edit_camera(&fx2.ds, "side", |m| {
        m.insert("serial".into(), json!("D435i-0042"));
    });
    let line = fx2.rejected(
        &["--strict-manifest"],
        1,
        &[&fx2.cameras_json(), "`side`", "serial"],
    );
    assert!(
        line.contains(&format!("line {}", camera_line(&fx2.ds, "side"))),
        "{line}"
    );

    // The fixtures themselves have no unknown keys.
    let fx = Fixture::new();
    fx.accepted(&["--strict-manifest"]);
}

// ---- pass-through fields ------------------------------------------------------------------

#[test]
fn actions_of_inconsistent_shape() {
    let actions = |fr: &Map<String, Value>| -> Vec<Vec<f64>> {
        serde_json::from_value(fr["actions"].clone()).unwrap()
    };
    // T differs on line 4.
    let fx = Fixture::new();
    edit_frame(&fx.ds, 3, |m| {
        let mut a = actions(m);
        a.pop();
        m.insert("actions".into(), json!(a));
    });
    fx.error(&[
        &fx.frames_jsonl(),
        "line 4",
        "ep1/000",
        "actions",
        "7x8",
        "8x8",
    ]);

    // D differs on line 2.
    let fx = Fixture::new();
    edit_frame(&fx.ds, 1, |m| {
        let a: Vec<Vec<f64>> = actions(m).into_iter().map(|r| r[..7].to_vec()).collect();
        m.insert("actions".into(), json!(a));
    });
    fx.error(&[&fx.frames_jsonl(), "line 2", "ep0/001", "actions", "8x7"]);

    // Ragged rows within a frame.
    let fx = Fixture::new();
    edit_frame(&fx.ds, 1, |m| {
        let mut a = actions(m);
        a[3].pop();
        m.insert("actions".into(), json!(a));
    });
    fx.error(&[&fx.frames_jsonl(), "line 2", "ep0/001", "actions"]);

    // Missing on one frame only.
    let fx = Fixture::new();
    edit_frame(&fx.ds, 5, |m| {
        m.remove("actions");
    });
    fx.error(&[&fx.frames_jsonl(), "line 6", "ep1/002", "actions"]);

    // Not numbers.
    let fx = Fixture::new();
    edit_frame(&fx.ds, 1, |m| {
        m["actions"][0][0] = json!("up");
    });
    fx.error(&[&fx.frames_jsonl(), "line 2", "ep0/001", "actions"]);
    let fx = Fixture::new();
    edit_frame(&fx.ds, 1, |m| {
        m.insert("actions".into(), json!([]));
    });
    fx.error(&[&fx.frames_jsonl(), "line 2", "ep0/001", "actions"]);
}

#[test]
fn state_of_inconsistent_length() {
    let fx = Fixture::new();
    edit_frame(&fx.ds, 2, |m| {
        m["state"].as_array_mut().unwrap().pop();
    });
    fx.error(&[&fx.frames_jsonl(), "line 3", "ep0/002", "state"]);
    let fx = Fixture::new();
    edit_frame(&fx.ds, 2, |m| {
        m.insert("state".into(), json!("open"));
    });
    fx.error(&[&fx.frames_jsonl(), "line 3", "ep0/002", "state"]);
    let fx = Fixture::new();
    edit_frame(&fx.ds, 2, |m| {
        m.insert("episode".into(), json!(3));
    });
    fx.error(&[&fx.frames_jsonl(), "line 3", "ep0/002", "episode"]);
    // Without actions and state anywhere the bank simply has no such tensors.
    let fx = Fixture::new();
    for i in 0..FIXTURE_FRAMES {
        edit_frame(&fx.ds, i, |m| {
            m.remove("actions");
            m.remove("state");
            m.remove("episode");
            m.remove("instruction");
        });
    }
    fx.accepted(&["--views", "1"]);
    let shard = Shard::of(&fx.bank, 0);
    for name in ["actions", "state"] {
        assert!(!shard.header.tensors.contains_key(name), "{name} written");
    }
    for key in ["episodes", "instructions"] {
        assert!(!shard.header.metadata.contains_key(key), "{key} written");
    }
}

// ---- the affected range -------------------------------------------------------------------

#[test]
fn an_error_in_a_later_shard_leaves_no_shard_of_that_range() {
    // With 2 frames a shard, frame 4 (ep1/001) is in shard 2. Shards before it may be written
    // (and are complete); shard 2 must not be.
    let fx = Fixture::new();
    let good = std::fs::read(fx.path("rgb/ep1_001.png")).unwrap();
    std::fs::write(fx.path("rgb/ep1_001.png"), b"not a png").unwrap();
    let run = generate(&fx.ds, &fx.bank, &["--frames-per-shard", "2", "--quiet"]);
    run.expect_code(1);
    let lines: Vec<&str> = run.stderr.lines().collect();
    assert_eq!(lines.len(), 1, "{lines:?}");
    assert!(lines[0].contains("ep1/001") && lines[0].contains(&s(fx.path("rgb/ep1_001.png"))));
    let names = shard_names(&fx.bank);
    assert!(
        !names.contains(&"shard-00002.safetensors".to_string()),
        "{names:?}"
    );
    for name in &names {
        Shard::open(&fx.bank.join(name)); // a complete, readable shard
    }
    assert!(!fx.bank.join("index.json").exists());
    assert_no_temp_files(&fx.bank);

    // Fixing the input and running again completes the bank, identical to a clean run.
    std::fs::write(fx.path("rgb/ep1_001.png"), good).unwrap();
    generate_ok(&fx.ds, &fx.bank, &["--frames-per-shard", "2", "--quiet"]);
    let clean = fx.ds.parent().unwrap().join("clean");
    generate_ok(&fx.ds, &clean, &["--frames-per-shard", "2", "--quiet"]);
    assert_same_bank(&clean, &fx.bank);

    // A missing file anywhere is found before any shard is written.
    let fx = Fixture::new();
    std::fs::remove_file(fx.path("depth/ep1_002.png")).unwrap();
    fx.rejected(&["--frames-per-shard", "2"], 1, &["ep1/002", "line 6"]);
}

#[test]
fn the_error_is_the_last_line_without_quiet() {
    let fx = Fixture::new();
    std::fs::write(fx.path("rgb/ep0_001.png"), b"not a png").unwrap();
    let run = generate(&fx.ds, &fx.bank, &[]);
    run.expect_code(1);
    let errors: Vec<&str> = run.stderr.lines().filter(|l| l.contains("error")).collect();
    assert_eq!(errors.len(), 1, "{}", run.stderr);
    assert_eq!(run.stderr.lines().last(), Some(errors[0]));
    assert!(errors[0].contains("ep0/001"));
}

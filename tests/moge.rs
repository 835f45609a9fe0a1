//! MoGe-2 geometry end to end, with the tiny ONNX models of fixtures/models (built by
//! scripts/onnx/make_test_models.py, whose docstrings give their exact formulas).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn model(name: &str) -> String {
    root()
        .join("fixtures/models")
        .join(name)
        .display()
        .to_string()
}

fn viewbank(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_viewbank"))
        .args(args)
        .current_dir(root())
        .env_remove("ORT_DYLIB_PATH")
        .output()
        .unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A dataset for plane.onnx: cameras of two sizes with fx = fy = 0.9·W, centred principal point;
/// RGB only (no depth). Frames use cameras a a b a.
fn plane_dataset(dir: &Path) {
    plane_dataset_of(dir, &["a", "a", "b", "a"]);
}

/// [`plane_dataset`] with frame i on camera `frame_cams[i]` (`a`: 64×48, `b`: 40×30).
fn plane_dataset_of(dir: &Path, frame_cams: &[&str]) {
    let sizes = [("a", 64u32, 48u32), ("b", 40, 30)];
    let mut cams = serde_json::Map::new();
    for (name, w, h) in sizes {
        let fx = 0.9 * f64::from(w);
        cams.insert(
            name.into(),
            serde_json::json!({
                "width": w, "height": h,
                "K": [[fx, 0.0, (f64::from(w) - 1.0) / 2.0], [0.0, fx, (f64::from(h) - 1.0) / 2.0], [0.0, 0.0, 1.0]],
                "cam_from_robot": {"translation": [0.0, 0.0, 0.0], "quaternion_xyzw": [0.0, 0.0, 0.0, 1.0]}
            }),
        );
    }
    std::fs::write(
        dir.join("cameras.json"),
        serde_json::to_string_pretty(&cams).unwrap(),
    )
    .unwrap();
    let mut lines = String::new();
    // With a a b a, a batch of 4 holds two sizes and must be split.
    for (i, cam) in frame_cams.iter().enumerate() {
        let (_, w, h) = sizes.iter().find(|s| s.0 == *cam).unwrap();
        let img = image::RgbImage::from_fn(*w, *h, |x, y| {
            image::Rgb([(x * 3) as u8, (y * 5) as u8, (i * 40) as u8])
        });
        img.save(dir.join(format!("f{i}.png"))).unwrap();
        lines.push_str(&format!(
            "{{\"id\": \"f{i}\", \"image\": \"f{i}.png\", \"camera\": \"{cam}\"}}\n"
        ));
    }
    std::fs::write(dir.join("frames.jsonl"), lines).unwrap();
}

/// Ground truth of plane.onnx: the plane 0.1X + 0.3Y + Z = 2 seen with the K above; the
/// 1-pixel border has mask 0.25 (invalid).
fn plane_truth(w: usize, h: usize) -> Vec<f64> {
    let fx = 0.9 * w as f64;
    let (cx, cy) = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
    let mut t = Vec::new();
    for r in 0..h {
        for c in 0..w {
            let border = r == 0 || c == 0 || r == h - 1 || c == w - 1;
            let (xh, yh) = ((c as f64 - cx) / fx, (r as f64 - cy) / fx);
            t.push(if border {
                0.0
            } else {
                2.0 / (1.0 + 0.3 * yh + 0.1 * xh)
            });
        }
    }
    t
}

#[test]
fn plane_model_recovers_metric_depth_across_sizes_in_one_batch() {
    let ds = tempfile::tempdir().unwrap();
    let out = tempfile::tempdir().unwrap();
    plane_dataset(ds.path());
    let o = viewbank(&[
        "geometry",
        ds.path().to_str().unwrap(),
        "--model",
        &model("plane.onnx"),
        "--out",
        out.path().to_str().unwrap(),
        "--batch",
        "4",
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let stats: Vec<serde_json::Value> = std::fs::read_to_string(out.path().join("geometry.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(stats.len(), 4);
    for s in &stats {
        let (w, h) = (
            s["width"].as_u64().unwrap() as usize,
            s["height"].as_u64().unwrap() as usize,
        );
        let bytes = std::fs::read(out.path().join(s["depth"].as_str().unwrap())).unwrap();
        let depth = viewbank::npy::read_f32_2d(&bytes).unwrap();
        assert_eq!((depth.cols, depth.rows), (w, h));
        let truth = plane_truth(w, h);
        for (d, t) in depth.data.iter().zip(&truth) {
            if *t == 0.0 {
                assert_eq!(*d, 0.0);
            } else {
                assert!(
                    (f64::from(*d) - t).abs() / t <= 1e-4,
                    "{} vs {t} in {}",
                    d,
                    s["id"]
                );
            }
        }
        assert!(out.path().join(s["mask"].as_str().unwrap()).is_file());
        assert!(out.path().join(s["preview"].as_str().unwrap()).is_file());
    }
    assert_eq!(stats[2]["width"], 40, "the third frame has the other size");
}

/// One-frame copy of the fixtures (frame ep0/000), for the model baked from its depth.
fn one_frame_dataset(dir: &Path) {
    let src = root().join("fixtures/tabletop");
    copy_dir(&src, dir);
    let first = std::fs::read_to_string(src.join("frames.jsonl"))
        .unwrap()
        .lines()
        .next()
        .unwrap()
        .to_string();
    std::fs::write(dir.join("frames.jsonl"), first + "\n").unwrap();
}

fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        let to = dst.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &to);
        } else {
            std::fs::copy(e.path(), to).unwrap();
        }
    }
}

#[test]
fn bank_from_baked_model_matches_bank_from_true_depth() {
    let ds = tempfile::tempdir().unwrap();
    one_frame_dataset(ds.path());
    let (bm, bd) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let d = ds.path().to_str().unwrap();
    let o = viewbank(&[
        "generate",
        d,
        "--out",
        bm.path().to_str().unwrap(),
        "--model",
        &model("baked_tabletop_ep0_000.onnx"),
        "-q",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = viewbank(&["generate", d, "--out", bd.path().to_str().unwrap(), "-q"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = viewbank(&["verify", bm.path().to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let read = |p: &Path| std::fs::read(p.join("shard-00000.safetensors")).unwrap();
    let (a, b) = (read(bm.path()), read(bd.path()));
    let (ta, tb) = (
        safetensors::SafeTensors::deserialize(&a).unwrap(),
        safetensors::SafeTensors::deserialize(&b).unwrap(),
    );
    let mut names = ta.names();
    names.sort();
    assert_eq!(
        names.len(),
        12,
        "the 11 tensors of issue 2 and action_valid"
    );
    for name in names {
        let (x, y) = (ta.tensor(name).unwrap(), tb.tensor(name).unwrap());
        assert_eq!(x.shape(), y.shape(), "{name}");
        let differing = x
            .data()
            .iter()
            .zip(y.data())
            .filter(|(p, q)| p != q)
            .count();
        // Views are splatted from depth that agrees to float rounding: allow 0.1 % of bytes.
        assert!(
            differing * 1000 <= x.data().len(),
            "{name}: {differing} of {} bytes differ",
            x.data().len()
        );
    }
    let ia: serde_json::Value =
        serde_json::from_slice(&std::fs::read(bm.path().join("index.json")).unwrap()).unwrap();
    assert_eq!(ia["config"]["geometry"]["source"], "moge");
    assert_eq!(ia["config"]["geometry"]["num_tokens"], 3600);
}

fn generate_with_model(name: &str, extra: &[&str]) -> Output {
    let ds = tempfile::tempdir().unwrap();
    one_frame_dataset(ds.path());
    let out = tempfile::tempdir().unwrap();
    let m = model(name);
    let mut args = vec![
        "generate",
        ds.path().to_str().unwrap(),
        "--out",
        out.path().to_str().unwrap(),
        "--model",
        &m,
        "-q",
    ];
    args.extend_from_slice(extra);
    let o = viewbank(&args);
    assert!(
        std::fs::read_dir(out.path()).unwrap().next().is_none(),
        "nothing may be written on a model error"
    );
    o
}

#[test]
fn model_without_metric_scale_is_refused_as_not_metric() {
    let o = generate_with_model("no_metric_scale.onnx", &[]);
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(
        e.contains("metric_scale")
            && e.contains("not metric")
            && e.contains("no_metric_scale.onnx"),
        "{e}"
    );
}

#[test]
fn model_missing_an_output_is_refused() {
    let o = generate_with_model("missing_mask.onnx", &[]);
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(
        e.contains("lacks output `mask`") && e.contains("missing_mask.onnx"),
        "{e}"
    );
}

#[test]
fn non_moge_model_is_refused() {
    let o = generate_with_model("not_moge.onnx", &[]);
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(
        e.contains("not a MoGe model") && e.contains("logits"),
        "{e}"
    );
}

#[test]
fn cuda_on_a_cpu_only_runtime_is_an_error_not_a_fallback() {
    let o = generate_with_model("plane.onnx", &["--device", "cuda:0"]);
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(
        e.contains("no CUDA execution provider") && e.contains("onnxruntime-gpu"),
        "{e}"
    );
}

#[test]
fn missing_library_lists_places_tried_and_the_install_command() {
    let o = generate_with_model(
        "plane.onnx",
        &["--ort-lib", "/nonexistent/libonnxruntime.so.1.31.1"],
    );
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(
        e.contains("places tried")
            && e.contains("/nonexistent/libonnxruntime.so.1.31.1")
            && e.contains("scripts/setup-venv.sh"),
        "{e}"
    );
    // A bad ORT_DYLIB_PATH is an error too, never a panic.
    let o = Command::new(env!("CARGO_BIN_EXE_viewbank"))
        .args(["doctor"])
        .env("ORT_DYLIB_PATH", "/nonexistent/lib.so")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(
        e.contains("ORT_DYLIB_PATH") && !e.contains("panicked"),
        "{e}"
    );
    // A file that is not ONNX Runtime at all.
    let o = viewbank(&["doctor", "--ort-lib", &model("plane.onnx")]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("not a usable ONNX Runtime"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn doctor_reports_library_version_and_providers() {
    let o = viewbank(&["doctor", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["version"], "1.31.1");
    assert!(
        v["library"]
            .as_str()
            .unwrap()
            .ends_with("libonnxruntime.so.1.31.1")
    );
    let providers = v["providers"].as_array().unwrap();
    assert!(
        providers
            .iter()
            .any(|p| p[0] == "CPUExecutionProvider" && p[1] == true)
    );
    // .ci/run installs Debian's ffmpeg: doctor finds it, and says so when it is missing.
    assert!(
        v["ffmpeg"].as_str().unwrap().starts_with("ffmpeg version"),
        "{v}"
    );
    let o = Command::new(env!("CARGO_BIN_EXE_viewbank"))
        .args(["doctor", "--json"])
        .env("VIEWBANK_FFMPEG", "/nonexistent/ffmpeg")
        .output()
        .unwrap();
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(v["ffmpeg"].is_null(), "{v}");
    let o = viewbank(&["doctor"]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("version              1.31.1") && text.contains("CPUExecutionProvider"),
        "{text}"
    );
}

#[test]
fn geometry_flag_conflicts_are_usage_errors() {
    let ds = root().join("fixtures/tabletop");
    let out = tempfile::tempdir().unwrap();
    let (d, o_) = (ds.to_str().unwrap(), out.path().to_str().unwrap());
    let o = viewbank(&["generate", d, "--out", o_, "--geometry", "moge"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let m = model("plane.onnx");
    let o = viewbank(&[
        "generate",
        d,
        "--out",
        o_,
        "--geometry",
        "depth",
        "--model",
        &m,
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let o = viewbank(&[
        "generate",
        d,
        "--out",
        o_,
        "--model",
        &m,
        "--resolution-level",
        "10",
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
}

#[test]
fn frame_without_depth_or_model_is_an_error() {
    let ds = tempfile::tempdir().unwrap();
    plane_dataset(ds.path());
    let out = tempfile::tempdir().unwrap();
    let o = viewbank(&[
        "generate",
        ds.path().to_str().unwrap(),
        "--out",
        out.path().to_str().unwrap(),
        "--resize",
        "32x24",
    ]);
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(
        e.contains("frame f0") && e.contains("no `depth`") && e.contains("--model"),
        "{e}"
    );
    assert_eq!(e.trim().lines().count(), 1, "{e}");
}

#[test]
fn plane_model_bank_with_resize_verifies() {
    let ds = tempfile::tempdir().unwrap();
    plane_dataset(ds.path());
    let out = tempfile::tempdir().unwrap();
    let o = viewbank(&[
        "generate",
        ds.path().to_str().unwrap(),
        "--out",
        out.path().to_str().unwrap(),
        "--model",
        &model("plane.onnx"),
        "--resize",
        "32x24",
        "--batch",
        "3",
        "--edge-rtol",
        "0.05",
        "-q",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = viewbank(&["verify", out.path().to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
}

// ---- issue #15: the model sees the full-resolution frame; fixed-shape and FP16 exports load ----

/// Runs `geometry` on `ds` with `model` and `extra` flags; returns geometry.jsonl's records.
fn run_geometry(ds: &Path, out: &Path, model_name: &str, extra: &[&str]) -> Vec<serde_json::Value> {
    let m = model(model_name);
    let mut args = vec![
        "geometry",
        ds.to_str().unwrap(),
        "--model",
        &m,
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ];
    args.extend_from_slice(extra);
    let o = viewbank(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    std::fs::read_to_string(out.join("geometry.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// Checks every frame's depth against the plane at the size the record states, to `rtol`.
fn assert_plane_depth(out: &Path, stats: &[serde_json::Value], rtol: f64) {
    for s in stats {
        let (w, h) = (
            s["width"].as_u64().unwrap() as usize,
            s["height"].as_u64().unwrap() as usize,
        );
        let bytes = std::fs::read(out.join(s["depth"].as_str().unwrap())).unwrap();
        let depth = viewbank::npy::read_f32_2d(&bytes).unwrap();
        assert_eq!((depth.cols, depth.rows), (w, h));
        for (d, t) in depth.data.iter().zip(plane_truth(w, h)) {
            if t == 0.0 {
                assert_eq!(*d, 0.0, "border of {}", s["id"]);
            } else {
                assert!(
                    (f64::from(*d) - t).abs() / t <= rtol,
                    "{d} vs {t} in {}",
                    s["id"]
                );
            }
        }
    }
}

fn sizes(stats: &[serde_json::Value]) -> Vec<(u64, u64)> {
    stats
        .iter()
        .map(|s| (s["width"].as_u64().unwrap(), s["height"].as_u64().unwrap()))
        .collect()
}

/// `generate DATASET --out OUT FLAGS -q`, asserting success and that the bank verifies.
fn generate_ok(ds: &Path, out: &Path, flags: &[&str]) {
    let mut args = vec![
        "generate",
        ds.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "-q",
    ];
    args.extend_from_slice(flags);
    let o = viewbank(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = viewbank(&["verify", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
}

/// The bank config's geometry record.
fn geometry_config(bank: &Path) -> serde_json::Value {
    let index: serde_json::Value =
        serde_json::from_slice(&std::fs::read(bank.join("index.json")).unwrap()).unwrap();
    index["config"]["geometry"].clone()
}

/// Fractions of mask pixels and of view pixels (all three channels) that agree between the
/// first shards of two banks with the same views.
fn agreement(a: &Path, b: &Path) -> (f64, f64) {
    let read = |p: &Path| std::fs::read(p.join("shard-00000.safetensors")).unwrap();
    let (a, b) = (read(a), read(b));
    let (ta, tb) = (
        safetensors::SafeTensors::deserialize(&a).unwrap(),
        safetensors::SafeTensors::deserialize(&b).unwrap(),
    );
    let (ma, mb) = (ta.tensor("masks").unwrap(), tb.tensor("masks").unwrap());
    let (va, vb) = (ta.tensor("views").unwrap(), tb.tensor("views").unwrap());
    assert_eq!(ma.shape(), mb.shape());
    assert_eq!(va.shape(), vb.shape());
    let masks = ma
        .data()
        .iter()
        .zip(mb.data())
        .filter(|(p, q)| p == q)
        .count() as f64
        / ma.data().len() as f64;
    let pixels = va.data().len() / 3;
    let colours = va
        .data()
        .chunks_exact(3)
        .zip(vb.data().chunks_exact(3))
        .filter(|(p, q)| p == q)
        .count() as f64
        / pixels as f64;
    (masks, colours)
}

/// The baked model's geometry exists only at the source size (96×72; any other input fails in
/// ONNX Runtime), so a `--resize` bank can only be made if the model sees the source frame; it
/// must then match the bank made from the true depth.
#[test]
fn issue15_resize_bank_is_made_from_source_resolution_geometry() {
    let ds = tempfile::tempdir().unwrap();
    one_frame_dataset(ds.path());
    // float16 points are off by up to ~2.5e-4 relative (0.25 mm at 1 m): a few hundredths of a
    // pixel in the views, enough to change which point lands nearest at some pixel borders
    // (measured: masks 1.0, colours 0.974), so its colour bound is looser.
    for (name, min_colours) in [
        ("baked_tabletop_ep0_000.onnx", 0.995),
        ("baked_tabletop_ep0_000_fp16.onnx", 0.95),
    ] {
        let (bm, bd) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let m = model(name);
        generate_ok(
            ds.path(),
            bm.path(),
            &["--model", &m, "--resize", "48x36", "--min-coverage", "0"],
        );
        generate_ok(
            ds.path(),
            bd.path(),
            &["--resize", "48x36", "--min-coverage", "0"],
        );
        let (masks, colours) = agreement(bm.path(), bd.path());
        assert!(
            masks >= 0.995 && colours >= min_colours,
            "{name}: mask agreement {masks}, colour agreement {colours}"
        );
        assert_eq!(geometry_config(bm.path())["inference_size"], "source");
        assert!(geometry_config(bd.path()).get("inference_size").is_none());
    }
    // And the model runs at the source size in `geometry` too, whatever the bank's size.
    let out = tempfile::tempdir().unwrap();
    let stats = run_geometry(ds.path(), out.path(), "baked_tabletop_ep0_000.onnx", &[]);
    assert_eq!(sizes(&stats), [(96, 72)]);
}

#[test]
fn issue15_model_max_side_bounds_the_inference_size_with_k_scaled() {
    let ds = tempfile::tempdir().unwrap();
    plane_dataset(ds.path());
    let out = tempfile::tempdir().unwrap();
    let stats = run_geometry(
        ds.path(),
        out.path(),
        "plane.onnx",
        &["--model-max-side", "32", "--batch", "4"],
    );
    // 64×48 → 32×24; 40×30 → 32×24 as well (one batch of four).
    assert_eq!(sizes(&stats), [(32, 24); 4]);
    assert_plane_depth(out.path(), &stats, 1e-4);
    // A max side above the frame never enlarges it.
    let out = tempfile::tempdir().unwrap();
    let stats = run_geometry(
        ds.path(),
        out.path(),
        "plane.onnx",
        &["--model-max-side", "50"],
    );
    assert_eq!(sizes(&stats), [(50, 38), (50, 38), (40, 30), (50, 38)]);
}

#[test]
fn issue15_fixed_shape_export_without_num_tokens_runs_at_its_size() {
    let ds = tempfile::tempdir().unwrap();
    plane_dataset(ds.path());
    let out = tempfile::tempdir().unwrap();
    // --batch 4 on a batch-1 export: frames run one at a time.
    let stats = run_geometry(
        ds.path(),
        out.path(),
        "plane_fixed_48x36.onnx",
        &["--batch", "4"],
    );
    assert_eq!(sizes(&stats), [(48, 36); 4], "64×48 and 40×30 frames alike");
    assert_plane_depth(out.path(), &stats, 1e-4);

    // generate: the same bank as the dynamic export run at the same size (64×48 frames with
    // --model-max-side 48), except for the config.
    let ds = tempfile::tempdir().unwrap();
    plane_dataset_of(ds.path(), &["a", "a", "a"]);
    let (bf, bp) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (mf, mp) = (model("plane_fixed_48x36.onnx"), model("plane.onnx"));
    // 48×36 points cannot cover 64×48 views to the default 0.6: keep every view.
    let keep = ["--min-coverage", "0"];
    generate_ok(
        ds.path(),
        bf.path(),
        &[&["--model", &mf, "--batch", "2"][..], &keep].concat(),
    );
    generate_ok(
        ds.path(),
        bp.path(),
        &[&["--model", &mp, "--model-max-side", "48"][..], &keep].concat(),
    );
    assert_eq!(agreement(bf.path(), bp.path()), (1.0, 1.0));
    let (gf, gp) = (geometry_config(bf.path()), geometry_config(bp.path()));
    assert_eq!(gf["inference_size"], "48x36");
    assert_eq!(gf["num_tokens"], serde_json::Value::Null);
    assert_eq!(gp["inference_size"], "max_side=48");
    assert_eq!(gp["num_tokens"], 3600);

    // A max side cannot apply to a fixed export: a usage error before any work.
    let o = generate_with_model("plane_fixed_48x36.onnx", &["--model-max-side", "32"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("fixed at 48x36"), "{}", stderr(&o));
}

#[test]
fn issue15_fp16_export_is_converted_at_the_boundary() {
    let ds = tempfile::tempdir().unwrap();
    plane_dataset(ds.path());
    let out = tempfile::tempdir().unwrap();
    let stats = run_geometry(ds.path(), out.path(), "plane_fp16.onnx", &["--batch", "4"]);
    assert_eq!(sizes(&stats), [(64, 48), (64, 48), (40, 30), (64, 48)]);
    // float16 points (about 5e-4 relative) through the shift solve: 2e-3 on depth.
    assert_plane_depth(out.path(), &stats, 2e-3);
    let bank = tempfile::tempdir().unwrap();
    let m = model("plane_fp16.onnx");
    generate_ok(
        ds.path(),
        bank.path(),
        &["--model", &m, "--resize", "32x24", "--batch", "3"],
    );
}

#[test]
fn issue15_doctor_says_how_each_export_is_run() {
    let report = |name: &str| {
        let o = viewbank(&["doctor", "--model", &model(name), "--json"]);
        assert!(o.status.success(), "{}", stderr(&o));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(v["version"], "1.31.1", "the runtime report is still there");
        v["model"].clone()
    };
    let m = report("plane.onnx");
    assert_eq!(m["precision"], "fp32");
    assert_eq!(m["input_size"], "dynamic");
    assert_eq!(m["batch"], "dynamic");
    assert_eq!(m["num_tokens"], "input");
    let m = report("plane_fixed_48x36.onnx");
    assert_eq!(m["input_size"], "48x36 (fixed by the export)");
    assert_eq!(m["batch"], "1 (fixed by the export)");
    assert_eq!(m["num_tokens"], "fixed by the export");
    assert_eq!(report("plane_fp16.onnx")["precision"], "fp16");
    let o = viewbank(&["doctor", "--model", &model("plane_fixed_48x36.onnx")]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("num_tokens         fixed by the export")
            && text.contains("48x36 (fixed by the export): frames are resized to it"),
        "{text}"
    );
    let o = viewbank(&["doctor", "--model", &model("not_moge.onnx")]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("not a MoGe model"), "{}", stderr(&o));
}

/// ONNX Runtime logs a failing run itself (`[E:onnxruntime:...]`, coloured); that line must not
/// reach stderr unless asked for, so that stderr holds one line per problem.
#[test]
fn issue15_failing_model_run_prints_one_line_without_onnxruntime_log() {
    let ds = tempfile::tempdir().unwrap();
    one_frame_dataset(ds.path());
    let run = |extra: &[&str]| {
        let out = tempfile::tempdir().unwrap();
        let m = model("baked_tabletop_ep0_000.onnx");
        // 48×36 frames: the model baked at 96×72 fails inside ONNX Runtime.
        let mut args = vec![
            "geometry",
            ds.path().to_str().unwrap(),
            "--model",
            &m,
            "--out",
            out.path().to_str().unwrap(),
            "--resize",
            "48x36",
            "--quiet",
        ];
        args.extend_from_slice(extra);
        let o = viewbank(&args);
        assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
        stderr(&o)
    };
    let e = run(&[]);
    assert!(
        !e.contains("[E:onnxruntime") && !e.contains("onnxruntime error"),
        "{e}"
    );
    assert_eq!(e.trim().lines().count(), 1, "{e}");
    assert!(
        e.starts_with("viewbank: error:")
            && e.contains("frame ep0/000")
            && e.contains("inference failed"),
        "{e}"
    );
    let e = run(&["--verbose"]);
    assert!(!e.contains("[E:onnxruntime"), "{e}");
    assert!(
        e.lines()
            .any(|l| l.starts_with("viewbank: onnxruntime error: ")),
        "--verbose shows the runtime's own line: {e}"
    );
}

/// Issue #23 item 11: a 10 KB frame id (which `generate` accepts) gets file names that fit the
/// 255-byte limit — its first characters, `~` and a hash — instead of "File name too long"
/// after other frames were written.
#[test]
fn issue23_geometry_names_fit_for_a_10_kb_frame_id() {
    let ds = tempfile::tempdir().unwrap();
    let out = tempfile::tempdir().unwrap();
    plane_dataset_of(ds.path(), &["a", "a"]);
    let long = format!("ep0/{}", "x".repeat(10_000));
    let frames = std::fs::read_to_string(ds.path().join("frames.jsonl"))
        .unwrap()
        .replacen("\"f1\"", &format!("\"{long}\""), 1);
    std::fs::write(ds.path().join("frames.jsonl"), frames).unwrap();
    let stats = run_geometry(ds.path(), out.path(), "plane.onnx", &[]);
    assert_eq!(stats.len(), 2);
    assert_eq!(
        stats[0]["depth"], "00000-f0.depth.npy",
        "short ids keep their name"
    );
    assert_eq!(stats[1]["id"], long.as_str());
    for s in &stats {
        for key in ["depth", "mask", "preview"] {
            let name = s[key].as_str().unwrap();
            assert!(name.len() <= 255, "{key}: {} bytes", name.len());
            assert!(out.path().join(name).is_file(), "{name}");
        }
    }
    let name = stats[1]["depth"].as_str().unwrap();
    assert!(
        name.starts_with(&format!("00001-ep0_{}~", "x".repeat(43))) && name.len() < 100,
        "{name}"
    );
}

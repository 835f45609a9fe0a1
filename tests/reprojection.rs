//! The stored views are the splatting of docs/FORMAT.md ("Conventions"): every view of a bank of the fixtures is
//! re-rendered here from the input files alone (depth PNG × the camera's `depth_scale`, or `.npy`
//! metres; the frame's K; the stored `cam_k_from_cam` and `intrinsics`), by an independent f64
//! implementation of the rule — unproject `p = d · K⁻¹ · [col, row, 1]ᵀ`, map by ΔT, project,
//! pixel `(floor(u + 0.5), floor(v + 0.5))`, smallest z wins, untouched pixels black and invalid —
//! and compared with the bank. The tool computes in f32, so a few pixels whose projection falls
//! within rounding of a pixel border may differ; anything systematic (a half-pixel shift, a wrong
//! depth scale or K) changes most pixels.
//!
//! Also: a float64 `.npy` depth gives the same bank as the float32 one.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use serde_json::Value;
use std::path::Path;

/// Fraction of a view's pixels allowed to differ from the reference.
const MAX_MISMATCH: f64 = 0.002;

fn numbers(v: &Value) -> Vec<f64> {
    match v {
        Value::Array(a) => a.iter().flat_map(numbers).collect(),
        other => vec![other.as_f64().unwrap()],
    }
}

/// Metric depth of a frame from its file, row-major (0 = missing).
fn depth_m(ds: &Path, frame: &serde_json::Map<String, Value>, depth_scale: f64) -> Vec<f64> {
    let path = ds.join(frame["depth"].as_str().unwrap());
    if path.extension().is_some_and(|e| e == "npy") {
        let a = viewbank::npy::read_f32_2d(&std::fs::read(&path).unwrap()).unwrap();
        a.data.iter().map(|&d| f64::from(d)).collect()
    } else {
        read_depth_png(&path)
            .as_raw()
            .iter()
            .map(|&d| f64::from(d) * depth_scale)
            .collect()
    }
}

/// Renders (rgb, mask) of the source frame into the camera `delta` (row-major cam_k_from_cam)
/// with output intrinsics `k_out` (row-major 3×3) at `w_out×h_out`.
#[allow(clippy::too_many_arguments)]
fn reference_view(
    depth: &[f64],
    rgb: &[u8],
    k: &[f64],
    (w, h): (usize, usize),
    delta: &[f64],
    k_out: &[f64],
    (w_out, h_out): (usize, usize),
) -> (Vec<u8>, Vec<u8>) {
    let (fx, s, cx, fy, cy) = (k[0], k[1], k[2], k[4], k[5]);
    let mut zbuf = vec![f64::INFINITY; w_out * h_out];
    let mut out = vec![0u8; 3 * w_out * h_out];
    let mut mask = vec![0u8; w_out * h_out];
    for row in 0..h {
        for col in 0..w {
            let d = depth[row * w + col];
            if !(d.is_finite() && d > 0.0) {
                continue;
            }
            let y = (row as f64 - cy) / fy;
            let x = (col as f64 - cx - s * y) / fx;
            let p = [x * d, y * d, d];
            let q: Vec<f64> = (0..3)
                .map(|i| (0..3).map(|j| delta[4 * i + j] * p[j]).sum::<f64>() + delta[4 * i + 3])
                .collect();
            if q[2] <= 0.0 {
                continue;
            }
            let u = (k_out[0] * q[0] + k_out[1] * q[1]) / q[2] + k_out[2];
            let v = k_out[4] * q[1] / q[2] + k_out[5];
            let (pc, pr) = ((u + 0.5).floor(), (v + 0.5).floor());
            if pc < 0.0 || pr < 0.0 || pc >= w_out as f64 || pr >= h_out as f64 {
                continue;
            }
            let pix = pr as usize * w_out + pc as usize;
            if q[2] < zbuf[pix] {
                zbuf[pix] = q[2];
                let src = 3 * (row * w + col);
                out[3 * pix..3 * pix + 3].copy_from_slice(&rgb[src..src + 3]);
                mask[pix] = 1;
            }
        }
    }
    (out, mask)
}

/// Re-renders every view of `bank` (made from `ds`) and compares.
fn check_bank(ds: &Path, bank: &Path) {
    let frames = read_manifest(ds);
    let cameras = read_cameras(ds);
    let index = read_index(bank);
    let (w_out, h_out) = (
        index["width"].as_u64().unwrap() as usize,
        index["height"].as_u64().unwrap() as usize,
    );
    let views_per_frame = index["views"].as_u64().unwrap() as usize;
    let n_out = w_out * h_out;
    let mut worst = 0.0f64;
    for s in 0..index["shards"].as_array().unwrap().len() {
        let shard = Shard::of(bank, s);
        let deltas = shard.f64s("cam_k_from_cam");
        let intr = shard.f64s("intrinsics");
        for (i, &fi) in shard.i64s("frame_index").iter().enumerate() {
            let frame = &frames[fi as usize];
            let cam = &cameras[frame["camera"].as_str().unwrap()];
            let (w, h) = (
                cam["width"].as_u64().unwrap() as usize,
                cam["height"].as_u64().unwrap() as usize,
            );
            let k = numbers(frame.get("K").unwrap_or(&cam["K"]));
            let scale = cam
                .get("depth_scale")
                .map_or(0.001, |v| v.as_f64().unwrap());
            let depth = depth_m(ds, frame, scale);
            let rgb = image::open(ds.join(frame["image"].as_str().unwrap()))
                .unwrap()
                .into_rgb8()
                .into_raw();
            let views = shard.frame_raw("views", i);
            let masks = shard.frame_raw("masks", i);
            for v in 0..views_per_frame {
                let j = i * views_per_frame + v;
                let (ref_rgb, ref_mask) = reference_view(
                    &depth,
                    &rgb,
                    &k,
                    (w, h),
                    &deltas[16 * j..16 * j + 16],
                    &intr[9 * i..9 * i + 9],
                    (w_out, h_out),
                );
                let got_rgb = &views[3 * n_out * v..3 * n_out * (v + 1)];
                let got_mask = &masks[n_out * v..n_out * (v + 1)];
                let mismatched = (0..n_out)
                    .filter(|&p| {
                        got_mask[p] != ref_mask[p]
                            || got_rgb[3 * p..3 * p + 3] != ref_rgb[3 * p..3 * p + 3]
                    })
                    .count();
                let frac = mismatched as f64 / n_out as f64;
                worst = worst.max(frac);
                assert!(
                    frac <= MAX_MISMATCH,
                    "{} view {v}: {mismatched} of {n_out} pixels differ from the reference render",
                    frame["id"]
                );
            }
        }
    }
    eprintln!("worst mismatch {:.4}%", 100.0 * worst);
}

#[test]
fn views_match_an_independent_render() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    generate_ok(
        &fixtures(),
        &bank,
        &["-q", "--views", "4", "--render", "points"],
    );
    check_bank(&fixtures(), &bank);
}

#[test]
fn resized_views_match_an_independent_render() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    generate_ok(
        &fixtures(),
        &bank,
        &[
            "-q",
            "--render",
            "points",
            "--views",
            "3",
            "--resize",
            "64x40",
            "--min-coverage",
            "0.3",
        ],
    );
    check_bank(&fixtures(), &bank);
}

#[test]
fn large_perturbations_match_an_independent_render() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = tmp.path().join("bank");
    generate_ok(
        &fixtures(),
        &bank,
        &[
            "-q",
            "--render",
            "points",
            "--views",
            "3",
            "--min-translation",
            "0.2",
            "--max-translation",
            "0.4",
            "--min-rotation",
            "15",
            "--max-rotation",
            "25",
            "--min-coverage",
            "0.05",
            "--seed",
            "9",
        ],
    );
    check_bank(&fixtures(), &bank);
}

/// `.npy` bytes of a C-order float64 2-D array (format 1.0).
fn npy_f64(rows: usize, cols: usize, data: &[f64]) -> Vec<u8> {
    let mut header =
        format!("{{'descr': '<f8', 'fortran_order': False, 'shape': ({rows}, {cols}), }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for x in data {
        out.extend_from_slice(&x.to_le_bytes());
    }
    out
}

#[test]
fn float64_npy_depth_equals_float32() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_fixtures(tmp.path());
    let path = ds.join("depth/ep1_000.npy");
    let a = viewbank::npy::read_f32_2d(&std::fs::read(&path).unwrap()).unwrap();
    let wide: Vec<f64> = a.data.iter().map(|&d| f64::from(d)).collect();
    std::fs::write(&path, npy_f64(a.rows, a.cols, &wide)).unwrap();
    // Same manifest and cameras bytes, so the same config: the banks must hold the same data
    // (only the input digest differs: the depth file's bytes are not the same).
    let (b32, b64) = (tmp.path().join("f32"), tmp.path().join("f64"));
    generate_ok(&fixtures(), &b32, &["-q", "--render", "points"]);
    generate_ok(&ds, &b64, &["-q", "--render", "points"]);
    assert_same_bank_data(&b32, &b64);
}

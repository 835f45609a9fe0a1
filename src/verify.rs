//! `verify`: re-checks every invariant of the bank format.
//!
//! For each shard listed in `index.json`: size and sha256; the file parses as safetensors (with
//! the `safetensors` crate, independently of our own reader); format and config match the index;
//! the tensor set, dtypes and shapes are exactly the schema's; frame indices are increasing and
//! inside the shard's range; every `cam_k_from_cam` is rigid, and every `cam_from_robot` rigid
//! within the tolerance the input was accepted at ([`ROTATION_TOL`]); every ΔT is within the
//! config's translation and rotation bounds; `cam_k_from_robot = cam_k_from_cam ·
//! cam_from_robot`; coverage equals the mask mean and reaches the minimum; masks are 0/1 and
//! invalid pixels are black. Then the index's totals and coverage summary are recomputed.

use crate::bank::index::{coverage_summary, file_sha256};
use crate::bank::shard::{read_f32s, read_f64s, read_i64s};
use crate::bank::{BankIndex, read_shard_header};
use crate::error::{Error, Result};
use crate::schema::{self, ShardDims, meta, tensor};
use crate::splat::coverage;
use crate::transform::{
    ROTATION_TOL, orthonormality_error, rotation_angle_deg, rotation_of, translation_of,
};
use nalgebra::Matrix4;
use serde::Serialize;
use std::path::Path;

/// Tolerance on rigidity and composition (absolute, on matrix entries).
pub const MATRIX_TOL: f64 = 1e-9;
/// Slack on the translation bound (metres) and rotation bound (degrees).
pub const BOUND_TOL_M: f64 = 1e-9;
pub const BOUND_TOL_DEG: f64 = 1e-6;

/// Outcome of `verify`.
#[derive(Clone, Debug, Default, Serialize)]
pub struct VerifyReport {
    pub shards: usize,
    pub frames: usize,
    pub views: usize,
    /// Every violation found (empty = the bank is valid).
    pub problems: Vec<String>,
}

impl VerifyReport {
    /// Whether no problem was found.
    pub fn ok(&self) -> bool {
        self.problems.is_empty()
    }
}

/// Verifies the bank in `bank`. I/O errors and an unreadable index are errors; format
/// violations are collected in the report.
pub fn verify_bank(bank: &Path) -> Result<VerifyReport> {
    let index = BankIndex::read(bank)?;
    let mut report = VerifyReport::default();
    let mut coverage_all = Vec::new();
    for entry in &index.shards {
        let path = bank.join(&entry.file);
        let mut problem = |msg: String| report.problems.push(format!("{}: {msg}", entry.file));
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) => {
                problem(format!("cannot read ({e})"));
                continue;
            }
        };
        if bytes.len() as u64 != entry.bytes {
            problem(format!(
                "size is {} bytes, index says {}",
                bytes.len(),
                entry.bytes
            ));
        }
        let sha = file_sha256(&path)?;
        if sha != entry.sha256 {
            problem(format!(
                "sha256 {sha} does not match the index ({})",
                entry.sha256
            ));
        }
        if let Err(e) = safetensors::SafeTensors::deserialize(&bytes) {
            problem(format!("not valid safetensors ({e})"));
            continue;
        }
        let header = match read_shard_header(&path) {
            Ok(h) => h,
            Err(e) => {
                problem(e.to_string());
                continue;
            }
        };
        let problems = check_shard(
            &index,
            entry.first_frame_index,
            &header,
            &bytes,
            &mut coverage_all,
        );
        for p in problems {
            problem(p);
        }
        let frames = header
            .tensors
            .get(tensor::FRAME_INDEX)
            .map_or(0, |t| t.shape[0]);
        if frames != entry.frames {
            problem(format!(
                "holds {frames} frames, index says {}",
                entry.frames
            ));
        }
        report.shards += 1;
        report.frames += frames;
        report.views += frames * index.views as usize;
    }
    let idx_path = bank.join(schema::INDEX_FILE);
    let total: usize = index.shards.iter().map(|s| s.frames).sum();
    if total != index.frames_written {
        report.problems.push(format!(
            "index.json: frames_written is {}, shards hold {total}",
            index.frames_written
        ));
    }
    if index.frames_written + index.failed.len() != index.manifest_frames {
        report.problems.push(format!(
            "index.json: {} written + {} failed ≠ {} manifest frames",
            index.frames_written,
            index.failed.len(),
            index.manifest_frames
        ));
    }
    let expected_shards = index
        .manifest_frames
        .div_ceil(index.config.frames_per_shard as usize);
    if index.shards.len() != expected_shards {
        report.problems.push(format!(
            "index.json lists {} shards, the manifest needs {expected_shards}",
            index.shards.len()
        ));
    }
    if coverage_summary(&coverage_all) != index.coverage {
        report
            .problems
            .push("index.json: coverage summary does not match the shards".into());
    }
    let _ = idx_path;
    Ok(report)
}

fn check_shard(
    index: &BankIndex,
    first: usize,
    header: &crate::bank::ShardHeader,
    bytes: &[u8],
    coverage_all: &mut Vec<f32>,
) -> Vec<String> {
    let mut p = Vec::new();
    let cfg = &index.config;
    match header.metadata.get(meta::FORMAT) {
        Some(f) if f == schema::FORMAT => {}
        other => p.push(format!(
            "metadata format is {other:?}, expected {}",
            schema::FORMAT
        )),
    }
    match header
        .metadata
        .get(meta::CONFIG)
        .map(|c| crate::config::BankConfig::from_json(c))
    {
        Some(Ok(c)) if c == *cfg => {}
        Some(Ok(c)) => p.push(format!("config differs from index.json ({})", c.diff(cfg))),
        _ => p.push("metadata lacks a readable config".into()),
    }
    let f = header
        .tensors
        .get(tensor::FRAME_INDEX)
        .map_or(0, |t| t.shape.first().copied().unwrap_or(0));
    let dims = ShardDims {
        frames: f,
        views: cfg.views as usize,
        height: index.height as usize,
        width: index.width as usize,
        actions: header
            .tensors
            .get(tensor::ACTIONS)
            .and_then(|t| (t.shape.len() == 3).then(|| (t.shape[1], t.shape[2]))),
        state: header
            .tensors
            .get(tensor::STATE)
            .and_then(|t| (t.shape.len() == 2).then(|| t.shape[1])),
    };
    let expected = schema::shard_tensors(&dims);
    for spec in &expected {
        match header.tensors.get(spec.name) {
            None => p.push(format!("missing tensor `{}`", spec.name)),
            Some(t) if t.dtype != spec.dtype || t.shape != spec.shape => p.push(format!(
                "tensor `{}` is {} {:?}, expected {} {:?}",
                spec.name,
                t.dtype.name(),
                t.shape,
                spec.dtype.name(),
                spec.shape
            )),
            _ => {}
        }
    }
    for name in header.tensors.keys() {
        if !expected.iter().any(|s| s.name == name) {
            p.push(format!("unexpected tensor `{name}`"));
        }
    }
    if !p.is_empty() {
        return p;
    }
    let ids: Vec<String> = header
        .metadata
        .get(meta::FRAME_IDS)
        .and_then(|s| serde_json::from_str(s).ok())
        .unwrap_or_default();
    if ids.len() != f {
        p.push(format!("frame_ids lists {} ids for {f} frames", ids.len()));
    }
    let get = |name| header.tensor_bytes(bytes, name).unwrap_or(&[]);
    let fps = cfg.frames_per_shard as usize;
    let frame_index = read_i64s(get(tensor::FRAME_INDEX));
    for (i, &fi) in frame_index.iter().enumerate() {
        if fi < first as i64 || fi >= (first + fps) as i64 || (i > 0 && fi <= frame_index[i - 1]) {
            p.push(format!(
                "frame_index[{i}] = {fi} is not increasing within [{first}, {})",
                first + fps
            ));
        }
    }
    let mat4 = |v: &[f64], i: usize| Matrix4::from_row_slice(&v[16 * i..16 * i + 16]);
    let cam_from_robot = read_f64s(get(tensor::CAM_FROM_ROBOT));
    let cam_k_from_cam = read_f64s(get(tensor::CAM_K_FROM_CAM));
    let cam_k_from_robot = read_f64s(get(tensor::CAM_K_FROM_ROBOT));
    let cov = read_f32s(get(tensor::COVERAGE));
    let masks = get(tensor::MASKS);
    let views = get(tensor::VIEWS);
    let intr = read_f64s(get(tensor::INTRINSICS));
    let k = cfg.views as usize;
    let n_pix = index.width as usize * index.height as usize;
    let b = &cfg.bounds;
    for fi in 0..f {
        let id = ids.get(fi).map_or("?", String::as_str);
        let kk = &intr[9 * fi..9 * fi + 9];
        if kk[3] != 0.0
            || kk[6] != 0.0
            || kk[7] != 0.0
            || kk[8] != 1.0
            || kk[0] <= 0.0
            || kk[4] <= 0.0
        {
            p.push(format!(
                "frame {id}: intrinsics are not of the form [[fx,s,cx],[0,fy,cy],[0,0,1]]"
            ));
        }
        let c_r = mat4(&cam_from_robot, fi);
        // The calibration is stored as given, and input is accepted within ROTATION_TOL.
        if let Some(msg) = rigid_problem(&c_r, ROTATION_TOL) {
            p.push(format!("frame {id}: cam_from_robot {msg}"));
        }
        for v in 0..k {
            let j = fi * k + v;
            let d = mat4(&cam_k_from_cam, j);
            if let Some(msg) = rigid_problem(&d, MATRIX_TOL) {
                p.push(format!("frame {id} view {v}: cam_k_from_cam {msg}"));
            }
            let t = translation_of(&d).norm();
            let a = rotation_angle_deg(&rotation_of(&d));
            if t > b.max_translation_m + BOUND_TOL_M || t < b.min_translation_m - BOUND_TOL_M {
                p.push(format!(
                    "frame {id} view {v}: translation {t:.6} m outside [{}, {}]",
                    b.min_translation_m, b.max_translation_m
                ));
            }
            if a > b.max_rotation_deg + BOUND_TOL_DEG || a < b.min_rotation_deg - BOUND_TOL_DEG {
                p.push(format!(
                    "frame {id} view {v}: rotation {a:.6}° outside [{}, {}]",
                    b.min_rotation_deg, b.max_rotation_deg
                ));
            }
            let composed = d * c_r;
            let stored = mat4(&cam_k_from_robot, j);
            if (composed - stored).abs().max() > MATRIX_TOL {
                p.push(format!(
                    "frame {id} view {v}: cam_k_from_robot ≠ cam_k_from_cam · cam_from_robot"
                ));
            }
            let m = &masks[j * n_pix..(j + 1) * n_pix];
            let rgb = &views[3 * j * n_pix..3 * (j + 1) * n_pix];
            let mut valid = 0u64;
            let mut bad_mask = false;
            let mut lit_invalid = false;
            for (px, &mv) in m.iter().enumerate() {
                match mv {
                    1 => valid += 1,
                    0 => {
                        if rgb[3 * px..3 * px + 3] != [0, 0, 0] {
                            lit_invalid = true;
                        }
                    }
                    _ => bad_mask = true,
                }
            }
            if bad_mask {
                p.push(format!(
                    "frame {id} view {v}: mask holds values other than 0/1"
                ));
            }
            if lit_invalid {
                p.push(format!("frame {id} view {v}: invalid pixels are not black"));
            }
            let expect = coverage(valid, index.width, index.height);
            if cov[j] != expect {
                p.push(format!(
                    "frame {id} view {v}: coverage {} ≠ mask mean {expect}",
                    cov[j]
                ));
            }
            if f64::from(cov[j]) < cfg.min_coverage {
                p.push(format!(
                    "frame {id} view {v}: coverage {} below the minimum {}",
                    cov[j], cfg.min_coverage
                ));
            }
        }
    }
    coverage_all.extend_from_slice(&cov);
    p
}

/// What is wrong when `m` is not rigid within `tol` (`|RᵀR − I| ≤ tol`, `det R > 0`, bottom
/// row `[0, 0, 0, 1]`).
fn rigid_problem(m: &Matrix4<f64>, tol: f64) -> Option<String> {
    let (err, det) = orthonormality_error(&rotation_of(m));
    let bottom = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)] - 1.0];
    if err > tol || det <= 0.0 || bottom.iter().any(|x| x.abs() > tol) {
        Some(format!(
            "is not rigid (|RᵀR−I| = {err:.2e}, det = {det:.6})"
        ))
    } else {
        None
    }
}

/// Fails with a bank error when the report has problems (for callers that want a `Result`).
pub fn require_ok(bank: &Path, report: &VerifyReport) -> Result<()> {
    if report.ok() {
        Ok(())
    } else {
        Err(Error::bank(
            bank,
            format!(
                "{} problems, first: {}",
                report.problems.len(),
                report.problems[0]
            ),
        ))
    }
}

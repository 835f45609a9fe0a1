//! `verify`: re-checks every invariant of the bank format.
//!
//! For each shard listed in `index.json`: size and sha256; the file parses as safetensors (with
//! the `safetensors` crate, independently of our own reader); format and config match the index;
//! the tensor set, dtypes and shapes are exactly the schema's; frame indices are increasing and
//! inside the shard's range; every `cam_k_from_cam` is rigid, and every `cam_from_robot` rigid
//! within the tolerance the input was accepted at ([`ROTATION_TOL`]); every ΔT is within the
//! config's translation and rotation bounds; `cam_k_from_robot = cam_k_from_cam ·
//! cam_from_robot`; coverage equals the mask mean and reaches the minimum; masks are 0/1 and
//! invalid pixels are black (unless the config records `--fill-holes`). Then the index's totals and coverage summary are recomputed.
//! A bank made with `--perturb-per episode` also gets the checks of `episodes.rs` (one ΔT per
//! episode and slot; a view may be below the minimum only in a slot recorded as not reaching
//! it).

mod episodes;

use crate::bank::index::coverage_summary;
use crate::bank::reader::{
    ShardData, ShardFile, read_f32s, read_f64s, read_i64s, read_index_entries,
};
use crate::bank::{BankIndex, ShardEntry};
use crate::error::{Error, Result};
use crate::perturb::PerturbPer;
use crate::schema::ShardLayout;
use crate::schema::{self, meta, tensor};
use crate::splat::coverage;
use crate::transform::{
    ROTATION_TOL, orthonormality_error, rotation_angle_deg, rotation_of, translation_of,
};
use nalgebra::Matrix4;
use serde::Serialize;
use sha2::{Digest, Sha256};
use std::path::Path;

/// Tolerance on rigidity and composition (absolute, on matrix entries).
pub const MATRIX_TOL: f64 = 1e-9;
/// Slack on the translation bound, metres.
pub const BOUND_TOL_M: f64 = 1e-9;
/// Slack on the rotation bound, degrees.
pub const BOUND_TOL_DEG: f64 = 1e-6;

/// Outcome of `verify`.
#[derive(Clone, Debug, Default, Serialize)]
pub struct VerifyReport {
    /// Shards checked.
    pub shards: usize,
    /// Frames in the checked shards.
    pub frames: usize,
    /// Views in the checked shards.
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
/// violations are collected in the report. Each shard is read once. A shard that cannot be
/// read or parsed is reported once (with its size and digest against the index) and the
/// checks that would need its contents are skipped instead of reported as more problems: its
/// frames are taken as the index lists them for the frame accounting, and the index's
/// coverage summary is not recomputed.
pub fn verify_bank(bank: &Path) -> Result<VerifyReport> {
    let index = read_index_entries(bank)?;
    let mut report = VerifyReport::default();
    let mut coverage_all = Vec::new();
    let mut indices_all: Vec<i64> = Vec::new();
    let mut unreadable = 0usize;
    let mut per_episode = episodes::EpisodeCheck::default();
    let layout = ShardLayout::new(
        index.config.frames_per_shard as usize,
        index.manifest_frames,
    );
    for entry in &index.shards {
        let mut problems = Vec::new();
        let seen = (&mut coverage_all, &mut indices_all);
        let found = verify_shard(bank, &index, entry, &mut problems, seen, &mut per_episode)?;
        if let Some(frames) = found {
            report.shards += 1;
            report.frames += frames;
            report.views += frames * index.views as usize;
        } else {
            unreadable += 1;
            if let Some(last) = problems.last_mut() {
                last.push_str(
                    "; its frames are not checked (and the index's coverage summary is not recomputed)",
                );
            }
            indices_all.extend(listed_frames(&index, &layout, entry));
        }
        let file = &entry.file;
        report
            .problems
            .extend(problems.into_iter().map(|p| format!("{file}: {p}")));
    }
    let coverage = (unreadable == 0).then_some(&coverage_all[..]);
    report.problems.extend(index_problems(&index, coverage));
    if index.config.perturb_per == PerturbPer::Episode {
        report
            .problems
            .extend(per_episode.finish(&index, unreadable == 0));
    }
    report.problems.extend(cover_problems(&index, indices_all));
    Ok(report)
}

/// The manifest frames the index credits an unreadable shard with: its range less the frames
/// recorded as failed.
fn listed_frames(index: &BankIndex, layout: &ShardLayout, entry: &ShardEntry) -> Vec<i64> {
    let fps = (index.config.frames_per_shard as usize).max(1);
    let range = layout.frames(entry.first_frame_index / fps);
    let failed: std::collections::HashSet<usize> =
        index.failed.iter().map(|f| f.frame_index).collect();
    range
        .filter(|fi| !failed.contains(fi))
        .map(|fi| fi as i64)
        .collect()
}

/// Every manifest frame is in exactly one place: written once in some shard, or recorded as
/// failed, never both, none missing (a bank that lost or doubled frames never verifies).
fn cover_problems(index: &BankIndex, mut all: Vec<i64>) -> Vec<String> {
    all.extend(index.failed.iter().map(|f| f.frame_index as i64));
    all.sort_unstable();
    let mut p = Vec::new();
    let n = index.manifest_frames as i64;
    if let Some(w) = all.windows(2).find(|w| w[0] == w[1]) {
        p.push(format!(
            "manifest frame {} is in the bank twice (written twice, or written and failed)",
            w[0]
        ));
    }
    let mut want = 0i64;
    for &fi in &all {
        if fi > want {
            p.push(format!(
                "manifest frame {want} is neither written nor recorded as failed"
            ));
            break;
        }
        want = want.max(fi + 1);
    }
    if p.is_empty() && want < n {
        p.push(format!(
            "manifest frame {want} is neither written nor recorded as failed"
        ));
    }
    p
}

/// Checks one shard; returns its frame count when it could be parsed (its problems go to
/// `problems`, its coverage values and frame indices to `seen`).
fn verify_shard(
    bank: &Path,
    index: &BankIndex,
    entry: &ShardEntry,
    problems: &mut Vec<String>,
    (coverage_all, indices_all): (&mut Vec<f32>, &mut Vec<i64>),
    per_episode: &mut episodes::EpisodeCheck,
) -> Result<Option<usize>> {
    let path = bank.join(&entry.file);
    let read = crate::fsio::open_regular(&path).and_then(|mut f| {
        let mut b = Vec::new();
        std::io::Read::read_to_end(&mut f, &mut b)
            .map(|_| b)
            .map_err(|e| e.to_string())
    });
    let bytes = match read {
        Ok(b) => b,
        Err(e) => {
            problems.push(format!("cannot read ({e})"));
            return Ok(None);
        }
    };
    if bytes.len() as u64 != entry.bytes {
        problems.push(format!(
            "size is {} bytes, index says {}",
            bytes.len(),
            entry.bytes
        ));
    }
    // The index names its algorithm by key: BLAKE3 (this version), SHA-256 (older banks).
    match (&entry.blake3, &entry.sha256) {
        (None, None) => problems.push("index.json gives no digest (blake3 or sha256)".into()),
        (b3, sha) => {
            if let Some(want) = b3 {
                let got = blake3::hash(&bytes).to_hex().to_string();
                if &got != want {
                    problems.push(format!("blake3 {got} does not match the index ({want})"));
                }
            }
            if let Some(want) = sha {
                let got = crate::digest::hex(&Sha256::digest(&bytes));
                if &got != want {
                    problems.push(format!("sha256 {got} does not match the index ({want})"));
                }
            }
        }
    }
    if let Err(e) = safetensors::SafeTensors::deserialize(&bytes) {
        problems.push(format!("not valid safetensors ({e})"));
        return Ok(None);
    }
    let shard = match ShardData::from_bytes(&path, bytes) {
        Ok(s) => s,
        Err(e) => {
            problems.push(e.to_string());
            return Ok(None);
        }
    };
    problems.extend(check_shard(index, entry, &shard, coverage_all, per_episode));
    indices_all.extend(read_i64s(shard.tensor_bytes(tensor::FRAME_INDEX)));
    let frames = shard.file.frames();
    if frames != entry.frames {
        problems.push(format!(
            "holds {frames} frames, index says {}",
            entry.frames
        ));
    }
    Ok(Some(frames))
}

/// The index's own totals against the shards (the coverage summary only when every shard's
/// coverage could be read).
fn index_problems(index: &BankIndex, coverage_all: Option<&[f32]>) -> Vec<String> {
    let mut p = Vec::new();
    if index.views != index.config.views {
        p.push(format!(
            "index.json: views is {}, its config says {}",
            index.views, index.config.views
        ));
    }
    let total: usize = index.shards.iter().map(|s| s.frames).sum();
    if total != index.frames_written {
        p.push(format!(
            "index.json: frames_written is {}, shards hold {total}",
            index.frames_written
        ));
    }
    if index.frames_written + index.failed.len() != index.manifest_frames {
        p.push(format!(
            "index.json: {} written + {} failed ≠ {} manifest frames",
            index.frames_written,
            index.failed.len(),
            index.manifest_frames
        ));
    }
    let expected_shards = ShardLayout::new(
        index.config.frames_per_shard as usize,
        index.manifest_frames,
    )
    .shards();
    if index.shards.len() != expected_shards {
        p.push(format!(
            "index.json lists {} shards, the manifest needs {expected_shards}",
            index.shards.len()
        ));
    }
    if let Some(all) = coverage_all
        && coverage_summary(all) != index.coverage
    {
        p.push("index.json: coverage summary does not match the shards".into());
    }
    p
}

/// Every check of one parsed shard: metadata, schema, then (when the schema holds) frame
/// indices, intrinsics, poses and pixels.
fn check_shard(
    index: &BankIndex,
    entry: &ShardEntry,
    shard: &ShardData<Vec<u8>>,
    coverage_all: &mut Vec<f32>,
    per_episode: &mut episodes::EpisodeCheck,
) -> Vec<String> {
    let first = entry.first_frame_index;
    let mut p = check_metadata(index, &shard.file);
    let dims = shard.file.dims(
        index.views as usize,
        index.height as usize,
        index.width as usize,
    );
    let violations = shard.file.schema_violations(&dims);
    if !violations.is_empty() || !p.is_empty() {
        p.extend(violations.iter().map(ToString::to_string));
        return p;
    }
    let f = dims.frames;
    let ids: Vec<String> = shard.file.frame_ids().unwrap_or_default();
    if ids.len() != f {
        p.push(format!("frame_ids lists {} ids for {f} frames", ids.len()));
    }
    let id = |fi: usize| ids.get(fi).map_or("?", String::as_str).to_string();
    p.extend(check_frame_indices(index, first, shard));
    p.extend(check_finite(shard, f, &id));
    p.extend(check_intrinsics(shard, f, &id));
    p.extend(check_poses(index, shard, f, &id));
    let cov = read_f32s(shard.tensor_bytes(tensor::COVERAGE));
    let below_allowed = match index.config.perturb_per {
        PerturbPer::Frame => Vec::new(),
        PerturbPer::Episode => {
            let (problems, allowed) = per_episode.shard(index, &entry.file, shard, &cov, &id);
            p.extend(problems);
            allowed
        }
    };
    p.extend(check_pixels(index, shard, &cov, f, &id, &below_allowed));
    coverage_all.extend_from_slice(&cov);
    p
}

/// Format and config against the index.
fn check_metadata(index: &BankIndex, shard: &ShardFile) -> Vec<String> {
    let mut p = Vec::new();
    match shard.header.metadata.get(meta::FORMAT) {
        Some(f) if f == schema::FORMAT => {}
        other => p.push(format!(
            "metadata format is {other:?}, expected {}",
            schema::FORMAT
        )),
    }
    match shard.config() {
        Ok(c) if c == index.config => {}
        Ok(c) => p.push(format!(
            "config differs from index.json ({})",
            c.diff(&index.config)
        )),
        Err(_) => p.push("metadata lacks a readable config".into()),
    }
    p
}

/// Frame indices increase within the shard's range.
fn check_frame_indices(index: &BankIndex, first: usize, shard: &ShardData<Vec<u8>>) -> Vec<String> {
    let fps = index.config.frames_per_shard as usize;
    let frame_index = read_i64s(shard.tensor_bytes(tensor::FRAME_INDEX));
    let mut p = Vec::new();
    for (i, &fi) in frame_index.iter().enumerate() {
        if fi < first as i64 || fi >= (first + fps) as i64 || (i > 0 && fi <= frame_index[i - 1]) {
            p.push(format!(
                "frame_index[{i}] = {fi} is not increasing within [{first}, {})",
                first + fps
            ));
        }
    }
    p
}

/// Every K is `[[fx,s,cx],[0,fy,cy],[0,0,1]]` with positive focal lengths.
/// Every F32 and F64 tensor holds finite numbers only (NaN compares false in every other
/// check, so it is looked for first); one problem per tensor, at its first bad frame.
fn check_finite(
    shard: &ShardData<Vec<u8>>,
    frames: usize,
    id: &dyn Fn(usize) -> String,
) -> Vec<String> {
    let mut p = Vec::new();
    for def in &schema::TENSORS {
        let values: Vec<f64> = match def.dtype {
            schema::DType::F32 => read_f32s(shard.tensor_bytes(def.name))
                .into_iter()
                .map(f64::from)
                .collect(),
            schema::DType::F64 => read_f64s(shard.tensor_bytes(def.name)),
            _ => continue,
        };
        if let Some(i) = values.iter().position(|x| !x.is_finite()) {
            let per = (values.len() / frames.max(1)).max(1);
            p.push(format!(
                "frame {}: {} holds a non-finite value ({})",
                id(i / per),
                def.name,
                values[i]
            ));
        }
    }
    p
}

fn check_intrinsics(
    shard: &ShardData<Vec<u8>>,
    frames: usize,
    id: &dyn Fn(usize) -> String,
) -> Vec<String> {
    let intr = read_f64s(shard.tensor_bytes(tensor::INTRINSICS));
    (0..frames)
        .filter(|&fi| {
            let kk = &intr[9 * fi..9 * fi + 9];
            kk[3] != 0.0
                || kk[6] != 0.0
                || kk[7] != 0.0
                || kk[8] != 1.0
                || kk[0] <= 0.0
                || kk[4] <= 0.0
        })
        .map(|fi| {
            format!(
                "frame {}: intrinsics are not of the form [[fx,s,cx],[0,fy,cy],[0,0,1]]",
                id(fi)
            )
        })
        .collect()
}

/// Rigidity of every transform, ΔT within the bounds, and the composition.
fn check_poses(
    index: &BankIndex,
    shard: &ShardData<Vec<u8>>,
    frames: usize,
    id: &dyn Fn(usize) -> String,
) -> Vec<String> {
    let mat4 = |v: &[f64], i: usize| Matrix4::from_row_slice(&v[16 * i..16 * i + 16]);
    let cam_from_robot = read_f64s(shard.tensor_bytes(tensor::CAM_FROM_ROBOT));
    let cam_k_from_cam = read_f64s(shard.tensor_bytes(tensor::CAM_K_FROM_CAM));
    let cam_k_from_robot = read_f64s(shard.tensor_bytes(tensor::CAM_K_FROM_ROBOT));
    let k = index.config.views as usize;
    let b = &index.config.bounds;
    let mut p = Vec::new();
    for fi in 0..frames {
        let id = id(fi);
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
            if (d * c_r - mat4(&cam_k_from_robot, j)).abs().max() > MATRIX_TOL {
                p.push(format!(
                    "frame {id} view {v}: cam_k_from_robot ≠ cam_k_from_cam · cam_from_robot"
                ));
            }
        }
    }
    p
}

/// Masks are 0/1, invalid pixels black, coverage = mask mean ≥ the minimum (except where
/// `below_allowed[frame][view]`: an episode's slot recorded as not reaching it).
fn check_pixels(
    index: &BankIndex,
    shard: &ShardData<Vec<u8>>,
    cov: &[f32],
    frames: usize,
    id: &dyn Fn(usize) -> String,
    below_allowed: &episodes::BelowAllowed,
) -> Vec<String> {
    let masks = shard.tensor_bytes(tensor::MASKS);
    let views = shard.tensor_bytes(tensor::VIEWS);
    let k = index.config.views as usize;
    let n_pix = index.width as usize * index.height as usize;
    let mut p = Vec::new();
    for j in 0..frames * k {
        let (frame_id, v) = (id(j / k), j % k);
        let m = &masks[j * n_pix..(j + 1) * n_pix];
        let rgb = &views[3 * j * n_pix..3 * (j + 1) * n_pix];
        let mut valid = 0u64;
        let (mut bad_mask, mut lit_invalid) = (false, false);
        for (px, &mv) in m.iter().enumerate() {
            match mv {
                1 => valid += 1,
                0 => lit_invalid |= rgb[3 * px..3 * px + 3] != [0, 0, 0],
                _ => bad_mask = true,
            }
        }
        if bad_mask {
            p.push(format!(
                "frame {frame_id} view {v}: mask holds values other than 0/1"
            ));
        }
        // With --fill-holes the invalid pixels hold the fill (the mask still marks them).
        if lit_invalid && index.config.fill_holes.is_none() {
            p.push(format!(
                "frame {frame_id} view {v}: invalid pixels are not black"
            ));
        }
        let expect = coverage(valid, index.width, index.height);
        if cov[j] != expect {
            p.push(format!(
                "frame {frame_id} view {v}: coverage {} ≠ mask mean {expect}",
                cov[j]
            ));
        }
        let allowed = below_allowed
            .get(j / k)
            .and_then(|a| a.get(v))
            .copied()
            .unwrap_or(false);
        if f64::from(cov[j]) < index.config.min_coverage && !allowed {
            p.push(format!(
                "frame {frame_id} view {v}: coverage {} below the minimum {}",
                cov[j], index.config.min_coverage
            ));
        }
    }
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
        Err(Error::bank_layout(
            bank,
            format!(
                "{} problems, first: {}",
                report.problems.len(),
                report.problems[0]
            ),
        ))
    }
}

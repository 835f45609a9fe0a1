//! Open-loop evaluation: sample a chunk for each frame's original view and each synthesized
//! view (DDIM with 10 steps, or 10 Euler steps of the flow), map it to the robot frame with Ψ,
//! and compare with the bank's robot-frame targets at every valid position: translation error
//! ‖p̂ − p‖ in cm, rotation error 2·acos(|⟨q̂, q⟩|) in degrees, gripper error |ĝ − g|. Delta
//! chunks are integrated from the state first, so errors are always of absolute poses.
//!
//! The final chunk position (the last valid one) is also scored on its own: its translation and
//! rotation errors, and *success* = its position within the success radius of the expert's final
//! target (the grasp point, in the fixtures' and the evidence benchmark's expert) and its gripper
//! command on the same side of 0.5 as the expert's.

use crate::actions::{ACTION_DIM, ActionRepr, delta_to_absolute};
use crate::bank::Bank;
use crate::checkpoint::{self, BankInfo, CheckpointMeta};
use crate::config::Generator;
use crate::data::{TargetSpec, pose_state, valid_mask};
use crate::error::{Result, TrainError};
use crate::loader::push_chw;
use crate::model::{Params, PolicyConfig, forward};
use crate::rng::{self, normals, rng_for};
use crate::schedule::{Ddpm, INFERENCE_STEPS, flow};
use crate::trainer::psi;
use candle_core::{Device, Tensor};
use serde::Serialize;
use std::path::Path;

/// Which frames to evaluate.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum EvalSplit {
    /// The frames held out from training (the default).
    Heldout,
    Train,
    All,
}

impl std::str::FromStr for EvalSplit {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "heldout" => Ok(EvalSplit::Heldout),
            "train" => Ok(EvalSplit::Train),
            "all" => Ok(EvalSplit::All),
            _ => Err(format!("unknown split `{s}` (heldout, train, all)")),
        }
    }
}

/// Mean errors over valid positions, and the final position's errors and success rate.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ErrorStats {
    /// Mean translation error ‖p̂ − p‖ in the robot frame, cm.
    pub translation_cm: f64,
    /// Mean rotation error 2·acos(|⟨q̂, q⟩|), degrees.
    pub rotation_deg: f64,
    /// Mean gripper error |ĝ − g|.
    pub gripper: f64,
    /// Chunk positions averaged over.
    pub positions: usize,
    /// Mean translation error of the final chunk target, cm.
    pub final_translation_cm: f64,
    /// Mean rotation error of the final chunk target, degrees.
    pub final_rotation_deg: f64,
    /// Fraction of chunks whose final target is within the success radius of the expert's and
    /// whose gripper command is on the expert's side of 0.5, in [0, 1].
    pub success_rate: f64,
    /// Chunks scored (one per view and frame).
    pub chunks: usize,
}

/// The evaluation of one checkpoint.
#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    /// The checkpoint directory evaluated.
    pub checkpoint: String,
    /// Its training step.
    pub step: u64,
    /// The variant it was trained as.
    pub variant: crate::config::Variant,
    /// Its generator (DDPM or flow).
    pub generator: Generator,
    /// Which frames were evaluated.
    pub split: EvalSplit,
    /// Frames evaluated.
    pub frames: usize,
    /// The success radius, cm.
    pub success_radius_cm: f64,
    /// Errors on the original views.
    pub original: ErrorStats,
    /// Errors on the synthesized views.
    pub synthesized: ErrorStats,
}

impl EvalReport {
    /// A plain-text table.
    pub fn table(&self) -> String {
        let row = |name: &str, s: &ErrorStats| {
            format!(
                "{name:<12} {:>14.3} {:>14.3} {:>9.4} {:>10} {:>8.3} {:>8.3} {:>8.3} {:>7}\n",
                s.translation_cm,
                s.rotation_deg,
                s.gripper,
                s.positions,
                s.final_translation_cm,
                s.final_rotation_deg,
                s.success_rate,
                s.chunks
            )
        };
        format!(
            "checkpoint {} (step {}, {}, {:?}), {} {:?} frames, success radius {} cm\n{:<12} {:>14} {:>14} {:>9} {:>10} {:>8} {:>8} {:>8} {:>7}\n{}{}",
            self.checkpoint,
            self.step,
            serde_json::to_string(&self.variant)
                .unwrap_or_default()
                .trim_matches('"'),
            self.generator,
            self.frames,
            self.split,
            self.success_radius_cm,
            "views",
            "translation_cm",
            "rotation_deg",
            "gripper",
            "positions",
            "final_cm",
            "final_deg",
            "success",
            "chunks",
            row("original", &self.original),
            row("synthesized", &self.synthesized),
        )
    }
}

/// The success radius of [`evaluate`]'s default, cm.
pub const SUCCESS_RADIUS_CM: f64 = 2.0;

/// Evaluates checkpoint (or run directory) `ckpt` on `bank`; `seed` keys the sampling noise;
/// a final target within `success_radius_cm` of the expert's (and the right gripper side) is a
/// success.
pub fn evaluate(
    bank: &Bank,
    ckpt: &Path,
    device: &Device,
    split: EvalSplit,
    seed: u64,
    success_radius_cm: f64,
) -> Result<EvalReport> {
    if !(success_radius_cm > 0.0 && success_radius_cm.is_finite()) {
        return Err(TrainError::Config(format!(
            "--success-radius-cm must be a positive number, got {success_radius_cm}"
        )));
    }
    let dir = checkpoint::resolve(ckpt)?;
    let (meta, params) = checkpoint::load_policy(&dir, device)?;
    check_fits(bank, &meta.policy, &dir)?;
    let frames = eval_frames(bank, &meta, split)?;
    let spec = meta.train.target_spec();
    spec.check_state(bank.state_dim)?;
    let ddpm = Ddpm::new(meta.train.beta_schedule, meta.train.ddpm_steps);
    let sampler = ChunkSampler {
        params: &params,
        policy: &meta.policy,
        generator: meta.train.generator,
        ddpm: &ddpm,
        device,
    };
    let (mut orig, mut synth) = (Acc::default(), Acc::default());
    for &i in &frames {
        let ctx = FrameEval {
            bank,
            meta: &meta,
            spec: &spec,
            sampler: &sampler,
            device,
            success_radius_cm,
        };
        ctx.score(i, seed, &mut orig, &mut synth)?;
    }
    Ok(EvalReport {
        checkpoint: dir.display().to_string(),
        step: meta.step,
        variant: meta.train.variant,
        generator: meta.train.generator,
        split,
        frames: frames.len(),
        success_radius_cm,
        original: orig.finish(),
        synthesized: synth.finish(),
    })
}

/// Checks that the checkpoint's policy takes this bank's images, state and horizon.
fn check_fits(bank: &Bank, policy: &PolicyConfig, dir: &Path) -> Result<()> {
    let (h, w) = bank.image_size();
    let want = PolicyConfig {
        height: h,
        width: w,
        state_dim: bank.state_dim.unwrap_or(0),
        horizon: bank.horizon,
        ..policy.clone()
    };
    if want != *policy {
        return Err(TrainError::Checkpoint {
            msg: format!(
                "the model takes {}x{} images, state {}, T {}; the bank has {w}x{h}, state {}, T {}",
                policy.width,
                policy.height,
                policy.state_dim,
                policy.horizon,
                want.state_dim,
                want.horizon
            ),
            path: dir.to_path_buf(),
        });
    }
    Ok(())
}

/// The bank frames of `split` (the checkpoint's split applies only to its own bank).
fn eval_frames(bank: &Bank, meta: &CheckpointMeta, split: EvalSplit) -> Result<Vec<usize>> {
    let same_bank = meta.bank == BankInfo::of(bank);
    let frames: Vec<usize> = match split {
        EvalSplit::All => (0..bank.len()).collect(),
        _ if !same_bank => {
            return Err(TrainError::Config(format!(
                "{} is not the bank the checkpoint trained on, so its split does not apply; pass --split all",
                bank.root.display()
            )));
        }
        EvalSplit::Heldout => meta.split.heldout.clone(),
        EvalSplit::Train => meta.split.train.clone(),
    };
    if frames.is_empty() {
        return Err(TrainError::Config(
            "no frames to evaluate (trained with --holdout 0?); pass --split all or train".into(),
        ));
    }
    Ok(frames)
}

/// What scoring one frame needs.
struct FrameEval<'a> {
    bank: &'a Bank,
    meta: &'a CheckpointMeta,
    spec: &'a TargetSpec,
    sampler: &'a ChunkSampler<'a>,
    device: &'a Device,
    success_radius_cm: f64,
}

impl FrameEval<'_> {
    /// Samples one chunk per view of frame `i` (original first) and adds their robot-frame
    /// errors to `orig` and `synth`.
    fn score(&self, i: usize, seed: u64, orig: &mut Acc, synth: &mut Acc) -> Result<()> {
        let FrameEval {
            bank,
            meta,
            spec,
            sampler,
            device,
            success_radius_cm,
        } = *self;
        let (h, w) = bank.image_size();
        let mut mats = vec![bank.cam_from_robot(i)];
        mats.extend((0..bank.views()).map(|k| bank.cam_k_from_robot(i, k)));
        let n = mats.len();
        let mut images = Vec::with_capacity(n * 3 * h * w);
        push_chw(bank.source_image(i), h, w, &mut images);
        for k in 0..bank.views() {
            push_chw(bank.view(i, k), h, w, &mut images);
        }
        let images = Tensor::from_vec(images, (n, 3, h, w), device)?;
        let state = match bank.state(i) {
            Some(s) if meta.policy.state_dim > 0 => {
                // Each view sees the state in its own frame (camera-frame states differ per view).
                let rows: Vec<f32> = mats
                    .iter()
                    .flat_map(|m| meta.normalizer.normalize_state(&spec.view_state(&s, m)))
                    .collect();
                Some(Tensor::from_vec(rows, (n, meta.policy.state_dim), device)?)
            }
            _ => None,
        };
        let mut r = rng_for(seed, rng::EVAL, i as u64);
        let chunk = sampler.sample(&images, state.as_ref(), &mut r)?;
        let psi_mats: Vec<f64> = mats.iter().flat_map(|m| spec.view_matrix(m)).collect();
        let robot = psi(&chunk, &meta.normalizer, &psi_mats, spec.repr)?
            .to_dtype(candle_core::DType::F64)?;
        let robot = robot.flatten_all()?.to_vec1::<f64>()?;
        let truth = bank.actions(i);
        let valid = valid_mask(bank, i);
        for v in 0..n {
            let mut pred: Vec<[f64; ACTION_DIM]> = robot
                [v * bank.horizon * ACTION_DIM..(v + 1) * bank.horizon * ACTION_DIM]
                .chunks_exact(ACTION_DIM)
                .map(|c| std::array::from_fn(|j| c[j]))
                .collect();
            if spec.repr == ActionRepr::Delta {
                pred = delta_to_absolute(&pred, &pose_state(bank, i)?);
            }
            let acc = if v == 0 { &mut *orig } else { &mut *synth };
            for ((p, t), ok) in pred.iter().zip(&truth).zip(&valid) {
                if *ok > 0.0 {
                    acc.add(p, t);
                }
            }
            if let Some(last) = valid.iter().rposition(|&ok| ok > 0.0) {
                acc.add_final(&pred[last], &truth[last], success_radius_cm);
            }
        }
        Ok(())
    }
}

/// Draws normalized chunks from the policy.
pub struct ChunkSampler<'a> {
    /// The policy's weights.
    pub params: &'a Params,
    /// The policy's shape.
    pub policy: &'a PolicyConfig,
    /// DDPM or flow sampling.
    pub generator: Generator,
    /// The DDPM schedule (used by DDPM sampling).
    pub ddpm: &'a Ddpm,
    /// Where the tensors live.
    pub device: &'a Device,
}

impl ChunkSampler<'_> {
    /// One chunk `[B, T, 8]` per image, from seeded noise.
    pub fn sample(
        &self,
        images: &Tensor,
        state: Option<&Tensor>,
        r: &mut impl rand::Rng,
    ) -> Result<Tensor> {
        let b = images.dim(0)?;
        let shape = (b, self.policy.horizon, ACTION_DIM);
        let mut x = Tensor::from_vec(normals(r, shape.0 * shape.1 * shape.2), shape, self.device)?;
        let time = |v: f64| Tensor::from_vec(vec![v as f32; b], b, self.device);
        match self.generator {
            Generator::Ddpm => {
                // DDIM (η = 0): x ← √ᾱ_prev·Â + √(1 − ᾱ_prev)·ε̂, ᾱ_prev = 1 after the last step.
                let ts = self.ddpm.ddim_timesteps(INFERENCE_STEPS);
                for (j, &t) in ts.iter().enumerate() {
                    let eps = forward(
                        self.params,
                        self.policy,
                        images,
                        state,
                        &time(t as f64 / self.ddpm.steps() as f64)?,
                        &x,
                    )?;
                    let (a, s) = self.ddpm.alpha_sigma(t);
                    let clean = ((&x - (&eps * s)?)? / a)?;
                    let ab_prev = self.ddpm.alpha_cumprod_prev(ts.get(j + 1).copied());
                    x = ((clean * ab_prev.sqrt())? + (eps * (1.0 - ab_prev).sqrt())?)?;
                }
            }
            Generator::Flow => {
                let taus = flow::euler_taus(INFERENCE_STEPS);
                let dt = 1.0 / taus.len() as f64;
                for tau in taus {
                    let u = forward(self.params, self.policy, images, state, &time(tau)?, &x)?;
                    x = (x + (u * dt)?)?;
                }
            }
        }
        Ok(x)
    }
}

/// Translation error in cm and rotation error in degrees of one position.
fn pose_errors(p: &[f64; ACTION_DIM], t: &[f64; ACTION_DIM]) -> (f64, f64) {
    let cm = (0..3).map(|j| (p[j] - t[j]).powi(2)).sum::<f64>().sqrt() * 100.0;
    let nq = |a: &[f64; ACTION_DIM]| (3..7).map(|j| a[j] * a[j]).sum::<f64>().sqrt().max(1e-12);
    let dot = (3..7).map(|j| p[j] * t[j]).sum::<f64>().abs() / (nq(p) * nq(t));
    (cm, 2.0 * dot.min(1.0).acos().to_degrees())
}

/// Whether a final target is a success: within `radius_cm` of the expert's, and the gripper
/// command on the expert's side of 0.5 (closed below, open at or above).
pub fn is_success(p: &[f64; ACTION_DIM], t: &[f64; ACTION_DIM], radius_cm: f64) -> bool {
    let (cm, _) = pose_errors(p, t);
    cm <= radius_cm && (p[7] < 0.5) == (t[7] < 0.5)
}

#[derive(Default)]
struct Acc {
    t: f64,
    r: f64,
    g: f64,
    n: usize,
    final_t: f64,
    final_r: f64,
    successes: usize,
    chunks: usize,
}

impl Acc {
    fn add(&mut self, p: &[f64; ACTION_DIM], t: &[f64; ACTION_DIM]) {
        let (cm, deg) = pose_errors(p, t);
        self.t += cm;
        self.r += deg;
        self.g += (p[7] - t[7]).abs();
        self.n += 1;
    }
    fn add_final(&mut self, p: &[f64; ACTION_DIM], t: &[f64; ACTION_DIM], radius_cm: f64) {
        let (cm, deg) = pose_errors(p, t);
        self.final_t += cm;
        self.final_r += deg;
        self.successes += usize::from(is_success(p, t, radius_cm));
        self.chunks += 1;
    }
    fn finish(&self) -> ErrorStats {
        let n = self.n.max(1) as f64;
        let c = self.chunks.max(1) as f64;
        ErrorStats {
            translation_cm: self.t / n,
            rotation_deg: self.r / n,
            gripper: self.g / n,
            positions: self.n,
            final_translation_cm: self.final_t / c,
            final_rotation_deg: self.final_r / c,
            success_rate: self.successes as f64 / c,
            chunks: self.chunks,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn success_needs_radius_and_gripper_side() {
        let t = [0.5, 0.0, 0.1, 1.0, 0.0, 0.0, 0.0, 0.0];
        let mut p = t;
        p[0] += 0.019; // 1.9 cm
        assert!(is_success(&p, &t, 2.0));
        p[7] = 0.49;
        assert!(is_success(&p, &t, 2.0));
        p[7] = 0.5; // open: wrong side
        assert!(!is_success(&p, &t, 2.0));
        p[7] = 0.0;
        p[0] = t[0] + 0.021;
        assert!(!is_success(&p, &t, 2.0));
        assert!(is_success(&p, &t, 2.5));
    }
}

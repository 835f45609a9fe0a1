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
use crate::checkpoint::Weights;
use crate::checkpoint::{self, BankInfo, CheckpointMeta};
use crate::config::Generator;
use crate::data::{TargetSpec, pose_state, valid_mask};
use crate::error::{Result, TrainError};
use crate::loader::{push_chw, push_mask};
use crate::model::{Params, PolicyConfig, forward};
use crate::recipe::{DdimSpacing, SamplingConfig};
use crate::rng::{self, normals, rng_for};
use crate::schedule::{Ddpm, flow};
use crate::trainer::psi;
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Which frames to evaluate.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EvalSplit {
    /// The frames held out from training (the default).
    Heldout,
    Train,
    All,
}

crate::named_by_serde!(EvalSplit => "split");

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
    /// Median translation error of the final chunk target, cm.
    pub final_translation_cm_median: f64,
    /// 90th percentile (nearest rank) of the final chunk target's translation error, cm.
    pub final_translation_cm_p90: f64,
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
    /// The weights evaluated: `ema` or `raw`.
    pub weights: &'static str,
    /// The sampler settings used.
    pub sampling: SamplingConfig,
    /// Errors on the original views.
    pub original: ErrorStats,
    /// Errors on the synthesized views.
    pub synthesized: ErrorStats,
    /// `--diagnose`: is the policy using the image?
    #[serde(skip_serializing_if = "Option::is_none")]
    pub diagnose: Option<Diagnosis>,
}

impl EvalReport {
    /// A plain-text table (and the diagnosis, when computed).
    pub fn table(&self) -> String {
        let row = |name: &str, s: &ErrorStats| {
            format!(
                "{name:<12} {:>14.3} {:>14.3} {:>9.4} {:>10} {:>8.3} {:>9.3} {:>8.3} {:>9.3} {:>8.3} {:>7}\n",
                s.translation_cm,
                s.rotation_deg,
                s.gripper,
                s.positions,
                s.final_translation_cm,
                s.final_translation_cm_median,
                s.final_translation_cm_p90,
                s.final_rotation_deg,
                s.success_rate,
                s.chunks
            )
        };
        let sc = &self.sampling;
        let mut out = format!(
            "checkpoint {} (step {}, {}, {:?}, {} weights), {} {:?} frames, success radius {} cm\nsampler: {} steps, {} spacing, clip {}\n{:<12} {:>14} {:>14} {:>9} {:>10} {:>8} {:>9} {:>8} {:>9} {:>8} {:>7}\n{}{}",
            self.checkpoint,
            self.step,
            serde_json::to_string(&self.variant)
                .unwrap_or_default()
                .trim_matches('"'),
            self.generator,
            self.weights,
            self.frames,
            self.split,
            self.success_radius_cm,
            sc.inference_steps,
            sc.ddim_spacing.name(),
            if sc.clip_sample {
                format!("±{}", sc.clip_range)
            } else {
                "off".into()
            },
            "views",
            "translation_cm",
            "rotation_deg",
            "gripper",
            "positions",
            "final_cm",
            "final_med",
            "final_p90",
            "final_deg",
            "success",
            "chunks",
            row("original", &self.original),
            row("synthesized", &self.synthesized),
        );
        if let Some(d) = &self.diagnose {
            out.push_str(&d.table());
        }
        out
    }
}

/// The success radius of [`evaluate`]'s default, cm.
pub const SUCCESS_RADIUS_CM: f64 = 2.0;

/// Sampler settings `eval` may override (`None`: the checkpoint's).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SamplingOverrides {
    /// `--clip-sample`.
    pub clip_sample: Option<bool>,
    /// `--ddim-spacing`.
    pub ddim_spacing: Option<DdimSpacing>,
    /// `--inference-steps`.
    pub inference_steps: Option<usize>,
}

impl SamplingOverrides {
    /// The checkpoint's settings with these overrides applied.
    pub fn apply(&self, base: SamplingConfig) -> SamplingConfig {
        SamplingConfig {
            clip_sample: self.clip_sample.unwrap_or(base.clip_sample),
            ddim_spacing: self.ddim_spacing.unwrap_or(base.ddim_spacing),
            inference_steps: self.inference_steps.unwrap_or(base.inference_steps),
            ..base
        }
    }
}

/// What to evaluate and how.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EvalOptions {
    /// Which frames.
    pub split: EvalSplit,
    /// Seed of the sampling noise.
    pub seed: u64,
    /// A final target within this radius of the expert's (and the right gripper side) is a
    /// success, cm.
    pub success_radius_cm: f64,
    /// The EMA (default, when the run kept one) or the raw weights.
    pub weights: Weights,
    /// Sampler overrides.
    pub sampling: SamplingOverrides,
    /// Also compute the [`Diagnosis`].
    pub diagnose: bool,
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions {
            split: EvalSplit::Heldout,
            seed: 0,
            success_radius_cm: SUCCESS_RADIUS_CM,
            weights: Weights::Default,
            sampling: SamplingOverrides::default(),
            diagnose: false,
        }
    }
}

/// Evaluates checkpoint (or run directory) `ckpt` on `bank` as `opts` say.
pub fn evaluate(
    bank: &Bank,
    ckpt: &Path,
    device: &Device,
    opts: &EvalOptions,
) -> Result<EvalReport> {
    let success_radius_cm = opts.success_radius_cm;
    if !(success_radius_cm > 0.0 && success_radius_cm.is_finite()) {
        return Err(TrainError::Config(format!(
            "--success-radius-cm must be a positive number, got {success_radius_cm}"
        )));
    }
    let dir = checkpoint::resolve(ckpt)?;
    let (meta, params, ema) = checkpoint::load_eval_policy(&dir, device, opts.weights)?;
    check_fits(bank, &meta.policy, &dir)?;
    let frames = eval_frames(bank, &meta, opts.split)?;
    let spec = meta.train.target_spec();
    spec.check_state(bank.state_dim)?;
    let ddpm = Ddpm::new(meta.train.beta_schedule, meta.train.ddpm_steps);
    let sampling = opts.sampling.apply(meta.train.sampling);
    sampling.validate(match meta.train.generator {
        Generator::Ddpm => Some(&ddpm),
        Generator::Flow => None,
    })?;
    let sampler = ChunkSampler {
        params: &params,
        policy: &meta.policy,
        generator: meta.train.generator,
        ddpm: &ddpm,
        sampling,
        device,
    };
    let (mut orig, mut synth) = (Acc::default(), Acc::default());
    let ctx = FrameEval {
        bank,
        meta: &meta,
        spec: &spec,
        sampler: &sampler,
        device,
        success_radius_cm,
    };
    for &i in &frames {
        ctx.score(i, opts.seed, &mut orig, &mut synth)?;
    }
    let diagnose = match opts.diagnose {
        true => Some(ctx.diagnose(&frames, opts.seed, &orig)?),
        false => None,
    };
    Ok(EvalReport {
        checkpoint: dir.display().to_string(),
        step: meta.step,
        variant: meta.train.variant,
        generator: meta.train.generator,
        split: opts.split,
        frames: frames.len(),
        success_radius_cm,
        weights: if ema { "ema" } else { "raw" },
        sampling,
        original: orig.finish(),
        synthesized: synth.finish(),
        diagnose,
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
    /// The policy's inputs for frame `i`: its original view and, with `synth`, its K
    /// synthesized views — their `cam_from_robot` / `cam_k_from_robot`, the images `[n, C, H, W]`
    /// (with the validity-mask plane when the policy takes one) and the normalized state
    /// `[n, S]`, which each view sees in its own frame when the state is camera-frame.
    fn inputs(&self, i: usize, synth: bool) -> Result<(Vec<[f64; 16]>, Tensor, Option<Tensor>)> {
        let FrameEval {
            bank,
            meta,
            spec,
            device,
            ..
        } = *self;
        let (h, w) = bank.image_size();
        let views = if synth { bank.views() } else { 0 };
        let mut mats = vec![bank.cam_from_robot(i)];
        mats.extend((0..views).map(|k| bank.cam_k_from_robot(i, k)));
        let n = mats.len();
        let ch = meta.policy.image_channels();
        let mut images = Vec::with_capacity(n * ch * h * w);
        push_chw(bank.source_image(i), h, w, &mut images);
        if meta.policy.mask_channel {
            push_mask(None, h, w, &mut images);
        }
        for k in 0..views {
            push_chw(bank.view(i, k), h, w, &mut images);
            if meta.policy.mask_channel {
                push_mask(Some(bank.mask(i, k)), h, w, &mut images);
            }
        }
        let images = Tensor::from_vec(images, (n, ch, h, w), device)?;
        let state = match bank.state(i) {
            Some(s) if meta.policy.state_dim > 0 => {
                let rows: Vec<f32> = mats
                    .iter()
                    .flat_map(|m| meta.normalizer.normalize_state(&spec.view_state(&s, m)))
                    .collect();
                Some(Tensor::from_vec(rows, (n, meta.policy.state_dim), device)?)
            }
            _ => None,
        };
        Ok((mats, images, state))
    }

    /// Samples one chunk per view of frame `i` (original first) and adds their robot-frame
    /// errors to `orig` and `synth`.
    fn score(&self, i: usize, seed: u64, orig: &mut Acc, synth: &mut Acc) -> Result<()> {
        let FrameEval {
            bank,
            meta,
            spec,
            sampler,
            success_radius_cm,
            ..
        } = *self;
        let (mats, images, state) = self.inputs(i, true)?;
        let n = mats.len();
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

/// One probe of `--diagnose`: the policy's clean estimate from pure noise at one time.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct NoiseProbe {
    /// The time probed: `t = 50` (DDPM timestep) or `tau = 0.5` (flow).
    pub time: String,
    /// Mean final-target error of the clean estimate, cm (robot frame, original views).
    pub estimate_cm: f64,
}

/// `eval --diagnose`: is the policy using the image? On the original views of the evaluated
/// frames, at their final chunk position, in the robot frame:
/// - `probes`: the clean estimate Â from pure noise (x ~ N(0, I), unclipped) at t = T/2, 0.7T
///   and T − 1 (flow: τ = 0.5, 0.3, 0), against the expert's final target. A policy that reads
///   the image beats `mean_predictor_cm` there; one that lost its conditioning does not.
/// - `mean_predictor_cm`: the error of always predicting the evaluated frames' mean target.
/// - `sample_spread_cm` vs `target_spread_cm`: RMS distance of the sampled (resp. expert)
///   final positions from their mean; samples far more spread than the targets are noise.
/// - `correlation`: Pearson r between sampled and expert final x, y, z and gripper.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Diagnosis {
    /// Clean estimates from pure noise.
    pub probes: Vec<NoiseProbe>,
    /// Error of the constant mean prediction, cm.
    pub mean_predictor_cm: f64,
    /// Spread of the sampled final positions, cm.
    pub sample_spread_cm: f64,
    /// Spread of the expert's final positions, cm.
    pub target_spread_cm: f64,
    /// Pearson r of sampled vs expert final x, y, z, gripper.
    pub correlation: [f64; 4],
}

impl Diagnosis {
    /// A plain-text table.
    pub fn table(&self) -> String {
        let mut out = String::from("diagnose (original views, final target, robot frame):\n");
        for p in &self.probes {
            out.push_str(&format!(
                "  clean estimate from pure noise at {:<10} {:>8.3} cm\n",
                p.time, p.estimate_cm
            ));
        }
        out.push_str(&format!(
            "  mean predictor                              {:>8.3} cm\n  sample spread {:.3} cm vs target spread {:.3} cm\n  correlation x {:.3}  y {:.3}  z {:.3}  gripper {:.3}\n",
            self.mean_predictor_cm,
            self.sample_spread_cm,
            self.target_spread_cm,
            self.correlation[0],
            self.correlation[1],
            self.correlation[2],
            self.correlation[3]
        ));
        out
    }
}

/// RMS distance (cm) of positions from their mean.
fn spread_cm(points: &[[f64; 3]]) -> f64 {
    let n = points.len().max(1) as f64;
    let mean: [f64; 3] = std::array::from_fn(|j| points.iter().map(|p| p[j]).sum::<f64>() / n);
    let ss: f64 = points
        .iter()
        .map(|p| (0..3).map(|j| (p[j] - mean[j]).powi(2)).sum::<f64>())
        .sum();
    (ss / n).sqrt() * 100.0
}

/// Pearson correlation of two series (0 when either is constant).
pub fn pearson(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len()).max(1) as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let cov: f64 = a.iter().zip(b).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let va: f64 = a.iter().map(|x| (x - ma).powi(2)).sum();
    let vb: f64 = b.iter().map(|y| (y - mb).powi(2)).sum();
    if va <= 0.0 || vb <= 0.0 {
        return 0.0;
    }
    cov / (va * vb).sqrt()
}

impl FrameEval<'_> {
    /// The [`Diagnosis`] over `frames`, with the original views' samples in `orig`.
    fn diagnose(&self, frames: &[usize], seed: u64, orig: &Acc) -> Result<Diagnosis> {
        let probes: Vec<(String, f64)> = match self.sampler.generator {
            Generator::Ddpm => {
                let t = self.sampler.ddpm.steps();
                [t / 2, (7 * t) / 10, t - 1]
                    .iter()
                    .map(|&k| (format!("t = {k}"), k as f64))
                    .collect()
            }
            Generator::Flow => [0.5, 0.3, 0.0]
                .iter()
                .map(|&tau| (format!("tau = {tau}"), tau))
                .collect(),
        };
        let mut errors = vec![0.0; probes.len()];
        let mut truths = Vec::new();
        for &i in frames {
            let (estimates, truth) = self.probe(i, seed, &probes)?;
            for (e, p) in errors.iter_mut().zip(&estimates) {
                *e += pose_errors(p, &truth).0;
            }
            truths.push(truth);
        }
        let n = frames.len().max(1) as f64;
        let mean: [f64; ACTION_DIM] =
            std::array::from_fn(|j| truths.iter().map(|t| t[j]).sum::<f64>() / n);
        let mean_predictor_cm = truths.iter().map(|t| pose_errors(&mean, t).0).sum::<f64>() / n;
        let pos = |v: &[f64; ACTION_DIM]| [v[0], v[1], v[2]];
        let sampled: Vec<[f64; 3]> = orig.finals.iter().map(|(p, _)| pos(p)).collect();
        let expert: Vec<[f64; 3]> = orig.finals.iter().map(|(_, t)| pos(t)).collect();
        let correlation = std::array::from_fn(|k| {
            let j = if k == 3 { 7 } else { k };
            let a: Vec<f64> = orig.finals.iter().map(|(p, _)| p[j]).collect();
            let b: Vec<f64> = orig.finals.iter().map(|(_, t)| t[j]).collect();
            pearson(&a, &b)
        });
        Ok(Diagnosis {
            probes: probes
                .into_iter()
                .zip(errors)
                .map(|((time, _), e)| NoiseProbe {
                    time,
                    estimate_cm: e / n,
                })
                .collect(),
            mean_predictor_cm,
            sample_spread_cm: spread_cm(&sampled),
            target_spread_cm: spread_cm(&expert),
            correlation,
        })
    }

    /// Frame `i`'s original view: the robot-frame final position of the clean estimate from
    /// one pure-noise draw at each probe time, and the expert's final target.
    fn probe(
        &self,
        i: usize,
        seed: u64,
        probes: &[(String, f64)],
    ) -> Result<(Vec<[f64; ACTION_DIM]>, [f64; ACTION_DIM])> {
        let FrameEval {
            bank,
            meta,
            spec,
            sampler,
            device,
            ..
        } = *self;
        let (mats, image, state) = self.inputs(i, false)?;
        let m = mats[0];
        let shape = (1, bank.horizon, ACTION_DIM);
        let mut r = rng_for(seed, rng::DIAGNOSE, i as u64);
        let x = Tensor::from_vec(normals(&mut r, bank.horizon * ACTION_DIM), shape, device)?;
        let valid = valid_mask(bank, i);
        let last = valid.iter().rposition(|&ok| ok > 0.0).unwrap_or(0);
        let mut out = Vec::new();
        for (_, time) in probes {
            let clean = match sampler.generator {
                Generator::Ddpm => {
                    let t = *time as usize;
                    let tt =
                        Tensor::from_vec(vec![t as f32 / sampler.ddpm.steps() as f32], 1, device)?;
                    let eps = forward(
                        sampler.params,
                        sampler.policy,
                        &image,
                        state.as_ref(),
                        &tt,
                        &x,
                    )?;
                    let (a, s) = sampler.ddpm.alpha_sigma(t);
                    ((&x - (eps * s)?)? / a)?
                }
                Generator::Flow => {
                    let tt = Tensor::from_vec(vec![*time as f32], 1, device)?;
                    let u = forward(
                        sampler.params,
                        sampler.policy,
                        &image,
                        state.as_ref(),
                        &tt,
                        &x,
                    )?;
                    (&x + (u * (1.0 - time))?)?
                }
            };
            let robot = psi(&clean, &meta.normalizer, &spec.view_matrix(&m), spec.repr)?
                .to_dtype(candle_core::DType::F64)?
                .flatten_all()?
                .to_vec1::<f64>()?;
            let mut pred: Vec<[f64; ACTION_DIM]> = robot
                .chunks_exact(ACTION_DIM)
                .map(|c| std::array::from_fn(|j| c[j]))
                .collect();
            if spec.repr == ActionRepr::Delta {
                pred = delta_to_absolute(&pred, &pose_state(bank, i)?);
            }
            out.push(pred[last.min(pred.len() - 1)]);
        }
        let truth = bank.actions(i)[last];
        Ok((out, truth))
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
    /// Clipping, spacing and step count.
    pub sampling: SamplingConfig,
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
                // DDIM (η = 0): x ← √ᾱ_prev·Â + √(1 − ᾱ_prev)·ε̂, ᾱ_prev = 1 after the last step;
                // with clip_sample Â is clipped to ±range first and ε̂ kept (diffusers' DDIM with
                // `use_clipped_model_output=False`).
                let sc = &self.sampling;
                let ts = sc
                    .ddim_spacing
                    .timesteps(self.ddpm.steps(), sc.inference_steps);
                for (j, &t) in ts.iter().enumerate() {
                    let eps = forward(
                        self.params,
                        self.policy,
                        images,
                        state,
                        &time(t as f64 / self.ddpm.steps() as f64)?,
                        &x,
                    )?;
                    let clean = self.clean_estimate(&x, &eps, t)?;
                    let ab_prev = self.ddpm.alpha_cumprod_prev(ts.get(j + 1).copied());
                    x = ((clean * ab_prev.sqrt())? + (eps * (1.0 - ab_prev).sqrt())?)?;
                }
            }
            Generator::Flow => {
                let taus = flow::euler_taus(self.sampling.inference_steps);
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

impl ChunkSampler<'_> {
    /// The DDIM clean estimate Â = (x − σ_t ε̂)/α_t, clipped to ±range when `clip_sample`.
    pub fn clean_estimate(&self, x: &Tensor, eps: &Tensor, t: usize) -> Result<Tensor> {
        let (a, s) = self.ddpm.alpha_sigma(t);
        let clean = ((x - (eps * s)?)? / a)?;
        Ok(match self.sampling.clip_sample {
            true => clean.clamp(-self.sampling.clip_range, self.sampling.clip_range)?,
            false => clean,
        })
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
    /// Each chunk's final translation error, cm.
    final_errors: Vec<f64>,
    /// Each chunk's final predicted and expert positions (for `--diagnose`).
    finals: Vec<([f64; ACTION_DIM], [f64; ACTION_DIM])>,
}

/// The nearest-rank `q`-quantile (⌈q·n⌉-th smallest) of `v`; 0 when empty.
pub fn quantile(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let rank = ((q * s.len() as f64).ceil() as usize).clamp(1, s.len());
    s[rank - 1]
}

/// The median of `v` (the mean of the two middle values for an even count); 0 when empty.
pub fn median(v: &[f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let m = s.len() / 2;
    if s.len() % 2 == 1 {
        s[m]
    } else {
        0.5 * (s[m - 1] + s[m])
    }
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
        self.final_errors.push(cm);
        self.finals.push((*p, *t));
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
            final_translation_cm_median: median(&self.final_errors),
            final_translation_cm_p90: quantile(&self.final_errors, 0.9),
            final_rotation_deg: self.final_r / c,
            success_rate: self.successes as f64 / c,
            chunks: self.chunks,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::Params;
    use crate::recipe::DdimSpacing;
    use crate::schedule::BetaSchedule;

    fn sampler_parts() -> Result<(PolicyConfig, Params, Ddpm)> {
        let policy = PolicyConfig::new(8, 8, 0, 2);
        let params = Params::init(&policy, 3, &Device::Cpu)?;
        Ok((policy, params, Ddpm::new(BetaSchedule::Cosine, 100)))
    }

    #[test]
    fn clipping_bounds_the_clean_estimate() -> Result<()> {
        let (policy, params, ddpm) = sampler_parts()?;
        let mut s = ChunkSampler {
            params: &params,
            policy: &policy,
            generator: Generator::Ddpm,
            ddpm: &ddpm,
            sampling: SamplingConfig::default(),
            device: &Device::Cpu,
        };
        let x = Tensor::from_vec(vec![0.5f32; 16], (1, 2, 8), &Device::Cpu)?;
        let eps = Tensor::from_vec(vec![-3.0f32; 16], (1, 2, 8), &Device::Cpu)?;
        let clipped = s.clean_estimate(&x, &eps, 99)?.abs()?.max_all()?;
        assert!(clipped.to_scalar::<f32>()? <= 1.0);
        s.sampling.clip_sample = false;
        let raw = s.clean_estimate(&x, &eps, 99)?.abs()?.max_all()?;
        assert!(raw.to_scalar::<f32>()? > 100.0, "σ/α at t = 99 is ~2000");
        Ok(())
    }

    #[test]
    fn a_100_step_trailing_ddim_run_stays_finite_and_in_range() -> Result<()> {
        let (policy, params, ddpm) = sampler_parts()?;
        let sampling = SamplingConfig {
            ddim_spacing: DdimSpacing::Trailing,
            inference_steps: 100,
            ..SamplingConfig::default()
        };
        sampling.validate(Some(&ddpm))?;
        let s = ChunkSampler {
            params: &params,
            policy: &policy,
            generator: Generator::Ddpm,
            ddpm: &ddpm,
            sampling,
            device: &Device::Cpu,
        };
        let images = Tensor::from_vec(
            (0..4 * 3 * 64).map(|i| (i % 7) as f32 / 7.0).collect(),
            (4, 3, 8, 8),
            &Device::Cpu,
        )?;
        let mut r = rng_for(0, rng::EVAL, 0);
        let out = s
            .sample(&images, None, &mut r)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        assert!(
            out.iter().all(|v| v.is_finite() && v.abs() <= 1.0 + 1e-6),
            "{out:?}"
        );
        Ok(())
    }

    #[test]
    fn median_and_p90_are_nearest_rank() {
        let v: Vec<f64> = (1..=10).map(f64::from).collect();
        assert_eq!(median(&v), 5.5);
        assert_eq!(quantile(&v, 0.9), 9.0);
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(quantile(&[], 0.9), 0.0);
        assert!((pearson(&[1.0, 2.0, 3.0], &[2.0, 4.0, 6.5]) - 0.9986).abs() < 1e-3);
        assert_eq!(pearson(&[1.0, 1.0], &[1.0, 2.0]), 0.0);
    }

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

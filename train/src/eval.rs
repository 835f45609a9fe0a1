//! Open-loop evaluation: sample a chunk for each frame's original view and each synthesized
//! view (DDIM with 10 steps, or 10 Euler steps of the flow), map it to the robot frame with Ψ,
//! and compare with the bank's robot-frame targets at every valid position: translation error
//! ‖p̂ − p‖ in cm, rotation error 2·acos(|⟨q̂, q⟩|) in degrees, gripper error |ĝ − g|. Delta
//! chunks are integrated from the state first, so errors are always of absolute poses.

use crate::actions::{ACTION_DIM, ActionRepr, delta_to_absolute};
use crate::bank::Bank;
use crate::checkpoint::{self, BankInfo};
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

/// Mean errors over valid positions.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ErrorStats {
    pub translation_cm: f64,
    pub rotation_deg: f64,
    pub gripper: f64,
    /// Chunk positions averaged over.
    pub positions: usize,
}

/// The evaluation of one checkpoint.
#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    pub checkpoint: String,
    pub step: u64,
    pub variant: crate::config::Variant,
    pub generator: Generator,
    pub split: EvalSplit,
    pub frames: usize,
    pub original: ErrorStats,
    pub synthesized: ErrorStats,
}

impl EvalReport {
    /// A plain-text table.
    pub fn table(&self) -> String {
        let row = |name: &str, s: &ErrorStats| {
            format!(
                "{name:<12} {:>14.3} {:>14.3} {:>9.4} {:>10}\n",
                s.translation_cm, s.rotation_deg, s.gripper, s.positions
            )
        };
        format!(
            "checkpoint {} (step {}, {}, {:?}), {} {:?} frames\n{:<12} {:>14} {:>14} {:>9} {:>10}\n{}{}",
            self.checkpoint,
            self.step,
            serde_json::to_string(&self.variant)
                .unwrap_or_default()
                .trim_matches('"'),
            self.generator,
            self.frames,
            self.split,
            "views",
            "translation_cm",
            "rotation_deg",
            "gripper",
            "positions",
            row("original", &self.original),
            row("synthesized", &self.synthesized),
        )
    }
}

/// Evaluates checkpoint (or run directory) `ckpt` on `bank`; `seed` keys the sampling noise.
pub fn evaluate(
    bank: &Bank,
    ckpt: &Path,
    device: &Device,
    split: EvalSplit,
    seed: u64,
) -> Result<EvalReport> {
    let dir = checkpoint::resolve(ckpt)?;
    let (meta, params) = checkpoint::load_policy(&dir, device)?;
    let (h, w) = bank.image_size();
    let want = PolicyConfig {
        height: h,
        width: w,
        state_dim: bank.state_dim.unwrap_or(0),
        horizon: bank.horizon,
        ..meta.policy.clone()
    };
    if want != meta.policy {
        return Err(TrainError::Checkpoint {
            msg: format!(
                "the model takes {}x{} images, state {}, T {}; the bank has {w}x{h}, state {}, T {}",
                meta.policy.width,
                meta.policy.height,
                meta.policy.state_dim,
                meta.policy.horizon,
                want.state_dim,
                want.horizon
            ),
            path: dir,
        });
    }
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
    let spec = TargetSpec {
        frame: meta.train.variant.frame(),
        repr: meta.train.actions,
    };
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
                let s = meta.normalizer.normalize_state(&s);
                Some(Tensor::from_vec(
                    s.repeat(n),
                    (n, meta.policy.state_dim),
                    device,
                )?)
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
            let acc = if v == 0 { &mut orig } else { &mut synth };
            for ((p, t), ok) in pred.iter().zip(&truth).zip(&valid) {
                if *ok > 0.0 {
                    acc.add(p, t);
                }
            }
        }
    }
    Ok(EvalReport {
        checkpoint: dir.display().to_string(),
        step: meta.step,
        variant: meta.train.variant,
        generator: meta.train.generator,
        split,
        frames: frames.len(),
        original: orig.finish(),
        synthesized: synth.finish(),
    })
}

/// Draws normalized chunks from the policy.
pub struct ChunkSampler<'a> {
    pub params: &'a Params,
    pub policy: &'a PolicyConfig,
    pub generator: Generator,
    pub ddpm: &'a Ddpm,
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

#[derive(Default)]
struct Acc {
    t: f64,
    r: f64,
    g: f64,
    n: usize,
}

impl Acc {
    fn add(&mut self, p: &[f64; ACTION_DIM], t: &[f64; ACTION_DIM]) {
        self.t += (0..3).map(|j| (p[j] - t[j]).powi(2)).sum::<f64>().sqrt() * 100.0;
        let nq = |a: &[f64; ACTION_DIM]| (3..7).map(|j| a[j] * a[j]).sum::<f64>().sqrt().max(1e-12);
        let dot = (3..7).map(|j| p[j] * t[j]).sum::<f64>().abs() / (nq(p) * nq(t));
        self.r += 2.0 * dot.min(1.0).acos().to_degrees();
        self.g += (p[7] - t[7]).abs();
        self.n += 1;
    }
    fn finish(&self) -> ErrorStats {
        let n = self.n.max(1) as f64;
        ErrorStats {
            translation_cm: self.t / n,
            rotation_deg: self.r / n,
            gripper: self.g / n,
            positions: self.n,
        }
    }
}

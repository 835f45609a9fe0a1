//! [`evaluate`]: load a checkpoint, check that it fits the bank, sample every frame's views and
//! sum their errors.

use super::diagnose::diagnose;
use super::frame::FrameEval;
use super::options::{EvalOptions, EvalSplit};
use super::report::EvalReport;
use super::stats::ErrorSums;
use crate::bank::Bank;
use crate::checkpoint::{self, BankInfo, CheckpointMeta};
use crate::config::Generator;
use crate::data::valid_mask;
use crate::error::{Result, TrainError};
use crate::inference::ChunkSampler;
use crate::model::PolicyConfig;
use crate::rng::{self, rng_for};
use crate::schedule::Ddpm;
use candle_core::Device;
use std::path::Path;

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
    let (mut orig, mut synth) = (ErrorSums::default(), ErrorSums::default());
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
    let diagnosis = match opts.diagnose {
        true => Some(diagnose(&ctx, &frames, opts.seed, &orig)?),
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
        diagnose: diagnosis,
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

impl FrameEval<'_> {
    /// Samples one chunk per view of frame `i` (original first) and adds their robot-frame
    /// errors to `orig` and `synth`.
    fn score(
        &self,
        i: usize,
        seed: u64,
        orig: &mut ErrorSums,
        synth: &mut ErrorSums,
    ) -> Result<()> {
        let (mats, images, state) = self.inputs(i, true)?;
        let mut r = rng_for(seed, rng::EVAL, i as u64);
        let chunk = self.sampler.sample(&images, state.as_ref(), &mut r)?;
        let truth = self.bank.actions(i);
        let valid = valid_mask(self.bank, i);
        for (v, pred) in self.robot_positions(i, &chunk, &mats)?.iter().enumerate() {
            let sums = if v == 0 { &mut *orig } else { &mut *synth };
            for ((p, t), ok) in pred.iter().zip(&truth).zip(&valid) {
                if *ok > 0.0 {
                    sums.add(p, t);
                }
            }
            if let Some(last) = valid.iter().rposition(|&ok| ok > 0.0) {
                sums.add_final(&pred[last], &truth[last], self.success_radius_cm);
            }
        }
        Ok(())
    }
}

//! One OC-VLA++ training step and the state that carries across steps.
//!
//! Per pair: one generative time for both views (DDPM t ~ U{0..T−1}, or flow τ ~ Beta(1.5, 1)),
//! independent noise per view, the same network on each view, the generative MSE on each view's
//! own target, and — when λ_eq > 0 — the equivariance loss between the robot-frame recoveries
//! Ψ_c(Â^c) (stop-gradient inside the loss) and Ψ_{c′}(Â^{c′}).

use crate::actions::{ACTION_DIM, FrameChange, apply_changes};
use crate::bank::Bank;
use crate::config::{Generator, TrainConfig};
use crate::data::{Normalizer, Split, ViewSet};
use crate::error::Result;
use crate::loader::{BatchMaker, HostBatch, Loader};
use crate::model::{Params, PolicyConfig, forward};
use crate::objectives::{self, masked_mse, scalar, unit_quat};
use crate::optim::{AdamW, learning_rate};
use crate::rng::{self, normals, rng_for};
use crate::sampler::Sampler;
use crate::schedule::Ddpm;
use candle_core::{Device, Tensor};
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// The loss terms of one step (as written to `log.jsonl`); `None` where a term is not computed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepLog {
    /// 1-based step number.
    pub step: u64,
    /// Learning rate the step used.
    pub lr: f64,
    /// Total loss `gen_c + λ_syn·gen_s + λ_eq·eq`.
    pub loss: f64,
    /// Generative loss of the original view.
    pub gen_c: f64,
    /// Generative loss of the synthesized view (before λ_syn).
    pub gen_s: Option<f64>,
    /// Equivariance loss (before λ_eq): `eq_p + eq_r + eq_g`.
    pub eq: Option<f64>,
    /// Translation term of the equivariance loss, λ_p-weighted.
    pub eq_p: Option<f64>,
    /// Rotation term of the equivariance loss, λ_R-weighted.
    pub eq_r: Option<f64>,
    /// Gripper term of the equivariance loss, λ_g-weighted.
    pub eq_g: Option<f64>,
    /// Wall time of the step (loader wait excluded), milliseconds.
    pub step_ms: f64,
}

/// Model, optimizer, data pipeline and step counter of a run.
pub struct Trainer {
    /// The run's training settings.
    pub cfg: TrainConfig,
    /// The policy's shapes.
    pub policy: PolicyConfig,
    /// The trainable parameters.
    pub params: Params,
    /// The optimizer and its moments.
    pub opt: AdamW,
    /// The EMA of the weights (`--ema`), updated after every optimizer step.
    pub ema: Option<Params>,
    /// Normalization statistics fit on the training frames.
    pub norm: Normalizer,
    /// Training and held-out frames.
    pub split: Split,
    /// The DDPM schedule (unused by flow matching).
    pub ddpm: Ddpm,
    /// Batch maker shared with the loader's workers.
    pub maker: Arc<BatchMaker>,
    /// Device of the parameters and batches.
    pub device: Device,
    /// Steps done.
    pub step: u64,
}

impl Trainer {
    /// A fresh run: split, normalization fit on the training frames, seeded initialisation.
    pub fn new(bank: Arc<Bank>, cfg: TrainConfig, device: Device) -> Result<Trainer> {
        cfg.validate()?;
        let split = Split::new(&bank, cfg.holdout)?;
        let spec = cfg.target_spec();
        spec.check_state(bank.state_dim)?;
        let views = if cfg.trains_on_synth_views() {
            ViewSet::All
        } else {
            ViewSet::Original
        };
        let norm = Normalizer::fit_with(&bank, &split.train, &spec, cfg.normalization, views)?;
        let (h, w) = bank.image_size();
        let policy = PolicyConfig {
            pool: cfg.pool,
            film: cfg.film,
            coord_channels: cfg.coord_channels,
            mask_channel: cfg.mask_channel,
            ..PolicyConfig::new(h, w, bank.state_dim.unwrap_or(0), bank.horizon)
        };
        let params = Params::init(&policy, cfg.seed, &device)?;
        let opt = AdamW::new(cfg.adamw, &params)?;
        let ema = match cfg.ema.enabled {
            true => Some(params.deep_copy()?),
            false => None,
        };
        Self::assemble(
            bank,
            cfg,
            policy,
            (params, ema),
            opt,
            norm,
            split,
            device,
            0,
        )
    }

    /// Wires the parts together (also used when resuming from a checkpoint).
    #[allow(clippy::too_many_arguments)]
    pub fn assemble(
        bank: Arc<Bank>,
        cfg: TrainConfig,
        policy: PolicyConfig,
        (params, ema): (Params, Option<Params>),
        opt: AdamW,
        norm: Normalizer,
        split: Split,
        device: Device,
        step: u64,
    ) -> Result<Trainer> {
        let spec = cfg.target_spec();
        let sampler = Sampler::new(split.train.clone(), cfg.batch, bank.views(), cfg.seed)?;
        let maker = Arc::new(BatchMaker {
            bank,
            sampler,
            spec,
            norm: norm.clone(),
            mask_channel: policy.mask_channel,
            hole_augment: crate::loader::HoleAugment {
                p: cfg.hole_augment,
                seed: cfg.seed,
            },
        });
        let ddpm = Ddpm::new(cfg.beta_schedule, cfg.ddpm_steps);
        Ok(Trainer {
            cfg,
            policy,
            params,
            opt,
            ema,
            norm,
            split,
            ddpm,
            maker,
            device,
            step,
        })
    }

    /// Warm-up length: `--warmup-steps` capped at 10 % of the run (checkpoints from before
    /// the setting: one epoch of the training frames).
    pub fn warmup_steps(&self) -> u64 {
        match self.cfg.warmup_steps {
            Some(w) => crate::recipe::warmup_steps(w, self.cfg.steps),
            None => self.maker.sampler.steps_per_epoch() as u64,
        }
    }

    /// A loader positioned at the next step's batch.
    pub fn loader(&self, workers: usize, prefetch: usize) -> Loader {
        Loader::new(Arc::clone(&self.maker), self.step, workers, prefetch)
    }

    /// Runs one optimizer step on `hb` (which must be batch `self.step` of the sampler).
    pub fn train_step(&mut self, hb: &HostBatch) -> Result<StepLog> {
        let started = std::time::Instant::now();
        let lr = learning_rate(self.step, self.cfg.steps, self.warmup_steps(), self.cfg.lr);
        let (total, mut log) = self.losses(hb, self.step)?;
        let grads = total.backward()?;
        self.opt.step(&self.params, &grads, lr)?;
        self.step += 1;
        if let Some(ema) = &self.ema {
            ema.ema_update(&self.params, self.cfg.ema.decay(self.step))?;
        }
        log.step = self.step;
        log.lr = lr;
        log.step_ms = started.elapsed().as_secs_f64() * 1e3;
        Ok(log)
    }

    /// The total loss of batch `hb` at step index `step` (its noise stream) and its terms.
    pub fn losses(&self, hb: &HostBatch, step: u64) -> Result<(Tensor, StepLog)> {
        let dev = &self.device;
        let b = hb.items.len();
        let t = hb.horizon;
        let chunk = (b, t, ACTION_DIM);
        let state = |v: &[f32]| -> Result<Option<Tensor>> {
            Ok(match self.policy.state_dim {
                0 => None,
                s => Some(Tensor::from_slice(v, (b, s), dev)?),
            })
        };
        let (state_c, state_s) = (state(&hb.state)?, state(&hb.state_s)?);
        let valid = Tensor::from_slice(&hb.valid, (b, t), dev)?;
        let tgt_c = Tensor::from_slice(&hb.target_c, chunk, dev)?;
        let tgt_s = Tensor::from_slice(&hb.target_s, chunk, dev)?;
        // The generative time, shared by both views; then independent noise per view.
        let mut r = rng_for(self.cfg.seed, rng::NOISE, step);
        let times = self.sample_times(&mut r, b);
        let noise_c = Tensor::from_vec(normals(&mut r, b * t * ACTION_DIM), chunk, dev)?;
        let noise_s = Tensor::from_vec(normals(&mut r, b * t * ACTION_DIM), chunk, dev)?;
        let paired = self.cfg.uses_synth();
        let (x_c, target_c) = self.noisy(&tgt_c, &noise_c, &times)?;
        let (x_s, target_s) = match paired {
            true => {
                let (x, t) = self.noisy(&tgt_s, &noise_s, &times)?;
                (Some(x), Some(t))
            }
            false => (None, None),
        };
        let pred = self.predict(hb, (&x_c, x_s.as_ref()), (&state_c, &state_s), &times)?;
        let pred_c = pred.narrow(0, 0, b)?;
        let gen_c = masked_mse(&pred_c, &target_c, &valid)?;
        let clean_c = self.recover(&x_c, &pred_c, &times)?;
        let mut total = gen_c.clone();
        let mut log = StepLog {
            step: step + 1,
            lr: 0.0,
            loss: 0.0,
            gen_c: scalar(&gen_c)?,
            gen_s: None,
            eq: None,
            eq_p: None,
            eq_r: None,
            eq_g: None,
            step_ms: 0.0,
        };
        if self.cfg.uses_synth() {
            let (Some(x_s), Some(target_s)) = (&x_s, &target_s) else {
                return Err(crate::TrainError::Config(
                    "paired step without its view".into(),
                ));
            };
            let pred_s = pred.narrow(0, b, b)?;
            let gen_s = masked_mse(&pred_s, target_s, &valid)?;
            let clean_s = self.recover(x_s, &pred_s, &times)?;
            total = (total + (&gen_s * self.cfg.lambda_syn)?)?;
            log.gen_s = Some(scalar(&gen_s)?);
            if self.cfg.lambda_eq != 0.0 {
                let terms = self.eq_terms(hb, (&clean_c, &clean_s), &valid, &times)?;
                total = (total + (&terms.total * self.cfg.lambda_eq)?)?;
                log.eq = Some(scalar(&terms.total)?);
                log.eq_p = Some(scalar(&terms.p)?);
                log.eq_r = Some(scalar(&terms.r)?);
                log.eq_g = Some(scalar(&terms.g)?);
            }
        }
        log.loss = scalar(&total)?;
        Ok((total, log))
    }

    /// The network's prediction for the original views (`x_c`) and, when the step is paired,
    /// the synthesized ones (`x_s`): both as one batch of 2B (the same network; fewer, larger
    /// kernels), rows 0..B original and B..2B synthesized — the same arithmetic as two passes.
    fn predict(
        &self,
        hb: &HostBatch,
        (x_c, x_s): (&Tensor, Option<&Tensor>),
        (state_c, state_s): (&Option<Tensor>, &Option<Tensor>),
        times: &Times,
    ) -> Result<Tensor> {
        let dev = &self.device;
        let (b, h, w) = (hb.items.len(), hb.height, hb.width);
        let img = |v: &[f32]| Tensor::from_slice(v, (b, self.policy.image_channels(), h, w), dev);
        let model_time = times.model_time(dev)?;
        let Some(x_s) = x_s else {
            let image = img(&hb.image_c)?;
            return forward(
                &self.params,
                &self.policy,
                &image,
                state_c.as_ref(),
                &model_time,
                x_c,
            );
        };
        let images = Tensor::cat(&[&img(&hb.image_c)?, &img(&hb.image_s)?], 0)?;
        let states = match (state_c, state_s) {
            (Some(a), Some(c)) => Some(Tensor::cat(&[a, c], 0)?),
            _ => None,
        };
        forward(
            &self.params,
            &self.policy,
            &images,
            states.as_ref(),
            &Tensor::cat(&[&model_time, &model_time], 0)?,
            &Tensor::cat(&[x_c, x_s], 0)?,
        )
    }

    /// L_eq between the two views' robot-frame recoveries, with `--eq-weighting` and
    /// `--eq-gripper-cap`.
    fn eq_terms(
        &self,
        hb: &HostBatch,
        (clean_c, clean_s): (&Tensor, &Tensor),
        valid: &Tensor,
        times: &Times,
    ) -> Result<objectives::EquivarianceTerms> {
        let robot_c = self.psi(clean_c, &hb.psi_c)?;
        let robot_s = self.psi(clean_s, &hb.psi_s)?;
        let weights = self.eq_weights(times, &self.device)?;
        Ok(objectives::equivariance_terms_weighted(
            &robot_c,
            &robot_s,
            valid,
            &self.cfg.equivariance,
            weights.as_ref(),
            self.cfg.eq_gripper_cap,
        )?)
    }

    fn sample_times(&self, r: &mut impl Rng, b: usize) -> Times {
        match self.cfg.generator {
            Generator::Ddpm => {
                let ts: Vec<usize> = (0..b)
                    .map(|_| r.random_range(0..self.ddpm.steps()))
                    .collect();
                Times::Ddpm(ts, self.ddpm.steps())
            }
            Generator::Flow => Times::Flow(
                (0..b)
                    .map(|_| self.cfg.flow_time.tau_from_uniform(r.random::<f64>()))
                    .collect(),
            ),
        }
    }

    /// `(x_τ, regression target)`: ε for DDPM, `U = A − Z` for flow.
    fn noisy(&self, a: &Tensor, noise: &Tensor, times: &Times) -> Result<(Tensor, Tensor)> {
        let dev = a.device();
        Ok(match times {
            Times::Ddpm(ts, _) => {
                let (al, si) = self.ddpm_coefs(ts, dev)?;
                (objectives::noise_ddpm(a, noise, &al, &si)?, noise.clone())
            }
            Times::Flow(taus) => {
                let tau = Tensor::from_slice(taus, taus.len(), dev)?;
                (objectives::noise_flow(a, noise, &tau)?, (a - noise)?)
            }
        })
    }

    /// The differentiable clean-action estimate Â of a branch.
    fn recover(&self, x: &Tensor, pred: &Tensor, times: &Times) -> Result<Tensor> {
        let dev = x.device();
        Ok(match times {
            Times::Ddpm(ts, _) => {
                let (al, si) = self.ddpm_coefs(ts, dev)?;
                objectives::recover_clean_ddpm(x, pred, &al, &si)?
            }
            Times::Flow(taus) => objectives::recover_clean_flow(
                x,
                pred,
                &Tensor::from_slice(taus, taus.len(), dev)?,
            )?,
        })
    }

    /// Per-sample L_eq weights `[B]` (`--eq-weighting`; `None` when every weight is 1).
    fn eq_weights(&self, times: &Times, dev: &Device) -> Result<Option<Tensor>> {
        Ok(match (times, self.cfg.eq_weighting) {
            (_, crate::recipe::EqWeighting::None) | (Times::Flow(_), _) => None,
            (Times::Ddpm(ts, _), w) => {
                let v: Vec<f32> = ts.iter().map(|&t| w.weight(&self.ddpm, t) as f32).collect();
                Some(Tensor::from_vec(v, ts.len(), dev)?)
            }
        })
    }

    fn ddpm_coefs(&self, ts: &[usize], dev: &Device) -> Result<(Tensor, Tensor)> {
        let (al, si): (Vec<f64>, Vec<f64>) = ts.iter().map(|&t| self.ddpm.alpha_sigma(t)).unzip();
        Ok((
            Tensor::from_vec(al, ts.len(), dev)?,
            Tensor::from_vec(si, ts.len(), dev)?,
        ))
    }

    /// Ψ_v: un-normalize, renormalize the quaternion, map back to the robot frame with the
    /// views' matrices (`[B, 16]` row-major).
    pub fn psi(&self, chunk: &Tensor, mats: &[f64]) -> Result<Tensor> {
        psi(chunk, &self.norm, mats, self.cfg.actions)
    }
}

/// Ψ (see [`Trainer::psi`]) for any normalizer and representation.
pub fn psi(
    chunk: &Tensor,
    norm: &Normalizer,
    mats: &[f64],
    repr: crate::actions::ActionRepr,
) -> Result<Tensor> {
    let dev = chunk.device();
    let dt = chunk.dtype();
    let std = Tensor::new(&norm.action_std, dev)?
        .to_dtype(dt)?
        .reshape((1, 1, ACTION_DIM))?;
    let mean = Tensor::new(&norm.action_mean, dev)?
        .to_dtype(dt)?
        .reshape((1, 1, ACTION_DIM))?;
    let un = chunk.broadcast_mul(&std)?.broadcast_add(&mean)?;
    let q = unit_quat(&un.narrow(2, 3, 4)?)?;
    let un = Tensor::cat(&[&un.narrow(2, 0, 3)?, &q, &un.narrow(2, 7, 1)?], 2)?;
    let changes: Vec<FrameChange> = mats
        .chunks_exact(16)
        .map(|m| FrameChange::camera_to_robot(&std::array::from_fn(|j| m[j]), repr))
        .collect();
    Ok(apply_changes(&un, &changes)?)
}

/// The sampled generative times of a batch.
pub enum Times {
    /// Timesteps and the schedule's T.
    Ddpm(Vec<usize>, usize),
    Flow(Vec<f64>),
}

impl Times {
    /// The model's time input in [0, 1]: t/T for DDPM, τ for flow.
    pub fn model_time(&self, dev: &Device) -> Result<Tensor> {
        let v: Vec<f32> = match self {
            Times::Ddpm(ts, n) => ts.iter().map(|&t| t as f32 / *n as f32).collect(),
            Times::Flow(taus) => taus.iter().map(|&t| t as f32).collect(),
        };
        let n = v.len();
        Ok(Tensor::from_vec(v, n, dev)?)
    }
}

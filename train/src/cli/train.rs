//! `viewbank-train train`.

use anyhow::Context;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use std::io::IsTerminal;
use std::path::PathBuf;
use viewbank_train::actions::ActionRepr;
use viewbank_train::config::{Generator, TrainConfig, Variant};
use viewbank_train::data::TargetFrame;
use viewbank_train::model::Pool;
use viewbank_train::recipe::{DdimSpacing, EqWeighting, FlowTime, Normalization};
use viewbank_train::run::{RunOptions, train};
use viewbank_train::schedule::BetaSchedule;

/// Train the reference policy on a bank.
///
/// Example: `viewbank-train train --bank bank --variant oc-vla++ --generator ddpm --steps 200
/// --batch 8 --lr 1e-3 --out runs/ocvla`. Writes RUN/log.jsonl (one JSON object per step with
/// every loss term), RUN/step-NNNNNNNN/ checkpoints and RUN/latest. Rerun the same command
/// with --resume to continue an interrupted run exactly.
#[derive(Args, Debug)]
pub struct TrainArgs {
    /// The bank directory (with index.json).
    #[arg(long)]
    bank: PathBuf,
    /// The run directory.
    #[arg(long)]
    out: PathBuf,
    /// robot-frame, oc-vla, oc-vla+synth, oc-vla+equiv or oc-vla++.
    #[arg(long, default_value = "oc-vla++")]
    variant: Variant,
    /// ddpm (predicts ε) or flow (predicts the velocity).
    #[arg(long, default_value = "ddpm")]
    generator: Generator,
    /// Optimizer steps in total.
    #[arg(long, default_value_t = 1000)]
    steps: u64,
    /// Pairs (original + synthesized view) per batch.
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Peak learning rate (after --warmup-steps of linear warm-up; cosine to 1% of it).
    #[arg(long, default_value_t = 1e-4)]
    lr: f64,
    /// Linear warm-up of the learning rate, steps (at most 10 % of --steps is used).
    #[arg(long, default_value_t = viewbank_train::config::DEFAULT_WARMUP_STEPS)]
    warmup_steps: u64,
    /// Target and state normalization: minmax (to [−1, 1], over the views the variant trains
    /// on) or zscore.
    #[arg(long, default_value = "minmax")]
    normalization: Normalization,
    /// DDIM: clip the clean estimate to ±1 (normalized units) at every step: true or false.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    clip_sample: bool,
    /// DDIM timestep spacing: leading, trailing or linspace (diffusers' names).
    #[arg(long, default_value = "leading")]
    ddim_spacing: DdimSpacing,
    /// Inference steps (DDIM steps, 1..=T; or flow Euler steps), recorded for eval.
    #[arg(long, default_value_t = viewbank_train::schedule::INFERENCE_STEPS)]
    inference_steps: usize,
    /// Keep an EMA of the weights (Diffusion Policy's schedule) and evaluate it: true or false.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    ema: bool,
    /// Per-sample weight of L_eq on DDPM recoveries: none (the paper), alpha-bar (ᾱ_t) or
    /// snr-cap (min(SNR, 5)/5). Default: alpha-bar for ddpm, none for flow.
    #[arg(long)]
    eq_weighting: Option<EqWeighting>,
    /// Cap κ_g of L_eq's per-position gripper term (default: none, the paper).
    #[arg(long)]
    eq_gripper_cap: Option<f64>,
    /// Flow time distribution: paper (τ ~ Beta(1.5, 1), weight at the clean end) or pi0 (the
    /// same on the noise-side time, weight at the noisy end).
    #[arg(long, default_value = "paper")]
    flow_time: FlowTime,
    /// Seed of the initialisation, sampler, views and noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// absolute (end-effector targets) or delta (motion per step).
    #[arg(long, default_value = "absolute")]
    actions: ActionRepr,
    /// DDPM ᾱ schedule: cosine or linear.
    #[arg(long, default_value = "cosine")]
    beta_schedule: BetaSchedule,
    /// DDPM training timesteps.
    #[arg(long, default_value_t = 100)]
    ddpm_steps: usize,
    /// Frame of the state's end-effector pose (position + quaternion; gripper unchanged): auto
    /// (the variant's target frame: the observing camera's for oc-vla*, the robot's for
    /// robot-frame), camera or robot.
    #[arg(long, default_value = "auto")]
    state_frame: StateFrameArg,
    /// Image feature pooling: avg (global average) or spatial-softmax (expected x, y per channel).
    #[arg(long, default_value = "avg")]
    pool: Pool,
    /// FiLM-condition the visual features on (time, state): true or false (off by default: it
    /// made the evidence pilot worse, docs/TRAINING.md).
    #[arg(long, default_value_t = false, action = clap::ArgAction::Set)]
    film: bool,
    /// Append x, y coordinate channels to the input image: true or false (off by default: they
    /// made the evidence pilot worse, docs/TRAINING.md).
    #[arg(long, default_value_t = false, action = clap::ArgAction::Set)]
    coord_channels: bool,
    /// Give the policy each view's validity mask as a 4th input channel.
    #[arg(long)]
    mask_channel: bool,
    /// With probability P, an item's original view gets the holes of a synthesized view drawn
    /// from the whole bank: its pixels outside that view's mask black (or filled as the bank's
    /// --fill-holes filled its views), and with --mask-channel that mask as its mask plane, so
    /// that holes stop telling real views from synthesized ones (0 = off).
    #[arg(long, value_name = "P", default_value_t = 0.0)]
    hole_augment: f64,
    /// Fraction of episodes held out for eval (the last ones by name).
    #[arg(long, default_value_t = 0.2)]
    holdout: f64,
    /// λ_syn, weight of the synthesized view's generative loss (default: the variant's).
    #[arg(long)]
    lambda_syn: Option<f64>,
    /// λ_eq, weight of the equivariance loss (default: the variant's).
    #[arg(long)]
    lambda_eq: Option<f64>,
    /// λ_p, translation weight inside L_eq.
    #[arg(long, default_value_t = 1.0)]
    lambda_p: f64,
    /// λ_R, rotation weight inside L_eq.
    #[arg(long, default_value_t = 0.2)]
    lambda_r: f64,
    /// λ_g, gripper weight inside L_eq.
    #[arg(long, default_value_t = 0.1)]
    lambda_g: f64,
    /// β_p, smooth-L1 width of translation differences (metres).
    #[arg(long, default_value_t = 0.01)]
    beta_p: f64,
    /// β_R, smooth-L1 width of the rotation angle (radians).
    #[arg(long, default_value_t = 0.05)]
    beta_r: f64,
    /// β_g, smooth-L1 width of gripper differences.
    #[arg(long, default_value_t = 1.0)]
    beta_g: f64,
    /// κ_p, cap of the translation term.
    #[arg(long, default_value_t = 0.5)]
    kappa_p: f64,
    /// κ_R, cap of the rotation term.
    #[arg(long, default_value_t = 0.5)]
    kappa_r: f64,
    /// Checkpoint every this many steps (and after the last).
    #[arg(long, default_value_t = 100)]
    checkpoint_every: u64,
    /// Loader worker threads (0: decode on the training thread).
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Batches each worker decodes ahead.
    #[arg(long, default_value_t = 2)]
    prefetch: usize,
    /// Continue the run in --out from its latest checkpoint (same settings), if it has one.
    #[arg(long)]
    resume: bool,
    /// cpu, or cuda (builds with the `cuda` feature only).
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Print the run summary as JSON on stdout.
    #[arg(long)]
    json: bool,
}

/// `--state-frame`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
enum StateFrameArg {
    Auto,
    Camera,
    Robot,
}

viewbank_train::named_by_serde!(StateFrameArg => "state frame");

impl TrainArgs {
    fn config(&self) -> TrainConfig {
        let mut c = TrainConfig::new(self.variant, self.generator);
        c.steps = self.steps;
        c.batch = self.batch;
        c.lr = self.lr;
        c.seed = self.seed;
        c.actions = self.actions;
        c.beta_schedule = self.beta_schedule;
        c.ddpm_steps = self.ddpm_steps;
        c.holdout = self.holdout;
        c.pool = self.pool;
        c.warmup_steps = Some(self.warmup_steps);
        c.normalization = self.normalization;
        c.sampling.clip_sample = self.clip_sample;
        c.sampling.ddim_spacing = self.ddim_spacing;
        c.sampling.inference_steps = self.inference_steps;
        c.ema.enabled = self.ema;
        c.eq_weighting = self.eq_weighting.unwrap_or(c.eq_weighting);
        c.eq_gripper_cap = self.eq_gripper_cap;
        c.flow_time = self.flow_time;
        c.film = self.film;
        c.coord_channels = self.coord_channels;
        c.mask_channel = self.mask_channel;
        c.hole_augment = self.hole_augment;
        c.state_frame = match self.state_frame {
            StateFrameArg::Auto => self.variant.frame(),
            StateFrameArg::Camera => TargetFrame::Camera,
            StateFrameArg::Robot => TargetFrame::Robot,
        };
        c.lambda_syn = self.lambda_syn.unwrap_or(c.lambda_syn);
        c.lambda_eq = self.lambda_eq.unwrap_or(c.lambda_eq);
        let e = &mut c.equivariance;
        (e.lambda_p, e.lambda_r, e.lambda_g) = (self.lambda_p, self.lambda_r, self.lambda_g);
        (e.beta_p, e.beta_r, e.beta_g) = (self.beta_p, self.beta_r, self.beta_g);
        (e.kappa_p, e.kappa_r) = (self.kappa_p, self.kappa_r);
        c
    }

    /// Trains as the arguments say.
    pub fn run(self) -> anyhow::Result<()> {
        let cfg = self.config();
        cfg.validate()?;
        let device = super::device(&self.device)?;
        let opts = RunOptions {
            workers: self.workers,
            prefetch: self.prefetch,
            checkpoint_every: self.checkpoint_every,
            resume: self.resume,
        };
        let bar = std::io::stderr().is_terminal().then(|| {
            let b = ProgressBar::new(cfg.steps);
            b.set_style(
                ProgressStyle::with_template(
                    "{bar:30} {pos}/{len} steps {msg} [{elapsed} < {eta}]",
                )
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
            );
            b
        });
        let every = (cfg.steps / 10).max(1);
        let mut on_step = |s: &viewbank_train::trainer::StepLog| match &bar {
            Some(b) => {
                b.set_position(s.step);
                b.set_message(format!("loss {:.4}", s.loss));
            }
            None if s.step.is_multiple_of(every) || s.step == cfg.steps => {
                eprintln!(
                    "viewbank-train: step {}/{} loss {:.5} lr {:.3e} ({:.0} ms/step)",
                    s.step, cfg.steps, s.loss, s.lr, s.step_ms
                );
            }
            None => {}
        };
        let summary = train(
            &self.bank,
            &self.out,
            cfg.clone(),
            device,
            &opts,
            &mut on_step,
        )
        .with_context(|| {
            format!(
                "training on {} into {}",
                self.bank.display(),
                self.out.display()
            )
        })?;
        if let Some(b) = &bar {
            b.finish_and_clear();
        }
        let loss = summary.last.as_ref().map(|l| l.loss);
        eprintln!(
            "viewbank-train: {} steps ({} this run), final loss {}, checkpoint {}",
            summary.steps,
            summary.steps - summary.started_at,
            loss.map_or("-".into(), |l| format!("{l:.5}")),
            summary.checkpoint.display()
        );
        if self.json {
            let j = serde_json::json!({
                "steps": summary.steps,
                "started_at": summary.started_at,
                "checkpoint": summary.checkpoint,
                "last": summary.last,
            });
            println!("{j}");
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::StateFrameArg;

    #[test]
    fn state_frames_parse_by_their_serde_names() {
        assert_eq!("auto".parse(), Ok(StateFrameArg::Auto));
        assert_eq!("camera".parse(), Ok(StateFrameArg::Camera));
        assert_eq!("robot".parse(), Ok(StateFrameArg::Robot));
        assert_eq!(
            "x".parse::<StateFrameArg>(),
            Err("unknown state frame `x` (auto, camera, robot)".to_string())
        );
    }
}

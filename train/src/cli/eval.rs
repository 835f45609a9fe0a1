//! `viewbank-train eval`.

use anyhow::Context;
use clap::Args;
use std::io::Write;
use std::path::PathBuf;
use viewbank_train::bank::Bank;
use viewbank_train::checkpoint::Weights;
use viewbank_train::eval::{EvalOptions, EvalSplit, SamplingOverrides, evaluate};
use viewbank_train::recipe::DdimSpacing;

/// Open-loop error of a checkpoint in the robot frame (translation cm, rotation degrees,
/// gripper), for the original views and the synthesized ones, plus the final chunk target's
/// errors and the success rate (final target within --success-radius-cm of the expert's, gripper
/// command on the expert's side of 0.5).
///
/// On a bank other than the training bank pass --split all; the checkpoint's own normalization
/// is used.
///
/// Example: `viewbank-train eval --bank bank --checkpoint runs/ocvla` (a run directory means
/// its latest checkpoint). Samples as the checkpoint was trained to (by default 10-step DDIM
/// with the clean estimate clipped to ±1, or 10 Euler steps), with the EMA weights when the
/// run kept them; the flags below override. `--diagnose` adds whether the policy uses the
/// image: its clean estimate from pure noise vs the mean predictor, the sample spread vs the
/// target spread, and the per-dimension correlation.
#[derive(Args, Debug)]
pub struct EvalArgs {
    /// The bank directory (with index.json).
    #[arg(long)]
    bank: PathBuf,
    /// A checkpoint directory (RUN/step-NNNNNNNN) or a run directory.
    #[arg(long)]
    checkpoint: PathBuf,
    /// heldout (the training run's held-out episodes), train or all.
    #[arg(long, default_value = "heldout")]
    split: EvalSplit,
    /// Seed of the sampling noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Success radius around the expert's final target, centimetres.
    #[arg(long, default_value_t = viewbank_train::eval::SUCCESS_RADIUS_CM)]
    success_radius_cm: f64,
    /// cpu, or cuda (builds with the `cuda` feature only).
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Print the report as JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// Override the checkpoint's DDIM clipping of the clean estimate to ±1: true or false.
    #[arg(long, action = clap::ArgAction::Set)]
    clip_sample: Option<bool>,
    /// Override the checkpoint's DDIM timestep spacing: leading, trailing or linspace.
    #[arg(long)]
    ddim_spacing: Option<DdimSpacing>,
    /// Override the checkpoint's inference steps (DDIM: 1..=T; flow: Euler steps).
    #[arg(long)]
    inference_steps: Option<usize>,
    /// Evaluate the optimizer's raw weights instead of the EMA.
    #[arg(long)]
    raw_weights: bool,
    /// Also report whether the policy uses the image (see above; `diagnose` in --json).
    #[arg(long)]
    diagnose: bool,
}

impl EvalArgs {
    /// Evaluates the checkpoint on the bank and prints the report.
    pub fn run(self) -> anyhow::Result<()> {
        let device = super::device(&self.device)?;
        let bank = Bank::open(&self.bank)
            .with_context(|| format!("opening bank {}", self.bank.display()))?;
        let opts = EvalOptions {
            split: self.split,
            seed: self.seed,
            success_radius_cm: self.success_radius_cm,
            weights: if self.raw_weights {
                Weights::Raw
            } else {
                Weights::Default
            },
            sampling: SamplingOverrides {
                clip_sample: self.clip_sample,
                ddim_spacing: self.ddim_spacing,
                inference_steps: self.inference_steps,
            },
            diagnose: self.diagnose,
        };
        let report = evaluate(&bank, &self.checkpoint, &device, &opts)
            .with_context(|| format!("evaluating {}", self.checkpoint.display()))?;
        let text = if self.json {
            serde_json::to_string_pretty(&report)? + "\n"
        } else {
            report.table()
        };
        std::io::stdout().write_all(text.as_bytes())?;
        Ok(())
    }
}

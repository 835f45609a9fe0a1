//! `viewbank-train eval`.

use anyhow::Context;
use clap::Args;
use std::io::Write;
use std::path::PathBuf;
use viewbank_train::bank::Bank;
use viewbank_train::eval::{EvalSplit, evaluate};

/// Open-loop error of a checkpoint in the robot frame (translation cm, rotation degrees,
/// gripper), for the original views and the synthesized ones, plus the final chunk target's
/// errors and the success rate (final target within --success-radius-cm of the expert's, gripper
/// command on the expert's side of 0.5).
///
/// On a bank other than the training bank pass --split all; the checkpoint's own normalization
/// is used.
///
/// Example: `viewbank-train eval --bank bank --checkpoint runs/ocvla` (a run directory means
/// its latest checkpoint). Samples with 10-step DDIM or 10 Euler steps.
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
}

impl EvalArgs {
    /// Evaluates the checkpoint on the bank and prints the report.
    pub fn run(self) -> anyhow::Result<()> {
        let device = super::device(&self.device)?;
        let bank = Bank::open(&self.bank)
            .with_context(|| format!("opening bank {}", self.bank.display()))?;
        let report = evaluate(
            &bank,
            &self.checkpoint,
            &device,
            self.split,
            self.seed,
            self.success_radius_cm,
        )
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

//! The command line: one subcommand per file.

mod eval;
mod train;

use clap::{Parser, Subcommand};

/// Train and evaluate action policies on viewbank view banks with the OC-VLA++ objectives.
#[derive(Parser, Debug)]
#[command(name = "viewbank-train", version, about)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    Train(train::TrainArgs),
    Eval(eval::EvalArgs),
}

impl Cli {
    /// Runs the chosen subcommand.
    pub fn run(self) -> anyhow::Result<()> {
        match self.command {
            Command::Train(a) => a.run(),
            Command::Eval(a) => a.run(),
        }
    }
}

/// The compute device: `cpu`, or `cuda` (only in builds with the `cuda` feature).
pub fn device(name: &str) -> anyhow::Result<candle_core::Device> {
    match name {
        "cpu" => Ok(candle_core::Device::Cpu),
        "cuda" => candle_core::Device::new_cuda(0).map_err(|e| {
            anyhow::anyhow!("--device cuda: {e} (build with `--features cuda`; needs nvcc)")
        }),
        other => Err(viewbank_train::TrainError::Config(format!(
            "unknown --device `{other}` (cpu, cuda)"
        ))
        .into()),
    }
}

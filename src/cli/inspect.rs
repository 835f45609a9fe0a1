//! `viewbank inspect`.

use super::{EXIT_OK, print_json, print_text};
use anyhow::Context;
use clap::Args;
use std::path::PathBuf;

/// Summarize a bank: frames, shards, views, size, coverage histogram and failures.
///
/// Example: viewbank inspect bank --json
#[derive(Args, Debug)]
pub struct InspectArgs {
    /// Bank directory (holding index.json).
    pub bank: PathBuf,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

impl InspectArgs {
    /// Runs the subcommand.
    pub fn run(self) -> anyhow::Result<u8> {
        let report = viewbank::inspect::inspect_bank(&self.bank)
            .with_context(|| format!("inspecting {}", self.bank.display()))?;
        if self.json {
            print_json(&report)?;
        } else {
            let sheet = format!(
                "preview       viewbank preview {} --frames 3 --out preview.png\n",
                self.bank.display()
            );
            print_text(&(report.to_text() + &sheet))?;
        }
        Ok(EXIT_OK)
    }
}

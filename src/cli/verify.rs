//! `viewbank verify`.

use super::{EXIT_ERROR, EXIT_OK, print_json, print_text};
use anyhow::Context;
use clap::Args;
use std::path::PathBuf;

/// Re-check every invariant of a bank: dtypes and shapes, rigid ΔT within the configured
/// bounds, cam_k_from_robot = cam_k_from_cam · cam_from_robot, coverage equal to the mask mean
/// and at least the minimum, black invalid pixels, no non-finite number, and each shard's
/// digest (BLAKE3, or SHA-256 for older banks).
///
/// Exit code 0 when the bank is valid, 1 when a problem is found (each is printed).
#[derive(Args, Debug)]
pub struct VerifyArgs {
    /// Bank directory (holding index.json).
    pub bank: PathBuf,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

impl VerifyArgs {
    /// Runs the subcommand.
    pub fn run(self) -> anyhow::Result<u8> {
        let report = viewbank::verify::verify_bank(&self.bank)
            .with_context(|| format!("verifying {}", self.bank.display()))?;
        if self.json {
            print_json(&report)?;
        } else if report.ok() {
            print_text(&format!(
                "ok: {} shards, {} frames, {} views verified in {}\n",
                report.shards,
                report.frames,
                report.views,
                self.bank.display()
            ))?;
        } else {
            for p in &report.problems {
                eprintln!("viewbank: {p}");
            }
            eprintln!(
                "viewbank: error: {} problems in {}",
                report.problems.len(),
                self.bank.display()
            );
        }
        Ok(if report.ok() { EXIT_OK } else { EXIT_ERROR })
    }
}

//! `viewbank replace-views`.

use super::{EXIT_OK, print_json};
use anyhow::Context;
use clap::Args;
use std::path::PathBuf;

/// Copy a bank with its synthesized views replaced by images rendered elsewhere at the same
/// poses (a simulator or ground-truth renderer), everything else unchanged.
///
/// FROM holds FROM/<frame id>/view-<k>.png for every view k of every written frame, rendered
/// at cam_k_from_robot with the bank's intrinsics: at the bank's size, or larger with the same
/// aspect ratio (then resized as --resize resizes source images). Masks become all 1 and
/// coverage 1.0; the config records the files' BLAKE3 as replaced_views. The new bank is
/// written to --out (absent or empty) only when complete, and `viewbank verify` accepts it.
///
/// Exit codes: 0 written; 1 a missing or unreadable image or a bad bank (nothing written);
/// 2 usage (bad flags, --out not empty).
#[derive(Args, Debug)]
pub struct ReplaceViewsArgs {
    /// The bank whose views are replaced (not changed).
    pub bank: PathBuf,
    /// Directory of the replacement images, FROM/<frame id>/view-<k>.png.
    #[arg(long)]
    pub from: PathBuf,
    /// The new bank's directory (absent or empty).
    #[arg(long)]
    pub out: PathBuf,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// No progress bar and no summary line.
    #[arg(long, short)]
    pub quiet: bool,
}

impl ReplaceViewsArgs {
    /// Runs the subcommand.
    pub fn run(self) -> anyhow::Result<u8> {
        let progress = super::progress::reporter(self.quiet || self.json);
        let summary =
            viewbank::replace::replace_views(&self.bank, &self.from, &self.out, progress.as_ref())
                .with_context(|| format!("replacing the views of {}", self.bank.display()))?;
        if self.json {
            print_json(&summary)?;
        } else if !self.quiet {
            eprintln!(
                "viewbank: wrote {} ({} shards, {} frames, {} views replaced, {} resized)",
                summary.out.display(),
                summary.shards,
                summary.frames,
                summary.views,
                summary.resized
            );
        }
        Ok(EXIT_OK)
    }
}

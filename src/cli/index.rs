//! `viewbank index`.

use super::EXIT_OK;
use anyhow::Context;
use clap::Args;
use std::path::PathBuf;

/// Rebuild BANK/index.json from the shards present; this merges the outputs of
/// `generate --partition I/N` runs into one bank.
///
/// Every shard the manifest implies must be present unless --allow-partial.
#[derive(Args, Debug)]
pub struct IndexArgs {
    /// Bank directory.
    pub bank: PathBuf,
    /// Index the shards present even if some are missing.
    #[arg(long)]
    pub allow_partial: bool,
    /// No summary line.
    #[arg(long, short)]
    pub quiet: bool,
}

impl IndexArgs {
    /// Runs the subcommand.
    pub fn run(self) -> anyhow::Result<u8> {
        let _lock = viewbank::bank::lock::BankLock::acquire(
            &self.bank,
            viewbank::bank::lock::INDEX_LOCK,
            "index.json",
        )
        .with_context(|| format!("indexing {}", self.bank.display()))?;
        let idx = viewbank::bank::index::build_index(&self.bank, self.allow_partial)
            .with_context(|| format!("indexing {}", self.bank.display()))?;
        // After all partitions are done: temp files of killed index writes are stale.
        viewbank::bank::remove_stale_index_temps(&self.bank)?;
        idx.write(&self.bank)?;
        if !self.quiet {
            eprintln!(
                "viewbank: indexed {} shards, {} frames written, {} failed, in {}",
                idx.shards.len(),
                idx.frames_written,
                idx.failed.len(),
                self.bank.display()
            );
        }
        Ok(EXIT_OK)
    }
}

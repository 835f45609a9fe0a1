//! `generate --overwrite` without losing the old bank: a bank of another config is replaced
//! only when its replacement is complete. The new bank is built in `BANK/.viewbank-overwrite/`
//! (a staging directory, shared by the partitions of one run); when its `index.json` is
//! written there (every shard present), it is swapped in: the old `index.json` goes first, then
//! each staged shard is renamed over its old one, old shards beyond the new bank are removed,
//! and the staged `index.json` is renamed in last. A run that fails before that leaves the old
//! bank as it was (and the staging directory, which the next run resumes from). A crash in the
//! middle of the swap (renames only, milliseconds) leaves a bank without `index.json`, which
//! every reader refuses; the next `generate` into that directory finishes the swap first.

use super::dir;
use super::lock::{BankLock, INDEX_LOCK};
use crate::config::BankConfig;
use crate::error::{Error, Result};
use crate::schema;
use std::path::{Path, PathBuf};

/// The staging directory's name inside the bank.
pub const STAGING_DIR: &str = ".viewbank-overwrite";

/// The staging directory of `bank`.
pub fn staging_dir(bank: &Path) -> PathBuf {
    bank.join(STAGING_DIR)
}

/// Where a run with `config` writes into `bank`: the bank itself, or (with `overwrite`, when
/// the directory already holds a bank, of any config) its staging directory. Without
/// `overwrite`, a bank of another config is refused ([`Error::ConfigMismatch`]). A swap a
/// crashed run left half done is finished first.
pub fn write_dir(bank: &Path, config: &BankConfig, overwrite: bool) -> Result<PathBuf> {
    finish_swap_if_staged(bank)?;
    match existing_config(bank)? {
        Some(_) if overwrite => Ok(staging_dir(bank)),
        Some((cfg, path)) if cfg != *config => Err(Error::ConfigMismatch {
            path,
            diff: config.diff(&cfg),
        }),
        _ => Ok(bank.to_path_buf()),
    }
}

/// When `bank`'s staging directory holds a complete bank (its `index.json`), swaps it in.
/// Returns whether it did.
pub fn finish_swap_if_staged(bank: &Path) -> Result<bool> {
    let staged = staging_dir(bank);
    if !staged.join(schema::INDEX_FILE).is_file() {
        return Ok(false);
    }
    swap_in(bank)?;
    Ok(true)
}

/// Swaps the complete bank in `bank`'s staging directory in (see the module doc), holding
/// the bank's index lock.
pub fn swap_in(bank: &Path) -> Result<()> {
    let _lock = BankLock::acquire(bank, INDEX_LOCK, "index.json")?;
    let staged = staging_dir(bank);
    let new_shards = dir::shards_present(&staged)?;
    let old_index = bank.join(schema::INDEX_FILE);
    if old_index.exists() {
        dir::remove(&old_index)?;
    }
    for s in dir::shards_present(bank)? {
        if !new_shards.contains(&s) {
            dir::remove(&bank.join(schema::shard_file_name(s)))?;
        }
    }
    for s in new_shards {
        let name = schema::shard_file_name(s);
        rename(&staged.join(&name), &bank.join(&name))?;
    }
    rename(&staged.join(schema::INDEX_FILE), &old_index)?;
    sync_dir(bank);
    std::fs::remove_dir_all(&staged).map_err(|e| Error::io("removing", &staged, e))
}

fn rename(from: &Path, to: &Path) -> Result<()> {
    std::fs::rename(from, to).map_err(|e| Error::io("renaming into place", from, e))
}

/// Best effort: the renames reach the disk (a directory fsync; not every filesystem has one).
fn sync_dir(dir: &Path) {
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
}

/// The config of a bank already in `dir` (from `index.json`, else from its first shard with
/// a readable header), with the file it came from.
pub fn existing_config(dir: &Path) -> Result<Option<(BankConfig, PathBuf)>> {
    if !dir.is_dir() {
        return Ok(None);
    }
    let index = dir.join(schema::INDEX_FILE);
    if index.exists() {
        return Ok(Some((super::reader::read_index_config(dir)?, index)));
    }
    for s in dir::shards_present(dir)? {
        let path = dir.join(schema::shard_file_name(s));
        if let Ok(shard) = super::reader::ShardFile::open_header(&path)
            && let Ok(c) = shard.config()
        {
            return Ok(Some((c, path)));
        }
    }
    Ok(None)
}

/// Prepares the directory a run writes to: clears a staging directory that holds another
/// config (an abandoned overwrite: nothing the user has; anywhere else another config is
/// refused), and removes temporary files of the run's shards (`mine`) left by killed runs, and
/// of `index.json` when the run is the only writer (`single`).
pub fn prepare(
    out: &Path,
    config: &BankConfig,
    staging: bool,
    mine: impl Fn(usize) -> bool,
    single: bool,
) -> Result<()> {
    if let Some((cfg, path)) = existing_config(out)?
        && cfg != *config
    {
        if !staging {
            // `staging::write_dir` refused or redirected this already.
            return Err(Error::ConfigMismatch {
                path,
                diff: config.diff(&cfg),
            });
        }
        for s in dir::shards_present(out)? {
            dir::remove(&out.join(schema::shard_file_name(s)))?;
        }
        let index = out.join(schema::INDEX_FILE);
        if index.exists() {
            dir::remove(&index)?;
        }
    }
    dir::remove_temps(out, |t| match t.shard {
        Some(s) => mine(s),
        None => t.is_index() && single,
    })
}

/// The shard digests an `index.json` in the directory records (none when it is absent or
/// unreadable: then the schema check is what a kept shard must pass).
pub struct RecordedDigests(std::collections::BTreeMap<String, super::ShardEntry>);

impl RecordedDigests {
    pub fn read(out: &Path) -> RecordedDigests {
        let entries = super::reader::read_index(out)
            .map(|i| i.shards.into_iter().map(|e| (e.file.clone(), e)).collect())
            .unwrap_or_default();
        RecordedDigests(entries)
    }

    /// Whether shard `file` still has the bytes the index recorded (true when none is).
    pub fn matches(&self, dir: &Path, file: &str) -> Result<bool> {
        let Some(e) = self.0.get(file) else {
            return Ok(true);
        };
        let path = dir.join(file);
        Ok(match (&e.blake3, &e.sha256) {
            (Some(b3), _) => {
                *b3 == crate::digest::file_blake3_hex(&path)
                    .map_err(|m| Error::shard_file(&path, m))?
            }
            (None, Some(sha)) => {
                *sha == crate::digest::file_sha256_hex(&path)
                    .map_err(|m| Error::shard_file(&path, m))?
            }
            (None, None) => true,
        })
    }
}

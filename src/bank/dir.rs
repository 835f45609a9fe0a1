//! The bank directory's housekeeping: which shards and temporary files it holds, and removing
//! them. Resume, `index` and `generate --overwrite` ask this module; none of them lists or
//! parses the directory itself.

use crate::error::{Error, Result};
use crate::fsio;
use crate::schema;
use std::path::{Path, PathBuf};

/// A temporary file left in a bank directory (by a killed run, or one in progress).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TempFile {
    /// Its path.
    pub path: PathBuf,
    /// What it would have become: a shard's number, or `None` for another file.
    pub shard: Option<usize>,
    /// The final name it stands for.
    pub target: String,
}

impl TempFile {
    /// Whether it is a temporary file of `index.json`.
    pub fn is_index(&self) -> bool {
        self.target == schema::INDEX_FILE
    }
}

/// Shard numbers present in `bank` (sorted).
pub fn shards_present(bank: &Path) -> Result<Vec<usize>> {
    let mut found: Vec<usize> = names(bank)?
        .iter()
        .filter_map(|n| schema::parse_shard_file_name(n))
        .collect();
    found.sort_unstable();
    Ok(found)
}

/// The temporary files in `bank`, sorted by name.
pub fn temp_files(bank: &Path) -> Result<Vec<TempFile>> {
    let mut temps: Vec<TempFile> = names(bank)?
        .into_iter()
        .filter_map(|name| {
            let target = fsio::temp_target(&name)?.to_string();
            Some(TempFile {
                path: bank.join(&name),
                shard: schema::parse_shard_file_name(&target),
                target,
            })
        })
        .collect();
    temps.sort_by(|a, b| a.path.cmp(&b.path));
    Ok(temps)
}

/// Removes the temporary files of `bank` that `stale` picks.
pub fn remove_temps(bank: &Path, stale: impl Fn(&TempFile) -> bool) -> Result<()> {
    for t in temp_files(bank)?.iter().filter(|t| stale(t)) {
        remove(&t.path)?;
    }
    Ok(())
}

/// Removes leftover temporary files of `index.json` (from killed runs) in `bank`.
pub fn remove_stale_index_temps(bank: &Path) -> Result<()> {
    remove_temps(bank, TempFile::is_index)
}

/// Removes a file of the bank.
pub fn remove(path: &Path) -> Result<()> {
    std::fs::remove_file(path).map_err(|e| Error::io("removing", path, e))
}

/// Removes `index.json` before shards it records are replaced: from then on it would vouch
/// for bytes that are no longer there. It is written again when the bank is complete (or by
/// `viewbank index` after the partitions).
pub fn drop_stale_index(out: &Path) -> Result<()> {
    let index = out.join(schema::INDEX_FILE);
    if !index.exists() {
        return Ok(());
    }
    let _lock = super::lock::BankLock::acquire(out, super::lock::INDEX_LOCK, "index.json")?;
    if index.exists() {
        remove(&index)?;
    }
    Ok(())
}

/// The file names in `bank` (those that are not UTF-8 are not the tool's).
fn names(bank: &Path) -> Result<Vec<String>> {
    let rd = std::fs::read_dir(bank).map_err(|e| Error::io("listing bank", bank, e))?;
    let mut out = Vec::new();
    for entry in rd {
        let entry = entry.map_err(|e| Error::io("listing bank", bank, e))?;
        if let Ok(name) = entry.file_name().into_string() {
            out.push(name);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_and_temps_are_listed_with_their_targets() {
        let dir = tempfile::tempdir().unwrap();
        let b = dir.path();
        for n in [
            "shard-00002.safetensors",
            "shard-00000.safetensors",
            "index.json",
            "notes.txt",
        ] {
            std::fs::write(b.join(n), b"x").unwrap();
        }
        let t_shard = fsio::temp_name("shard-00001.safetensors");
        let t_index = fsio::temp_name("index.json");
        std::fs::write(b.join(&t_shard), b"x").unwrap();
        std::fs::write(b.join(&t_index), b"x").unwrap();
        assert_eq!(shards_present(b).unwrap(), vec![0, 2]);
        let temps = temp_files(b).unwrap();
        assert_eq!(temps.len(), 2);
        let shard = temps.iter().find(|t| t.shard.is_some()).unwrap();
        assert_eq!(shard.shard, Some(1));
        remove_stale_index_temps(b).unwrap();
        assert!(!b.join(&t_index).exists());
        assert!(b.join(&t_shard).exists());
    }
}

//! The step table: every record of an RLDS split with its place, step count and episode name,
//! which a run needs before it can number frames (TFDS metadata counts episodes per file, not
//! steps). `generate` keeps it in the bank (`BANK/rlds-steps.json`) so that only the first
//! run counts — by walking record headers ([`super::walk`]), not reading the data — and every
//! later task, resume or partition reads only the TFRecord files of its own episodes. An
//! entry is used only while its file has the size and modification time it had when counted
//! and the dataset's `features.json` is the same; otherwise that file is counted again. The
//! run that loads an episode checks the table against the record it reads (docs/RLDS.md,
//! "Scale").

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// The table's file name in the bank.
pub const FILE_NAME: &str = "rlds-steps.json";
/// Its lock (held while a run reads, counts and writes it; concurrent tasks wait).
pub const LOCK_NAME: &str = ".lock-rlds-steps";
const FORMAT: &str = "viewbank-rlds-steps/1";

/// One record: byte offset, data length, steps, episode name.
pub type RecordRow = (u64, u64, usize, String);

/// One TFRecord file's records, and what identifies the file's state.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FileEntry {
    /// Its size in bytes.
    pub bytes: u64,
    /// Its modification time, nanoseconds since the epoch (0 when unknown).
    pub modified_ns: u128,
    /// Its records, in order.
    pub records: Vec<RecordRow>,
}

/// The table of one split.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepTable {
    format: String,
    /// The dataset's name and split.
    pub dataset: String,
    /// The split.
    pub split: String,
    /// BLAKE3 of `features.json` (the features that tell steps and names).
    pub features_blake3: String,
    /// Files by name.
    pub files: BTreeMap<String, FileEntry>,
}

impl StepTable {
    /// An empty table for this split.
    pub fn new(dataset: &str, split: &str, features_blake3: &str) -> StepTable {
        StepTable {
            format: FORMAT.into(),
            dataset: dataset.into(),
            split: split.into(),
            features_blake3: features_blake3.into(),
            files: BTreeMap::new(),
        }
    }

    /// The table at `path` when it is one of this split (absent, unreadable or another
    /// dataset's: none — it is a cache).
    pub fn read(path: &Path, dataset: &str, split: &str, features_blake3: &str) -> Option<Self> {
        let bytes = std::fs::read(path).ok()?;
        let t: StepTable = serde_json::from_slice(&bytes).ok()?;
        (t.format == FORMAT
            && t.dataset == dataset
            && t.split == split
            && t.features_blake3 == features_blake3)
            .then_some(t)
    }

    /// The entry of `file` if it still describes the file (`bytes`, `modified_ns`).
    pub fn entry(&self, file: &str, bytes: u64, modified_ns: u128) -> Option<&FileEntry> {
        self.files
            .get(file)
            .filter(|e| e.bytes == bytes && e.modified_ns == modified_ns && modified_ns != 0)
    }

    /// Writes the table to `dir/FILE_NAME` atomically.
    pub fn write(&self, dir: &Path) -> Result<()> {
        let bytes = serde_json::to_vec(self)
            .map_err(|e| Error::Internal(format!("serializing the RLDS step table: {e}")))?;
        crate::fsio::write_atomic(dir, FILE_NAME, &bytes)
    }
}

/// The size and modification time of `path`.
pub fn file_state(path: &Path) -> Result<(u64, u128)> {
    let m = std::fs::metadata(path).map_err(|e| Error::io("reading the size of", path, e))?;
    let modified = m
        .modified()
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map_or(0, |d| d.as_nanos());
    Ok((m.len(), modified))
}

/// Holds the table's lock in `dir` (created if missing) until dropped, when its file is
/// removed (as the bank's other locks are); waits for another process holding it.
pub struct TableLock {
    path: std::path::PathBuf,
    _file: std::fs::File,
}

impl TableLock {
    /// Takes the lock, waiting for it. A lock file its holder removed while this process
    /// waited on it is not a lock any more: then it opens the path again.
    pub fn acquire(dir: &Path) -> Result<TableLock> {
        use std::os::unix::fs::MetadataExt;
        std::fs::create_dir_all(dir).map_err(|e| Error::io("creating output directory", dir, e))?;
        let path = dir.join(LOCK_NAME);
        loop {
            let file = std::fs::OpenOptions::new()
                .create(true)
                .truncate(false)
                .write(true)
                .open(&path)
                .map_err(|e| Error::io("creating", &path, e))?;
            file.lock().map_err(|e| Error::io("locking", &path, e))?;
            let held = file
                .metadata()
                .map_err(|e| Error::io("reading", &path, e))?;
            match std::fs::metadata(&path) {
                Ok(now) if now.ino() == held.ino() && now.dev() == held.dev() => {
                    return Ok(TableLock { path, _file: file });
                }
                _ => continue,
            }
        }
    }
}

impl Drop for TableLock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn entries_are_used_only_for_the_same_split_features_and_file_state() {
        let dir = tempfile::tempdir().unwrap();
        let mut t = StepTable::new("ds", "train", "abc");
        t.files.insert(
            "ds-train.tfrecord-00000-of-00001".into(),
            FileEntry {
                bytes: 10,
                modified_ns: 5,
                records: vec![(0, 4, 3, "ep".into())],
            },
        );
        t.write(dir.path()).unwrap();
        let path = dir.path().join(FILE_NAME);
        let back = StepTable::read(&path, "ds", "train", "abc").unwrap();
        assert_eq!(back, t);
        assert!(StepTable::read(&path, "ds", "test", "abc").is_none());
        assert!(StepTable::read(&path, "ds", "train", "other").is_none());
        assert!(StepTable::read(&path, "other", "train", "abc").is_none());
        let f = "ds-train.tfrecord-00000-of-00001";
        assert!(back.entry(f, 10, 5).is_some());
        assert!(back.entry(f, 11, 5).is_none());
        assert!(back.entry(f, 10, 6).is_none());
        assert!(back.entry("other", 10, 5).is_none());
        std::fs::write(&path, b"{not json").unwrap();
        assert!(StepTable::read(&path, "ds", "train", "abc").is_none());
        let lock = TableLock::acquire(dir.path()).unwrap();
        assert!(dir.path().join(LOCK_NAME).exists());
        drop(lock);
        assert!(!dir.path().join(LOCK_NAME).exists());
    }
}

//! Advisory locks that keep two processes from writing the same part of a bank at once.
//!
//! `generate --partition I/N` holds `BANK/.lock-I-of-N` (an exclusive `flock`) for the whole
//! run, so tasks of one array work side by side on their own shard ranges while a second run
//! of the same partition (or of the whole bank, `.lock-0-of-1`) exits at once; writing
//! `index.json` (`viewbank index`, or `generate` when the bank is complete) holds
//! `BANK/.lock-index`. A lock file holds the owner's pid (for the message) and is removed when
//! its lock is released; one left by a killed process is stale (the kernel dropped its lock)
//! and is simply taken over.

use crate::error::{Error, Result};
use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};

/// A held lock; released (and its file removed) on drop.
#[derive(Debug)]
pub struct BankLock {
    /// `None` when the bank cannot be written at all (a read-only mount, a missing directory):
    /// then there is nothing to guard, and what follows reports its own error if it writes.
    file: Option<File>,
    path: PathBuf,
}

/// The lock file of partition `index` of `count`.
pub fn partition_lock_name(index: usize, count: usize) -> String {
    format!(".lock-{index}-of-{count}")
}

/// The lock file held while `index.json` is written.
pub const INDEX_LOCK: &str = ".lock-index";

/// Whether a file name is one of these lock files.
pub fn is_lock_file_name(name: &str) -> bool {
    name.starts_with(".lock-")
}

impl BankLock {
    /// Takes the lock `name` in `bank`, or fails at once naming the process that holds it;
    /// `what` says what the lock guards (for the message).
    pub fn acquire(bank: &Path, name: &str, what: &str) -> Result<BankLock> {
        let path = bank.join(name);
        let opened = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path);
        let mut file = match opened {
            Ok(f) => f,
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::ReadOnlyFilesystem
                        | std::io::ErrorKind::PermissionDenied
                        | std::io::ErrorKind::NotFound
                ) =>
            {
                return Ok(BankLock { file: None, path });
            }
            Err(e) => return Err(Error::io("opening lock file", &path, e)),
        };
        match file.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => {
                let mut pid = String::new();
                let _ = file.read_to_string(&mut pid);
                let pid = pid.trim();
                return Err(Error::BankLayout {
                    msg: format!(
                        "another viewbank process ({}) is writing {what} of this bank; wait for it to finish or stop it",
                        if pid.is_empty() {
                            "pid unknown".to_string()
                        } else {
                            format!("pid {pid}")
                        }
                    ),
                    path: bank.to_path_buf(),
                });
            }
            Err(TryLockError::Error(e)) => return Err(Error::io("locking", &path, e)),
        }
        let _ = file.set_len(0);
        let _ = file.rewind();
        let _ = writeln!(file, "{}", std::process::id());
        Ok(BankLock {
            file: Some(file),
            path,
        })
    }
}

impl Drop for BankLock {
    fn drop(&mut self) {
        // Remove the file while still holding the lock, then release it.
        if let Some(file) = &self.file {
            let _ = std::fs::remove_file(&self.path);
            let _ = file.unlock();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_holder_is_refused_and_the_file_goes_with_the_lock() {
        let dir = tempfile::tempdir().unwrap();
        let a = BankLock::acquire(dir.path(), ".lock-0-of-1", "shards").unwrap();
        let err = BankLock::acquire(dir.path(), ".lock-0-of-1", "shards").unwrap_err();
        assert!(
            err.to_string()
                .contains(&format!("pid {}", std::process::id())),
            "{err}"
        );
        // Another partition's lock is independent.
        let b = BankLock::acquire(dir.path(), ".lock-1-of-2", "shards").unwrap();
        drop((a, b));
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        BankLock::acquire(dir.path(), ".lock-0-of-1", "shards").unwrap();
    }
}

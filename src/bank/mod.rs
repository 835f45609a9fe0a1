//! Bank files: shard writing (safetensors), the one bank reader ([`reader`]) and `index.json`.
//!
//! Every file is written to a temporary name (`.NAME.tmp-PID`) in the bank directory, synced,
//! and renamed when complete, so a crash or kill never leaves a truncated file under a final name.

/// `index.json`.
pub mod index;
/// Advisory locks per partition and around `index.json`.
pub mod lock;
/// The one bank reader.
pub mod reader;
/// Shard files: writing and header parsing.
pub mod shard;

pub use index::{BankIndex, CoverageSummary, FailedFrame, ShardEntry};
pub use reader::{SchemaViolation, ShardData, ShardFile, TensorView, check_format, read_index};
pub use shard::{ShardHeader, TensorData, TensorInfo, read_shard_header, write_shard};

use crate::error::{Error, Result};
use std::io::Write;
use std::path::Path;

/// A fresh temporary name for `final_name`: `.NAME.tmp-PID-NONCE`, unique across processes and
/// hosts sharing a directory (PIDs alone collide across cluster nodes).
pub fn temp_name(final_name: &str) -> String {
    use std::sync::atomic::{AtomicU64, Ordering};
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    let nonce = nanos
        ^ (COUNTER.fetch_add(1, Ordering::Relaxed) << 48)
        ^ (u64::from(std::process::id()) << 20);
    format!(".{final_name}.tmp-{}-{nonce:016x}", std::process::id())
}

/// Removes leftover temporary files of `index.json` (from killed runs) in `bank`.
pub fn remove_stale_index_temps(bank: &Path) -> Result<()> {
    let rd = std::fs::read_dir(bank).map_err(|e| Error::io("listing bank", bank, e))?;
    for entry in rd.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with(&format!(".{}.tmp-", crate::schema::INDEX_FILE)) {
            std::fs::remove_file(entry.path())
                .map_err(|e| Error::io("removing", entry.path(), e))?;
        }
    }
    Ok(())
}

/// Writes `bytes` to `dir/name` atomically (temporary file, sync, rename).
pub fn write_atomic(dir: &Path, name: &str, bytes: &[u8]) -> Result<()> {
    let tmp = dir.join(temp_name(name));
    let fin = dir.join(name);
    let res = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, &fin)
    })();
    if let Err(e) = res {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::io("writing", fin, e));
    }
    Ok(())
}

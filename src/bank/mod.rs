//! Bank files: shard writing and reading (safetensors) and `index.json`.
//!
//! Every file is written to a temporary name (`.NAME.tmp-PID`) in the bank directory, synced,
//! and renamed when complete, so a crash or kill never leaves a truncated file under a final name.

pub mod index;
pub mod shard;

pub use index::{BankIndex, CoverageSummary, FailedFrame, ShardEntry};
pub use shard::{ShardHeader, TensorData, TensorInfo, read_shard_header, write_shard};

use crate::error::{Error, Result};
use std::io::Write;
use std::path::Path;

/// Temporary name for `final_name` used by this process.
pub fn temp_name(final_name: &str) -> String {
    format!(".{final_name}.tmp-{}", std::process::id())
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

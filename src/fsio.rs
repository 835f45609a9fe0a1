//! File I/O shared by every reader and writer: opening only regular files, and atomic writes
//! through temporary names (made and parsed here, nowhere else).
//!
//! A temporary file of `NAME` is `.NAME.tmp-PID-NONCE` in the same directory; it is synced and
//! renamed to `NAME` when complete, so a crash or kill never leaves a truncated file under a
//! final name.

use crate::error::{Error, Result};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Opens `path` for reading only if it is a regular file: the check is on the opened file
/// (`fstat`), not on the path, so a swap between check and read cannot slip a FIFO, a device or
/// a directory in; on Linux the open itself does not block on a FIFO (`O_NONBLOCK`, which has no
/// effect on regular files).
pub fn open_regular(path: &Path) -> std::result::Result<std::fs::File, String> {
    let mut opts = std::fs::OpenOptions::new();
    opts.read(true);
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::fs::OpenOptionsExt;
        opts.custom_flags(0o4000); // O_NONBLOCK
    }
    let file = opts.open(path).map_err(|e| format!("cannot open ({e})"))?;
    let meta = file.metadata().map_err(|e| format!("cannot stat ({e})"))?;
    if !meta.is_file() {
        let ft = meta.file_type();
        let what = if ft.is_dir() {
            "a directory"
        } else if ft.is_symlink() {
            "a symbolic link"
        } else {
            "a FIFO, socket or device"
        };
        return Err(format!("not a regular file ({what})"));
    }
    Ok(file)
}

/// The marker between a temporary file's final name and its PID.
const TEMP_MARKER: &str = ".tmp-";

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
    format!(
        ".{final_name}{TEMP_MARKER}{}-{nonce:016x}",
        std::process::id()
    )
}

/// The final name a temporary file of [`temp_name`] stands for (`None`: not a temporary file).
pub fn temp_target(name: &str) -> Option<&str> {
    let rest = name.strip_prefix('.')?;
    let at = rest.rfind(TEMP_MARKER)?;
    let suffix = &rest[at + TEMP_MARKER.len()..];
    let well_formed = !suffix.is_empty()
        && suffix
            .split('-')
            .all(|p| !p.is_empty() && p.bytes().all(|b| b.is_ascii_hexdigit()));
    (well_formed && at > 0).then(|| &rest[..at])
}

/// Whether a file name is a temporary file of this tool (left by a killed run).
pub fn is_temp_file_name(name: &str) -> bool {
    temp_target(name).is_some()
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

/// Checks that a new output directory `out` may be created: absent, or an empty directory; its
/// parent exists.
pub fn check_new_dir(out: &Path) -> Result<()> {
    if out.exists() {
        let empty = std::fs::read_dir(out)
            .map(|mut d| d.next().is_none())
            .unwrap_or(false);
        if !out.is_dir() || !empty {
            return Err(Error::Config(format!(
                "--out {} exists and is not an empty directory; the output is always new (remove it or pick another path)",
                out.display()
            )));
        }
    }
    let parent = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    if !parent.is_dir() {
        return Err(Error::Config(format!(
            "--out {}: the directory {} does not exist",
            out.display(),
            parent.display()
        )));
    }
    Ok(())
}

/// The temporary directory a new output directory `out` is built in (a sibling, so the final rename
/// stays on one file system).
pub fn temp_dir_next_to(out: &Path, what: &str) -> PathBuf {
    let name = out
        .file_name()
        .map_or_else(|| what.to_string(), |n| n.to_string_lossy().into_owned());
    let parent = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    parent.join(format!(".{name}.viewbank-{what}-{}", std::process::id()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_temp_name_parses_back_to_its_target() {
        for name in ["shard-00003.safetensors", "index.json", "a.tmp-b"] {
            let t = temp_name(name);
            assert_eq!(temp_target(&t), Some(name), "{t}");
            assert!(is_temp_file_name(&t));
        }
    }

    #[test]
    fn other_names_are_not_temps() {
        for name in [
            "shard-00000.safetensors",
            ".hidden",
            ".x.tmp-",
            ".x.tmp-zz",
            "x.tmp-12-ab",
            "..tmp-1-2",
        ] {
            assert_eq!(temp_target(name), None, "{name}");
        }
        // The PID-only form of older versions is still recognised.
        assert_eq!(temp_target(".index.json.tmp-4242"), Some("index.json"));
    }
}

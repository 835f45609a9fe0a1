//! Typed errors of the viewbank library. Every variant carries the context a user needs to find
//! the problem: the file, the manifest line or the frame id, and what was expected.

use std::path::PathBuf;

/// Result alias of the library.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// An error of the viewbank library.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Reading or writing a file failed.
    #[error("{op} failed: {source}: {}", path.display())]
    Io {
        op: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The camera table is malformed.
    #[error("camera `{camera}`: {msg}: {}", path.display())]
    Camera {
        camera: String,
        msg: String,
        path: PathBuf,
    },
    /// A manifest line is malformed (line is 1-based).
    #[error("line {line}{}: {msg}: {}", frame_id.as_ref().map(|id| format!(" (frame {id})")).unwrap_or_default(), path.display())]
    Manifest {
        line: usize,
        frame_id: Option<String>,
        msg: String,
        path: PathBuf,
    },
    /// The dataset as a whole is unusable (empty manifest, mixed sizes, ...).
    #[error("{msg}: {}", path.display())]
    Dataset { msg: String, path: PathBuf },
    /// A frame's image or depth could not be used.
    #[error("frame {frame_id}: {msg}: {}", path.display())]
    Frame {
        frame_id: String,
        msg: String,
        path: PathBuf,
    },
    /// A frame failed and `--fail-fast` was given.
    #[error("frame {frame_id} failed ({reason}) and --fail-fast is set")]
    FrameFailed { frame_id: String, reason: String },
    /// A setting is out of range (a usage error).
    #[error("invalid setting: {0}")]
    Config(String),
    /// The output directory holds a bank made with other settings.
    #[error("{} holds a bank made with a different config ({diff}); pass --overwrite to replace it", path.display())]
    ConfigMismatch { path: PathBuf, diff: String },
    /// A bank (`index.json` or a shard) has another format version than this tool reads.
    #[error("format is `{found}`, this tool reads `{expected}`: {}", path.display())]
    FormatVersion {
        found: String,
        expected: &'static str,
        path: PathBuf,
    },
    /// `index.json` is unreadable or malformed.
    #[error("{msg}: {}", path.display())]
    BankIndex { msg: String, path: PathBuf },
    /// A shard file is corrupt, truncated or not safetensors.
    #[error("{msg}: {}", path.display())]
    ShardFile { msg: String, path: PathBuf },
    /// A shard's `__metadata__` lacks a key or holds an unreadable value.
    #[error("shard metadata `{key}` {msg}: {}", path.display())]
    ShardMetadata {
        key: &'static str,
        msg: String,
        path: PathBuf,
    },
    /// A shard's tensors do not follow the schema.
    #[error("{violation}: {}", path.display())]
    Schema {
        violation: crate::schema::SchemaViolation,
        path: PathBuf,
    },
    /// The shards of one bank disagree with each other or with the manifest (config, missing or
    /// extra shards, no shards at all).
    #[error("{msg}: {}", path.display())]
    BankLayout { msg: String, path: PathBuf },
    /// The ONNX Runtime library could not be found or loaded.
    #[error("{msg}")]
    Runtime { msg: String },
    /// A model file is unusable (not MoGe-2, missing outputs, not metric, ...).
    #[error("{msg}: {}", path.display())]
    Model { msg: String, path: PathBuf },
    /// The requested execution device is unavailable.
    #[error("{msg}")]
    Device { msg: String },
    /// A bug: an invariant of the pipeline did not hold (exit code 1, please report).
    #[error("internal error: {0}")]
    Internal(String),
    /// The geometry source failed for a frame.
    #[error("frame {frame_id}: geometry: {msg}")]
    Geometry { frame_id: String, msg: String },
    /// An export could not be written (a bank that cannot be exported, ffmpeg failing).
    #[error("export: {msg}")]
    Export { msg: String },
    /// An allocation failed (exit code 1): what was being allocated, and how much.
    #[error("out of memory: cannot allocate {bytes} bytes for {what}")]
    OutOfMemory { what: String, bytes: u64 },
}

/// A zeroed `len`-byte buffer, or [`Error::OutOfMemory`] naming `what` when the allocation
/// fails (under `ulimit -v`, for one), instead of aborting the process.
pub fn try_zeroed(len: usize, what: impl FnOnce() -> String) -> Result<Vec<u8>> {
    let mut v = Vec::new();
    v.try_reserve_exact(len).map_err(|_| Error::OutOfMemory {
        what: what(),
        bytes: len as u64,
    })?;
    v.resize(len, 0);
    Ok(v)
}

impl Error {
    /// Wraps an I/O error with the operation and the path.
    pub fn io(op: &'static str, path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            op,
            path: path.into(),
            source,
        }
    }

    /// A corrupt or unreadable shard file.
    pub fn shard_file(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        Error::ShardFile {
            msg: msg.into(),
            path: path.into(),
        }
    }

    /// A problem with the set of shards of a bank.
    pub fn bank_layout(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        Error::BankLayout {
            msg: msg.into(),
            path: path.into(),
        }
    }

    /// Whether this error is a usage error (exit code 2) rather than a run error (exit code 1).
    pub fn is_usage(&self) -> bool {
        matches!(self, Error::Config(_))
    }
}

//! Typed errors of the training library. Messages are lowercase, specific, path last.

use std::path::PathBuf;

/// Result alias of the library.
pub type Result<T, E = TrainError> = std::result::Result<T, E>;

/// An error of viewbank-train.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// Reading or writing a file failed.
    #[error("{op} failed: {source}: {}", path.display())]
    Io {
        op: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// `index.json` is unreadable or disagrees with the shards.
    #[error("bad bank index: {msg}: {}", path.display())]
    Index { msg: String, path: PathBuf },
    /// The bank (index or shard) has another format version.
    #[error("bank format is `{found}`, this tool reads `{expected}` (regenerate the bank with a matching viewbank): {}", path.display())]
    FormatVersion {
        found: String,
        expected: String,
        path: PathBuf,
    },
    /// The bank has no `actions`: it was made from a manifest without actions.
    #[error("bank has no `actions` tensor, so there is nothing to train on (regenerate it from a manifest whose frames have `actions`): {}", path.display())]
    NoActions { path: PathBuf },
    /// A required tensor is absent from a shard.
    #[error("shard lacks tensor `{tensor}`: {}", path.display())]
    MissingTensor { tensor: String, path: PathBuf },
    /// A tensor has another dtype than the schema's.
    #[error("tensor `{tensor}` has dtype {actual}, the schema says {expected}: {}", path.display())]
    DTypeMismatch {
        tensor: String,
        expected: String,
        actual: String,
        path: PathBuf,
    },
    /// A tensor has another shape than the schema and the index imply.
    #[error("tensor `{tensor}` has shape {actual:?}, expected {expected:?}: {}", path.display())]
    ShapeMismatch {
        tensor: String,
        expected: Vec<usize>,
        actual: Vec<usize>,
        path: PathBuf,
    },
    /// A shard is shorter than `index.json` says.
    #[error("truncated shard: {actual_bytes} bytes, index.json says {expected_bytes} (regenerate or re-copy it): {}", path.display())]
    Truncated {
        expected_bytes: u64,
        actual_bytes: u64,
        path: PathBuf,
    },
    /// A shard's header is malformed (reported by the viewbank reader).
    #[error("bad shard: {0}")]
    Shard(#[source] viewbank::Error),
    /// A `__metadata__` entry is missing or malformed.
    #[error("shard metadata `{key}`: {msg}: {}", path.display())]
    Metadata {
        key: String,
        msg: String,
        path: PathBuf,
    },
    /// A setting is invalid (a usage error).
    #[error("invalid setting: {0}")]
    Config(String),
    /// A checkpoint is missing, malformed or does not fit the model or bank.
    #[error("checkpoint: {msg}: {}", path.display())]
    Checkpoint { msg: String, path: PathBuf },
    /// A tensor operation failed.
    #[error("tensor op: {0}")]
    Candle(#[from] candle_core::Error),
    /// The loss became NaN or infinite.
    #[error("loss is not finite at step {step} (lower --lr, or check the bank's actions)")]
    NonFinite { step: u64 },
    /// A loader worker thread died.
    #[error("loader worker stopped unexpectedly")]
    LoaderStopped,
}

impl TrainError {
    /// Wraps an I/O error with the operation and the path.
    pub fn io(op: &'static str, path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        TrainError::Io {
            op,
            path: path.into(),
            source,
        }
    }

    /// Whether this is a usage error (exit code 2) rather than a run error (exit code 1).
    pub fn is_usage(&self) -> bool {
        matches!(self, TrainError::Config(_))
    }
}

impl From<viewbank::Error> for TrainError {
    /// The bank reader's typed errors, as the training crate reports them.
    fn from(e: viewbank::Error) -> Self {
        use viewbank::bank::SchemaViolation;
        match e {
            viewbank::Error::Io { op, path, source } => TrainError::Io { op, path, source },
            viewbank::Error::FormatVersion {
                found,
                expected,
                path,
            } => TrainError::FormatVersion {
                found,
                expected: expected.to_string(),
                path,
            },
            viewbank::Error::BankIndex { msg, path } => TrainError::Index { msg, path },
            viewbank::Error::ShardMetadata { key, msg, path } => TrainError::Metadata {
                key: key.to_string(),
                msg,
                path,
            },
            viewbank::Error::Schema { violation, path } => match violation {
                SchemaViolation::Missing { tensor } => TrainError::MissingTensor {
                    tensor: tensor.into(),
                    path,
                },
                SchemaViolation::Mismatch {
                    tensor,
                    expected_dtype,
                    actual_dtype,
                    ..
                } if expected_dtype != actual_dtype => TrainError::DTypeMismatch {
                    tensor: tensor.into(),
                    expected: expected_dtype.name().into(),
                    actual: actual_dtype.name().into(),
                    path,
                },
                SchemaViolation::Mismatch {
                    tensor,
                    expected_shape,
                    actual_shape,
                    ..
                } => TrainError::ShapeMismatch {
                    tensor: tensor.into(),
                    expected: expected_shape,
                    actual: actual_shape,
                    path,
                },
                SchemaViolation::Unexpected { tensor } => {
                    TrainError::Shard(viewbank::Error::Schema {
                        violation: SchemaViolation::Unexpected { tensor },
                        path,
                    })
                }
            },
            other => TrainError::Shard(other),
        }
    }
}

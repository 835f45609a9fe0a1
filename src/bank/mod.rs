//! Bank files: shard writing (safetensors), the one bank reader ([`reader`]) and `index.json`.
//!
//! Every file is written to a temporary name (`.NAME.tmp-PID-NONCE`, `crate::fsio`) in the bank
//! directory, synced, and renamed when complete, so a crash or kill never leaves a truncated
//! file under a final name.

/// The bank directory: shards and temporary files present, removing them.
pub mod dir;
/// What `--perturb-per episode` kept, per episode and view slot.
pub mod episode_views;
/// One way out of a bank: its frames in order, decoded, one shard at a time.
pub mod frames;
/// `index.json`.
pub mod index;
/// Advisory locks per partition and around `index.json`.
pub mod lock;
/// The one bank reader.
pub mod reader;
/// Shard files: writing and header parsing.
pub mod shard;
/// `--overwrite` through a staging directory, swapped in when complete.
pub mod staging;

pub use episode_views::{EpisodeViews, EpisodeViewsSummary, SlotChoice};
pub use frames::{BankFrame, BankFrames, read_frames};
pub use index::{BankIndex, CoverageSummary, FailedFrame, ShardEntry};
pub use reader::{SchemaViolation, ShardData, ShardFile, TensorView, check_format, read_index};
pub use shard::{ShardHeader, TensorData, TensorInfo, read_shard_header, write_shard};

pub use crate::fsio::{temp_name, write_atomic};
pub use dir::remove_stale_index_temps;

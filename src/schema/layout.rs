//! Where a bank's frames live: the one formula for a shard's frame range ([`ShardLayout`]) and
//! the shard file names.

use std::ops::Range;

/// Which manifest frames each shard holds: shard s covers `[s·F, (s+1)·F)`, cut at the
/// manifest's end. Every part of the pipeline (and `index`, `verify`) uses this one formula.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ShardLayout {
    /// Frames per shard F (≥ 1).
    pub frames_per_shard: usize,
    /// Frames in the manifest.
    pub manifest_frames: usize,
}

impl ShardLayout {
    /// The layout of a `manifest_frames`-frame manifest cut into shards of `frames_per_shard`.
    pub fn new(frames_per_shard: usize, manifest_frames: usize) -> Self {
        ShardLayout {
            frames_per_shard: frames_per_shard.max(1),
            manifest_frames,
        }
    }

    /// Number of shards of the bank.
    pub fn shards(&self) -> usize {
        self.manifest_frames.div_ceil(self.frames_per_shard)
    }

    /// The manifest frame indices of shard `s` (empty past the last shard).
    pub fn frames(&self, s: usize) -> Range<usize> {
        let start = s
            .saturating_mul(self.frames_per_shard)
            .min(self.manifest_frames);
        let end = start
            .saturating_add(self.frames_per_shard)
            .min(self.manifest_frames);
        start..end
    }
}

/// File name of shard s: `shard-NNNNN.safetensors`.
pub fn shard_file_name(shard: usize) -> String {
    format!("shard-{shard:05}.safetensors")
}

/// Parses a shard file name back to its number.
pub fn parse_shard_file_name(name: &str) -> Option<usize> {
    let digits = name.strip_prefix("shard-")?.strip_suffix(".safetensors")?;
    if digits.len() != 5 || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

//! Test helpers: a bank generated from the committed fixtures into a temp dir.

use std::path::{Path, PathBuf};

/// `fixtures/tabletop` of the repository.
pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/tabletop")
}

/// Generates a 64×48 bank (6 frames, 10 views) of the fixtures into `out`.
pub fn make_bank(out: &Path) {
    let opts = viewbank::pipeline::GenerateOptions {
        resize: Some((64, 48)),
        threads: 1,
        ..viewbank::pipeline::GenerateOptions::new(fixtures(), out)
    }
    .checked()
    .unwrap_or_else(|e| panic!("bad options: {e}"));
    viewbank::pipeline::generate(
        &opts,
        &viewbank::geometry::DepthFiles,
        &viewbank::progress::NoProgress,
    )
    .unwrap_or_else(|e| panic!("generating the fixture bank: {e}"));
}

/// Replaces `from` with `to` (same length) in the JSON header of a shard.
pub fn patch_header(shard: &Path, from: &str, to: &str) {
    assert_eq!(from.len(), to.len());
    let mut bytes = std::fs::read(shard).unwrap_or_else(|e| panic!("{e}"));
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap_or_default()) as usize;
    let header = String::from_utf8(bytes[8..8 + n].to_vec()).unwrap_or_default();
    assert!(header.contains(from), "{from} not in header");
    let patched = header.replacen(from, to, 1);
    bytes[8..8 + n].copy_from_slice(patched.as_bytes());
    std::fs::write(shard, bytes).unwrap_or_else(|e| panic!("{e}"));
}

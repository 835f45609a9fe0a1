//! Shared helpers: a 64×48 bank of the committed fixtures in a temp dir.

#![allow(dead_code)]

use std::path::{Path, PathBuf};

pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/tabletop")
}

/// Generates the 6-frame, 10-view, 64×48 fixture bank into a new temp dir.
pub fn bank() -> tempfile::TempDir {
    let d = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let opts = viewbank::pipeline::GenerateOptions {
        resize: Some((64, 48)),
        threads: 1,
        ..viewbank::pipeline::GenerateOptions::new(fixtures(), d.path())
    }
    .checked()
    .unwrap_or_else(|e| panic!("bad options: {e}"));
    viewbank::pipeline::generate(
        &opts,
        &viewbank::geometry::DepthFiles,
        &viewbank::progress::NoProgress,
    )
    .unwrap_or_else(|e| panic!("generating the fixture bank: {e}"));
    d
}

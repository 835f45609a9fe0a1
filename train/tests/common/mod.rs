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

/// A bank of the committed LeRobot v3.0 fixture (front camera, chunk 8, 3 views), made with
/// the constant-depth test model; its chunks are padded past each episode's end.
pub fn lerobot_bank() -> tempfile::TempDir {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures");
    let d = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let opts = viewbank::pipeline::GenerateOptions {
        views: 3,
        min_coverage: 0.05,
        threads: 1,
        lerobot: viewbank::lerobot::LeRobotOptions {
            cameras: vec!["observation.images.front".into()],
            calibration: Some(root.join("lerobot/cameras.json")),
            chunk: 8,
            ..Default::default()
        },
        ..viewbank::pipeline::GenerateOptions::new(root.join("lerobot/v30"), d.path())
    }
    .checked()
    .unwrap_or_else(|e| panic!("bad options: {e}"));
    let model = viewbank::moge::MogeSource::load(viewbank::moge::MogeOptions {
        model: root.join("models/plane.onnx"),
        ort_lib: None,
        device: viewbank::moge::Device::Cpu,
        num_tokens: viewbank::moge::tokens_for_level(0),
        batch: 1,
        intra_threads: 1,
        max_side: None,
        edge_rtol: None,
    })
    .unwrap_or_else(|e| panic!("loading the test model: {e}"));
    viewbank::pipeline::generate(&opts, &model, &viewbank::progress::NoProgress)
        .unwrap_or_else(|e| panic!("generating the LeRobot bank: {e}"));
    d
}

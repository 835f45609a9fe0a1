//! Where the metric depth of a frame comes from.
//!
//! A [`GeometrySource`] turns a frame (and its decoded RGB image) into a metric depth map
//! (z in metres, OpenCV camera frame, 0 = missing). The pipeline unprojects it with the frame's
//! calibrated K scaled to the depth map's size (per axis, docs/FORMAT.md's rescale rule), with the
//! source image's colours resampled to that size when it differs, and splats into the output
//! camera as usual. Depth files come at the source size; a model may return its own inference size.

use crate::error::{Error, Result};
use crate::imageio::{DepthMap, Rgb8};
use crate::input::decode::FrameDecoder;
use crate::input::{DepthAt, Frame};
use std::sync::Mutex;

/// Where a frame's metric depth comes from (`--geometry`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum GeometryKind {
    /// The frame's `depth` file (16-bit PNG × depth_scale, or .npy metres), or a LeRobot
    /// dataset's sensor depth (--depth-key).
    Depth,
    /// A MoGe-2 ONNX model (--model), with the calibrated K.
    Moge,
}

/// A source of metric depth for frames.
pub trait GeometrySource: Send + Sync {
    /// The settings of this source that affect the bank's bytes (stored in the config).
    fn describe(&self) -> serde_json::Value;

    /// Checks, before any work, that `frame` can get geometry from this source.
    fn check_frame(&self, frame: &Frame) -> Result<()>;

    /// Frames per call that this source prefers (a model's batch size).
    fn batch_size(&self) -> usize {
        1
    }

    /// Metric depth for each `(frame, decoded source image)`, in order, each at any non-empty
    /// size (the pipeline scales K to it); `out_size` (W, H) is the bank's output size. A frame
    /// without any geometry gets an all-zero map.
    fn metric_depth_batch(
        &self,
        items: &[(&Frame, &Rgb8)],
        out_size: (u32, u32),
    ) -> Result<Vec<DepthMap>>;
}

/// Depth from the frame's `depth` file: 16-bit PNG × `depth_scale`, or `.npy` metres.
#[derive(Clone, Copy, Debug, Default)]
pub struct DepthFiles;

impl GeometrySource for DepthFiles {
    fn describe(&self) -> serde_json::Value {
        serde_json::json!({ "source": "depth" })
    }

    fn check_frame(&self, frame: &Frame) -> Result<()> {
        if frame.depth.is_none() {
            return Err(Error::Frame {
                frame_id: frame.id.clone(),
                msg: format!(
                    "manifest line {} has no `depth` and no geometry model was given (--model)",
                    frame.line
                ),
                path: frame.image.clone(),
            });
        }
        Ok(())
    }

    fn metric_depth_batch(
        &self,
        items: &[(&Frame, &Rgb8)],
        _out_size: (u32, u32),
    ) -> Result<Vec<DepthMap>> {
        use rayon::prelude::*;
        items
            .par_iter()
            .map(|(frame, _)| read_depth_file(frame))
            .collect()
    }
}

/// LeRobot sensor depth (`--depth-key`): each frame's depth video frame (12-bit codes →
/// metres, lerobot's dequantization) or depth image, decoded in manifest order by one
/// [`FrameDecoder`] (one `ffmpeg` per camera, reading forward, as for RGB video); a frame with
/// a depth file reads it as [`DepthFiles`] does. The geometry stage calls it from one thread,
/// so the lock is never contended.
#[derive(Default)]
pub struct SensorDepth {
    decoder: Mutex<FrameDecoder>,
}

impl GeometrySource for SensorDepth {
    fn describe(&self) -> serde_json::Value {
        DepthFiles.describe()
    }

    fn check_frame(&self, frame: &Frame) -> Result<()> {
        DepthFiles.check_frame(frame)
    }

    fn metric_depth_batch(
        &self,
        items: &[(&Frame, &Rgb8)],
        _out_size: (u32, u32),
    ) -> Result<Vec<DepthMap>> {
        // A panic while decoding (a bug) leaves nothing half-updated that matters here.
        let mut decoder = self.decoder.lock().unwrap_or_else(|e| e.into_inner());
        items
            .iter()
            .map(|(frame, _)| match frame.depth_at {
                DepthAt::File => read_depth_file(frame),
                _ => {
                    self.check_frame(frame)?;
                    decoder.decode_depth(frame)
                }
            })
            .collect()
    }
}

/// Reads a frame's depth file and checks its size against the camera.
fn read_depth_file(frame: &Frame) -> Result<DepthMap> {
    DepthFiles.check_frame(frame)?;
    let path = frame.depth.clone().unwrap_or_default();
    let map = crate::imageio::read_depth(&path, frame.depth_scale, frame.width, frame.height)
        .map_err(|msg| Error::Frame {
            frame_id: frame.id.clone(),
            msg,
            path: path.clone(),
        })?;
    frame.check_size("depth", (map.width, map.height), &path)?;
    Ok(map)
}

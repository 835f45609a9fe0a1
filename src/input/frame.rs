//! The frame model every input format produces: cameras, frames (where their pixels are, K,
//! `cam_from_robot`, actions, state, the source row) and the loaded window of a dataset.
//! Everything after `Plan::new` sees only this.

use crate::camera::Intrinsics;
use crate::error::{Error, Result};
pub use crate::input::depth_codes::DepthQuantization;
use nalgebra::Matrix4;
use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

pub use crate::schema::LeRobotRow;

/// Default metres per 16-bit depth unit.
pub const DEFAULT_DEPTH_SCALE: f64 = 0.001;

/// One calibrated camera of `cameras.json`.
#[derive(Clone, Debug)]
pub struct Camera {
    /// The camera's key in `cameras.json`.
    pub name: String,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Calibrated intrinsics K (pixels).
    pub k: Intrinsics,
    /// Extrinsics: maps robot-frame points (metres) into the OpenCV camera frame.
    pub cam_from_robot: Matrix4<f64>,
    /// Metres per 16-bit PNG depth unit (default [`DEFAULT_DEPTH_SCALE`]).
    pub depth_scale: f64,
}

/// One frame of `frames.jsonl`, with per-frame overrides applied.
#[derive(Clone, Debug)]
pub struct Frame {
    /// 0-based index among the manifest's non-empty lines.
    pub index: usize,
    /// 1-based line number in `frames.jsonl`.
    pub line: usize,
    /// Unique frame id.
    pub id: String,
    /// Name of the frame's camera (a key of `cameras.json`).
    pub camera: String,
    /// The file the image is in: an image file, a video, a LeRobot data parquet or an RLDS
    /// TFRecord shard.
    pub image: PathBuf,
    /// Where in `image` the frame's pixels are.
    pub image_at: ImageAt,
    /// Resolved depth path, if any: a depth file, a LeRobot depth video or data parquet.
    pub depth: Option<PathBuf>,
    /// Where in `depth` the frame's depth is, and how its values become metres.
    pub depth_at: DepthAt,
    /// Image width, pixels (the camera's).
    pub width: u32,
    /// Image height, pixels (the camera's).
    pub height: u32,
    /// Intrinsics K (pixels): the camera's, or the frame's `K` override.
    pub k: Intrinsics,
    /// Extrinsics, robot frame → camera frame: the camera's, or the frame's override.
    pub cam_from_robot: Matrix4<f64>,
    /// Metres per 16-bit PNG depth unit (the camera's; unused by LeRobot depth).
    pub depth_scale: f64,
    /// Episode name, passed through to the bank.
    pub episode: Option<String>,
    /// Language instruction, passed through to the bank.
    pub instruction: Option<String>,
    /// Actions `T×D`, robot frame.
    pub actions: Option<Actions>,
    /// Per chunk position, whether the action is real (`false`: padding past the episode's
    /// end, a repeat of its last action); `None` = all real.
    pub action_valid: Option<Vec<bool>>,
    /// State vector (S numbers), passed through to the bank.
    pub state: Option<Vec<f32>>,
    /// The LeRobot row the frame came from (LeRobot datasets only).
    pub lerobot: Option<LeRobotRow>,
}

/// Where a frame's pixels are inside its `image` file.
#[derive(Clone, Debug, PartialEq)]
pub enum ImageAt {
    /// The whole file is the image (PNG or JPEG).
    File,
    /// The video frame at this presentation time, seconds on the file's own clock.
    VideoTime(f64),
    /// The image bytes in column `column` of the data parquet row whose `index` is `index`.
    ParquetRow {
        /// The image feature's column.
        column: String,
        /// The row's global `index`.
        index: u64,
    },
    /// Step `step` of the image feature `feature` in the TFRecord record at byte `offset`
    /// (`len` data bytes) of an RLDS shard.
    TfRecord {
        /// The image feature's key, e.g. `steps/observation/image`.
        feature: String,
        /// Byte offset of the record.
        offset: u64,
        /// Its data bytes.
        len: u64,
        /// The step.
        step: usize,
    },
}

/// Where a frame's depth is inside its `depth` file.
#[derive(Clone, Debug, PartialEq)]
pub enum DepthAt {
    /// The whole file: a 16-bit grey PNG × `depth_scale`, or `.npy` metres.
    File,
    /// The frame at this presentation time (seconds, the file's own clock) of a LeRobot depth
    /// video, whose 12-bit codes become metres by `quantization`.
    VideoTime {
        /// Presentation time, seconds.
        time_s: f64,
        /// How the codes map to metres.
        quantization: DepthQuantization,
    },
    /// The depth image (lerobot's one-channel TIFF, or a 16-bit grey PNG) in column `column`
    /// of the data parquet row whose `index` is `index`.
    ParquetRow {
        /// The depth feature's column.
        column: String,
        /// The row's global `index`.
        index: u64,
        /// Metres per stored unit (`depth_unit`: "mm" 0.001, "m" 1); `None` when the feature
        /// records none: then 16-bit samples are millimetres and float samples metres, the
        /// units lerobot's writer infers from them.
        unit_m: Option<f64>,
    },
}

/// A frame's action chunk: `steps × dims` numbers, row-major, robot frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Actions {
    /// Chunk length T (rows).
    pub steps: usize,
    /// Numbers per step D (columns).
    pub dims: usize,
    /// The `steps · dims` values, row-major.
    pub data: Vec<f32>,
}

impl Frame {
    /// Checks that a decoded `what` ("image" or "depth") read from `path` has the camera's size.
    pub fn check_size(&self, what: &str, size: (u32, u32), path: &Path) -> Result<()> {
        if size == (self.width, self.height) {
            return Ok(());
        }
        Err(Error::Frame {
            frame_id: self.id.clone(),
            msg: format!(
                "{what} is {}x{}, camera `{}` is {}x{}",
                size.0, size.1, self.camera, self.width, self.height
            ),
            path: path.to_path_buf(),
        })
    }
}

/// A loaded and validated dataset.
#[derive(Clone, Debug)]
pub struct Dataset {
    /// The dataset directory.
    pub root: PathBuf,
    /// The cameras of `cameras.json`, by name.
    pub cameras: BTreeMap<String, Camera>,
    /// The frames of the loaded window, in manifest order: `frames[i]` has frame index
    /// `first_frame + i`.
    pub frames: Vec<Frame>,
    /// Frame index of `frames[0]` (0 when the whole manifest is loaded).
    pub first_frame: usize,
    /// Frames in the whole manifest (all partitions).
    pub total_frames: usize,
    /// `(T, D)` of the actions when the manifest has them.
    pub actions_shape: Option<(usize, usize)>,
    /// `S` of the state when the manifest has it.
    pub state_len: Option<usize>,
    /// BLAKE3 of `cameras.json` followed by `frames.jsonl` (a LeRobot dataset: its info,
    /// episode and task metadata and the calibration table), hex.
    pub digest: String,
    /// The file named by dataset-wide errors (`frames.jsonl`, or a LeRobot `meta/info.json`).
    pub manifest_path: PathBuf,
    /// The input's own settings for the bank config (`None` for the directory format).
    pub source: Option<serde_json::Value>,
}

/// The frames of one episode: a contiguous range of frame positions (`--perturb-per
/// episode` needs each episode's frames together, and every frame in one).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EpisodeSpan {
    /// The episode's name, as the frames' `episode` (LeRobot: `ep{index:06}`).
    pub episode: String,
    /// Its frame positions, `0..total_frames` of the whole dataset.
    pub frames: Range<usize>,
}

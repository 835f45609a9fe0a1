//! LeRobot dataset flags of `generate` (docs/LEROBOT.md).

use clap::Args;
use std::path::PathBuf;
use viewbank::input::lerobot::{
    CameraColumn, DEFAULT_CHUNK, EpisodeRange, LeRobotOptions, PoseConvention,
};

/// How to read a LeRobot dataset (a directory with meta/info.json; v2.1 or v3.0).
#[derive(Args, Debug, Clone)]
#[command(
    next_help_heading = "LeRobot datasets (--camera, --calibration, the columns, --every, --episodes and --chunk: RLDS too)"
)]
pub struct LeRobotArgs {
    /// A video or image feature to use, e.g. observation.images.front (repeat for several;
    /// default: every video and image feature). Frame ids are {camera}/ep{episode:06}/{frame:06}.
    /// RLDS: a step image, steps/observation/NAME or NAME.
    #[arg(long = "camera", value_name = "KEY")]
    pub cameras: Vec<String>,
    /// Camera table in viewbank's cameras.json format, keyed by the camera (video) key: the
    /// calibration of a fixed, known camera.
    #[arg(long, value_name = "cameras.json")]
    pub calibration: Option<PathBuf>,
    /// The image size the calibration's K was made at, when it is not the video's: K is
    /// rescaled per axis to the video size (docs/FORMAT.md's rule).
    #[arg(long, value_name = "WxH", value_parser = super::values::parse_resize)]
    pub calibration_size: Option<(u32, u32)>,
    /// Per-frame 3×3 intrinsics column, [CAMERA=]COLUMN (CAMERA= is needed with several
    /// cameras).
    #[arg(long, value_name = "[CAMERA=]COLUMN")]
    pub intrinsics_column: Vec<CameraColumn>,
    /// Per-frame extrinsics column, [CAMERA=]COLUMN, read as --pose-convention says.
    #[arg(long, value_name = "[CAMERA=]COLUMN")]
    pub pose_column: Vec<CameraColumn>,
    /// What a pose column holds: robot_from_cam (4×4 camera pose), cam_from_robot (4×4
    /// extrinsics) or droid-xyz-euler (DROID's [x, y, z, rx, ry, rz]: the camera pose with
    /// scipy's extrinsic "xyz" Euler angles, radians).
    #[arg(long, value_name = "CONVENTION", default_value = "robot_from_cam")]
    pub pose_convention: PoseConvention,
    /// Use every N-th frame of each episode (frames 0, N, 2N, ...; RLDS: steps).
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub every: usize,
    /// Episodes to use: A..B (B excluded), A..=B, A.. or A (LeRobot: episode_index; RLDS: the
    /// position in the split).
    #[arg(long, value_name = "A..B")]
    pub episodes: Option<EpisodeRange>,
    /// Action rows per frame: the `action` column of this and the next T−1 rows of the
    /// episode (padded past its end by repeating the last action; action_valid marks it).
    #[arg(long, value_name = "T", default_value_t = DEFAULT_CHUNK)]
    pub chunk: usize,
    /// The sensor depth of a camera: a depth feature (lerobot ≥ 0.6, info.is_depth_map: a
    /// 12-bit HEVC video or a depth image), [CAMERA=]DEPTH_KEY, e.g.
    /// observation.images.front=observation.images.front_depth (CAMERA= may be left out when
    /// the run has one camera). Replaces --model; with it every camera of the run needs one.
    #[arg(long, value_name = "[CAMERA=]DEPTH_KEY")]
    pub depth_key: Vec<CameraColumn>,
}

impl LeRobotArgs {
    /// The library's options.
    pub fn options(&self) -> LeRobotOptions {
        LeRobotOptions {
            cameras: self.cameras.clone(),
            calibration: self.calibration.clone(),
            calibration_size: self.calibration_size,
            intrinsics_columns: self.intrinsics_column.clone(),
            pose_columns: self.pose_column.clone(),
            pose_convention: self.pose_convention,
            every: self.every,
            episodes: self.episodes,
            chunk: self.chunk,
            depth_keys: self.depth_key.clone(),
        }
    }
}

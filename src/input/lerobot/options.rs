//! The LeRobot settings of `generate`: cameras, calibration route, frame selection, chunk.

use crate::input::calibration::{CameraColumn, PoseConvention};
use std::path::PathBuf;
use std::str::FromStr;

/// Default `--chunk`: action rows per frame.
pub const DEFAULT_CHUNK: usize = 16;

/// `--episodes A..B` (B excluded), `A..=B`, `A..` or `A`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EpisodeRange {
    /// First episode index.
    pub start: u64,
    /// One past the last episode index (`u64::MAX` = to the end).
    pub end: u64,
}

impl FromStr for EpisodeRange {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let bad = || format!("`{s}` is not an episode range (A..B, A..=B, A.. or A)");
        let num = |t: &str| t.trim().parse::<u64>().map_err(|_| bad());
        let r = if let Some((a, b)) = s.split_once("..=") {
            EpisodeRange {
                start: num(a)?,
                end: num(b)?.checked_add(1).ok_or_else(bad)?,
            }
        } else if let Some((a, b)) = s.split_once("..") {
            let end = if b.trim().is_empty() {
                u64::MAX
            } else {
                num(b)?
            };
            EpisodeRange {
                start: num(a)?,
                end,
            }
        } else {
            let a = num(s)?;
            EpisodeRange {
                start: a,
                end: a + 1,
            }
        };
        if r.end <= r.start {
            return Err(format!("episode range `{s}` is empty"));
        }
        Ok(r)
    }
}

/// The LeRobot settings of `generate` (ignored for viewbank's directory format, where giving
/// any of them is a usage error).
#[derive(Clone, Debug, PartialEq)]
pub struct LeRobotOptions {
    /// `--camera`: the video or image keys to use (empty = every visual feature, by name).
    pub cameras: Vec<String>,
    /// `--calibration`: a camera table (viewbank's `cameras.json` format) keyed by camera key.
    pub calibration: Option<PathBuf>,
    /// `--calibration-size WxH`: the image size the calibration's K was made at; K is rescaled
    /// to the video's size (docs/FORMAT.md's rule).
    pub calibration_size: Option<(u32, u32)>,
    /// `--intrinsics-column`: per-frame 3×3 K columns.
    pub intrinsics_columns: Vec<CameraColumn>,
    /// `--pose-column`: per-frame pose columns.
    pub pose_columns: Vec<CameraColumn>,
    /// `--pose-convention` of the pose columns.
    pub pose_convention: PoseConvention,
    /// `--every N`: frames of an episode whose index is a multiple of N.
    pub every: usize,
    /// `--episodes`: which episodes (`None` = all).
    pub episodes: Option<EpisodeRange>,
    /// `--chunk T`: action rows per frame.
    pub chunk: usize,
    /// `--depth-key [CAMERA=]DEPTH_KEY`: each camera's depth feature (lerobot 0.6,
    /// `info.is_depth_map`), the sensor depth that replaces a geometry model.
    pub depth_keys: Vec<CameraColumn>,
}

impl Default for LeRobotOptions {
    fn default() -> Self {
        LeRobotOptions {
            cameras: Vec::new(),
            calibration: None,
            calibration_size: None,
            intrinsics_columns: Vec::new(),
            pose_columns: Vec::new(),
            pose_convention: PoseConvention::RobotFromCam,
            every: 1,
            episodes: None,
            chunk: DEFAULT_CHUNK,
            depth_keys: Vec::new(),
        }
    }
}

impl LeRobotOptions {
    /// The flags given that only a LeRobot dataset takes (for the directory format's error).
    pub fn given_flags(&self) -> Vec<&'static str> {
        let d = LeRobotOptions::default();
        let mut out = Vec::new();
        let mut flag = |set: bool, name| {
            if set {
                out.push(name)
            }
        };
        flag(!self.cameras.is_empty(), "--camera");
        flag(self.calibration.is_some(), "--calibration");
        flag(self.calibration_size.is_some(), "--calibration-size");
        flag(!self.intrinsics_columns.is_empty(), "--intrinsics-column");
        flag(!self.pose_columns.is_empty(), "--pose-column");
        flag(
            self.pose_convention != d.pose_convention,
            "--pose-convention",
        );
        flag(self.every != d.every, "--every");
        flag(self.episodes.is_some(), "--episodes");
        flag(self.chunk != d.chunk, "--chunk");
        flag(!self.depth_keys.is_empty(), "--depth-key");
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episode_ranges_parse() {
        assert_eq!("2..5".parse(), Ok(EpisodeRange { start: 2, end: 5 }));
        assert_eq!("2..=5".parse(), Ok(EpisodeRange { start: 2, end: 6 }));
        assert_eq!("3".parse(), Ok(EpisodeRange { start: 3, end: 4 }));
        assert_eq!(
            "3..".parse(),
            Ok(EpisodeRange {
                start: 3,
                end: u64::MAX
            })
        );
        assert!("5..5".parse::<EpisodeRange>().is_err());
        assert!("a..b".parse::<EpisodeRange>().is_err());
    }
}

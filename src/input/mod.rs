//! Input formats, as siblings behind one interface. [`open_input`] detects the format of a
//! dataset path and opens it (metadata only); the [`Input`] it returns counts the frames and
//! loads any window of them as a [`Dataset`] of [`Frame`]s, the one frame model everything
//! after `Plan::new` sees.
//!
//! | format | detected by | module |
//! |---|---|---|
//! | viewbank's directory format | `frames.jsonl` + `cameras.json` (the default) | [`dir`] |
//! | LeRobot v2.1 / v3.0 | `meta/info.json` | [`lerobot`] |
//! | RLDS (TFDS TFRecord) | `dataset_info.json` + `features.json` | [`rlds`] |
//!
//! Shared pieces: the frame model ([`frame`]), `cameras.json` ([`cameras`]), calibration
//! columns ([`calibration`]), path confinement ([`confine`]), parquet reading ([`parquet`]) and
//! the decoding of every format's images and videos ([`decode`], [`video`]).
//! docs/ARCHITECTURE.md says how to add a format.

pub mod calibration;
pub mod cameras;
pub mod confine;
pub mod decode;
pub mod depth_codes;
pub mod dir;
pub mod frame;
pub mod lerobot;
pub mod parquet;
pub mod rlds;
pub mod tiff;
pub mod video;

pub use frame::{
    Actions, Camera, DEFAULT_DEPTH_SCALE, Dataset, DepthAt, EpisodeSpan, Frame, ImageAt, LeRobotRow,
};

use crate::error::Result;
use std::ops::Range;
use std::path::Path;

/// The formats [`open_input`] knows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InputFormat {
    /// viewbank's directory format (`cameras.json` + `frames.jsonl`).
    Directory,
    /// A LeRobot dataset (`meta/info.json`).
    LeRobot,
    /// An RLDS dataset as TFDS writes it (`dataset_info.json`, `features.json`, TFRecords).
    Rlds,
}

impl InputFormat {
    /// The format of the dataset at `path`.
    pub fn detect(path: &Path) -> InputFormat {
        if lerobot::is_lerobot(path) {
            InputFormat::LeRobot
        } else if rlds::is_rlds(path) {
            InputFormat::Rlds
        } else {
            InputFormat::Directory
        }
    }

    /// The format's name in messages.
    pub fn name(self) -> &'static str {
        match self {
            InputFormat::Directory => "viewbank directory",
            InputFormat::LeRobot => "LeRobot",
            InputFormat::Rlds => "RLDS",
        }
    }
}

/// The settings of every input format (each format reads its own; the options check refuses
/// flags of another format than the dataset's).
#[derive(Clone, Debug, Default)]
pub struct InputOptions {
    /// The directory format's settings.
    pub dir: dir::LoadOptions,
    /// LeRobot's settings.
    pub lerobot: lerobot::LeRobotOptions,
    /// RLDS's own settings (it shares the camera, calibration and chunk settings of
    /// [`InputOptions::lerobot`]).
    pub rlds: rlds::RldsOptions,
}

/// A dataset opened for a run: its metadata read, no frame parsed yet.
pub trait Input {
    /// Its format.
    fn format(&self) -> InputFormat;
    /// Frames in the whole dataset (all partitions).
    fn total_frames(&self) -> usize;
    /// The frames `window` (positions `0..total_frames()`), checked, as a [`Dataset`].
    fn load(&self, window: Range<usize>) -> Result<Dataset>;
    /// Every episode of the whole dataset as a contiguous range of frame positions, in order
    /// (they tile `0..total_frames()`); a frame without an episode, or an episode whose frames
    /// are not together, is a usage error (`--perturb-per episode`).
    fn episode_spans(&self) -> Result<Vec<EpisodeSpan>>;
}

impl Input for dir::Opened {
    fn format(&self) -> InputFormat {
        InputFormat::Directory
    }
    fn total_frames(&self) -> usize {
        dir::Opened::total_frames(self)
    }
    fn load(&self, window: Range<usize>) -> Result<Dataset> {
        dir::Opened::load(self, window)
    }
    fn episode_spans(&self) -> Result<Vec<EpisodeSpan>> {
        dir::Opened::episode_spans(self)
    }
}

impl Input for lerobot::Opened {
    fn format(&self) -> InputFormat {
        InputFormat::LeRobot
    }
    fn total_frames(&self) -> usize {
        lerobot::Opened::total_frames(self)
    }
    fn load(&self, window: Range<usize>) -> Result<Dataset> {
        lerobot::Opened::load(self, window)
    }
    fn episode_spans(&self) -> Result<Vec<EpisodeSpan>> {
        Ok(lerobot::Opened::episode_spans(self))
    }
}

impl Input for rlds::Opened {
    fn format(&self) -> InputFormat {
        InputFormat::Rlds
    }
    fn total_frames(&self) -> usize {
        rlds::Opened::total_frames(self)
    }
    fn load(&self, window: Range<usize>) -> Result<Dataset> {
        rlds::Opened::load(self, window)
    }
    fn episode_spans(&self) -> Result<Vec<EpisodeSpan>> {
        Ok(rlds::Opened::episode_spans(self))
    }
}

/// Detects the format of the dataset at `path` and opens it.
pub fn open_input(path: &Path, opts: &InputOptions) -> Result<Box<dyn Input>> {
    Ok(match InputFormat::detect(path) {
        InputFormat::Directory => Box::new(dir::open(path, opts.dir)?),
        InputFormat::LeRobot => Box::new(lerobot::open(path, &opts.lerobot)?),
        InputFormat::Rlds => Box::new(rlds::open(path, &opts.lerobot, &opts.rlds)?),
    })
}

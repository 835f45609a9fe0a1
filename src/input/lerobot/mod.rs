//! LeRobot datasets (`meta/info.json`, v2.1 and v3.0) as a `generate` input, read in Rust:
//! parquet through the `parquet` crate (only the needed columns and row groups), video through
//! the `ffmpeg` tool ([`crate::input::video`]), calibration from a camera table or per-frame columns.
//! docs/LEROBOT.md is the user's guide.
//!
//! **Frames.** The selected rows are those of episodes `--episodes A..B` whose frame index
//! within the episode is a multiple of `--every N`, in the dataset's global `index` order; each
//! row gives one frame per `--camera`, in the order given. A frame's id is
//! `{camera}/ep{episode:06}/{frame:06}`, its `frame_index` its position in that order.
//!
//! **Scale.** Episode metadata is read once (it is small); data rows are read only for the
//! frames of the run's window (a partition task's shards), plus the action chunk's look-ahead,
//! from the row groups whose `index` statistics meet them.

mod camera_plan;
mod depth;
pub mod episodes;
mod frames;
pub mod info;
mod options;
mod rows;
mod selection;

pub use crate::input::calibration::{
    CameraColumn, PoseConvention, droid_rotation, pose_from_column,
};
pub use options::{DEFAULT_CHUNK, EpisodeRange, LeRobotOptions};

use crate::error::{Error, Result};
use crate::input::frame::{Dataset, EpisodeSpan};
use camera_plan::{CameraPlan, camera_plan};
use episodes::Meta;
use info::{Feature, Info};
use selection::Selection;
use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

pub use crate::input::video::TOLERANCE_S;

/// A LeRobot episode's name in a bank (the frames' `episode`, the shards' `episodes`).
pub fn episode_name(index: u64) -> String {
    format!("ep{index:06}")
}

/// Whether `root` is a LeRobot dataset (has `meta/info.json`; whatever kind of file it is, so
/// that a FIFO or directory there is refused as such instead of read as another format).
pub fn is_lerobot(root: &Path) -> bool {
    std::fs::symlink_metadata(root.join("meta").join("info.json")).is_ok()
}

/// A LeRobot dataset opened for a run: everything but the data rows.
pub struct Opened {
    root: PathBuf,
    info: Info,
    meta: Meta,
    cameras: Vec<CameraPlan>,
    selection: Selection,
    opts: LeRobotOptions,
    digest: String,
    has_action: Option<usize>,
    has_state: Option<usize>,
}

/// Opens `root` for a run: reads the info, episodes and tasks, checks the cameras and the
/// calibration route. Usage errors (no calibration, unknown camera) are `Error::Config`;
/// `--every` and `--chunk` were checked with the other options.
pub fn open(root: &Path, opts: &LeRobotOptions) -> Result<Opened> {
    let info = Info::read(root)?;
    let keys = camera_keys(&info, opts)?;
    let depths = depth::pair_depth(&keys, &info, opts)?;
    let video_keys: Vec<String> = keys
        .iter()
        .chain(depths.iter().flatten().map(|d| &d.key))
        .filter(|k| info.features[k.as_str()].dtype == "video")
        .cloned()
        .collect();
    let meta = episodes::read(root, &info, &video_keys)?;
    let (table, table_bytes) =
        crate::input::cameras::read_camera_table(opts.calibration.as_deref())?;
    let cameras = keys
        .iter()
        .zip(depths)
        .map(|(k, depth)| camera_plan(k, &info, &table, opts).map(|c| CameraPlan { depth, ..c }))
        .collect::<Result<Vec<_>>>()?;
    let has_action = float_vector(&info, "action")?;
    let has_state = float_vector(&info, "observation.state")?;
    let mut h = blake3::Hasher::new();
    h.update(&info.bytes);
    for f in &meta.files {
        h.update(&crate::input::confine::read_regular(f)?);
    }
    h.update(&table_bytes);
    let selection = Selection::new(&meta, opts);
    if selection.rows == 0 {
        return Err(Error::Config(format!(
            "no frames selected: --episodes {} matches none of the dataset's {} episodes ({}..={})",
            opts.episodes
                .map(|r| format!("{}..{}", r.start, r.end))
                .unwrap_or_default(),
            meta.episodes.len(),
            meta.episodes.first().map_or(0, |e| e.index),
            meta.episodes.last().map_or(0, |e| e.index),
        )));
    }
    Ok(Opened {
        root: root.to_path_buf(),
        info,
        meta,
        cameras,
        selection,
        opts: opts.clone(),
        digest: h.finalize().to_hex().to_string(),
        has_action,
        has_state,
    })
}

/// The camera keys of a run: `--camera` (each checked to be a visual feature), or every
/// visual feature of the dataset (depth features are not cameras: `--depth-key` pairs them).
fn camera_keys(info: &Info, opts: &LeRobotOptions) -> Result<Vec<String>> {
    let keys: Vec<String> = if opts.cameras.is_empty() {
        info.features
            .iter()
            .filter(|(_, f)| f.is_visual())
            .map(|(k, _)| k.clone())
            .collect()
    } else {
        opts.cameras.clone()
    };
    if keys.is_empty() {
        return Err(Error::Dataset {
            msg: "the dataset has no video or image feature (other than depth maps)".into(),
            path: info.path.clone(),
        });
    }
    for k in &keys {
        info.feature(k, "video or image", Feature::is_visual)?;
    }
    Ok(keys)
}

/// The length of feature `name` when it is a float vector, `None` when absent.
fn float_vector(info: &Info, name: &str) -> Result<Option<usize>> {
    match info.features.get(name) {
        None => Ok(None),
        Some(f)
            if (f.dtype == "float32" || f.dtype == "float64")
                && f.shape.len() == 1
                && f.shape[0] > 0 =>
        {
            Ok(Some(f.shape[0]))
        }
        Some(f) => Err(Error::Dataset {
            msg: format!(
                "feature `{name}` is {} of shape {:?}; expected a float32 vector",
                f.dtype, f.shape
            ),
            path: info.path.clone(),
        }),
    }
}

impl Opened {
    /// Reserves, and frees at once, the action chunks of `frames` frames (`--chunk` × `dims`
    /// float32 and `--chunk` validity flags each), so that a `--chunk` the address space cannot
    /// hold is one [`Error::OutOfMemory`] naming it, before any row is read.
    fn reserve_actions(&self, frames: usize, dims: usize) -> Result<()> {
        let t = self.opts.chunk as u64;
        let bytes = (frames as u64)
            .saturating_mul(t)
            .saturating_mul(4 * dims as u64 + 1);
        let mut probe: Vec<u8> = Vec::new();
        probe
            .try_reserve_exact(usize::try_from(bytes).unwrap_or(usize::MAX))
            .map_err(|_| Error::OutOfMemory {
                what: format!(
                    "the action chunks of {frames} frames (--chunk {t} × {dims} float32 each; a smaller --chunk needs less)"
                ),
                bytes,
            })
    }

    /// Frames in the whole selection (all tasks together).
    pub fn total_frames(&self) -> usize {
        (self.selection.rows as usize) * self.cameras.len()
    }

    /// Every selected episode as a range of frame positions: its selected rows times the
    /// cameras (LeRobot episodes are contiguous in `index` order, so always together).
    pub fn episode_spans(&self) -> Vec<EpisodeSpan> {
        let nc = self.cameras.len();
        let sel = &self.selection;
        sel.episodes
            .iter()
            .zip(&sel.prefix)
            .map(|(&(pos, rows), &before)| EpisodeSpan {
                episode: episode_name(self.meta.episodes[pos].index),
                frames: before as usize * nc..(before + rows) as usize * nc,
            })
            .collect()
    }

    /// Loads the frames `window` (positions in the selection) as a [`Dataset`].
    pub fn load(&self, window: Range<usize>) -> Result<Dataset> {
        let nc = self.cameras.len();
        let every = self.opts.every as u64;
        let rows = if window.is_empty() {
            0..0
        } else {
            (window.start / nc) as u64..((window.end - 1) / nc + 1) as u64
        };
        if let Some(d) = self.has_action {
            self.reserve_actions(window.len(), d)?;
        }
        let data = self.read_rows(rows.clone())?;
        let mut frames = Vec::with_capacity(window.len());
        for pos in window.clone() {
            let (ep_pos, j) = self.selection.row((pos / nc) as u64, every);
            let cam = &self.cameras[pos % nc];
            frames.push(self.frame(pos, &self.meta.episodes[ep_pos], j, cam, &data)?);
        }
        let chunk = self.opts.chunk;
        let mut source = serde_json::json!({
            "kind": "lerobot",
            "codebase_version": self.info.version.name(),
            "fps": self.info.fps,
            "cameras": self.cameras.iter().map(|c| c.key.clone()).collect::<Vec<_>>(),
            "every": self.opts.every,
            "episodes": self.opts.episodes.map(|r| serde_json::json!([r.start, r.end])),
            "chunk": self.has_action.map(|_| chunk),
            "calibration": {
                "table": self.opts.calibration.is_some(),
                "calibration_size": self.opts.calibration_size.map(|(w, h)| [w, h]),
                "intrinsics_columns": self.cameras.iter().filter_map(|c| c.k_column.clone().map(|k| (c.key.clone(), k))).collect::<BTreeMap<_, _>>(),
                "pose_columns": self.cameras.iter().filter_map(|c| c.pose_column.clone().map(|k| (c.key.clone(), k))).collect::<BTreeMap<_, _>>(),
                "pose_convention": self.cameras.iter().any(|c| c.pose_column.is_some()).then(|| self.opts.pose_convention.name()),
            },
            "tasks": self.meta.tasks.iter().map(|(i, t)| (i.to_string(), t.clone())).collect::<BTreeMap<_, _>>(),
        });
        let depth_keys: BTreeMap<&str, &str> = self
            .cameras
            .iter()
            .filter_map(|c| c.depth.as_ref().map(|d| (c.key.as_str(), d.key.as_str())))
            .collect();
        if !depth_keys.is_empty() {
            source["depth_keys"] = serde_json::json!(depth_keys);
        }
        Ok(Dataset {
            root: self.root.clone(),
            cameras: BTreeMap::new(),
            frames,
            first_frame: window.start,
            total_frames: self.total_frames(),
            actions_shape: self.has_action.map(|d| (chunk, d)),
            state_len: self.has_state,
            digest: self.digest.clone(),
            manifest_path: self.info.path.clone(),
            source: Some(source),
        })
    }
}

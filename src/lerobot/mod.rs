//! LeRobot datasets (`meta/info.json`, v2.1 and v3.0) as a `generate` input, read in Rust:
//! parquet through the `parquet` crate (only the needed columns and row groups), video through
//! the `ffmpeg` tool ([`crate::video`]), calibration from a camera table or per-frame columns.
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

pub mod decode;
pub mod episodes;
pub mod info;
pub mod table;

use crate::camera::Intrinsics;
use crate::dataset::{Actions, Camera, Dataset, Frame, ImageAt, LeRobotRow, LoadOptions};
use crate::error::{Error, Result};
use crate::transform::{parse_pose, rigid, rigid_inverse};
use episodes::{Episode, Meta};
use info::{Feature, Info};
use nalgebra::{Matrix3, Matrix4, Rotation3, Vector3};
use std::collections::{BTreeMap, HashMap};
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use table::{Table, as_f64, as_i64, flatten_f64, get, kind};

/// Default `--chunk`: action rows per frame.
pub const DEFAULT_CHUNK: usize = 16;
/// LeRobot's timestamp tolerance, seconds (a video frame matches a row within it).
pub const TOLERANCE_S: f64 = 1e-4;

/// Whether `root` is a LeRobot dataset (has `meta/info.json`).
pub fn is_lerobot(root: &Path) -> bool {
    root.join("meta").join("info.json").is_file()
}

/// How a per-frame pose column maps points.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PoseConvention {
    /// A 4×4 camera pose: maps camera-frame points into the robot frame.
    RobotFromCam,
    /// A 4×4 extrinsic matrix: maps robot-frame points into the camera frame.
    CamFromRobot,
    /// DROID's 6-vector `[x, y, z, rx, ry, rz]`: the camera pose (camera → robot base), with
    /// scipy's *extrinsic* `"xyz"` Euler angles in radians: `R = Rz(rz)·Ry(ry)·Rx(rx)`.
    DroidXyzEuler,
}

impl PoseConvention {
    /// The flag value.
    pub fn name(self) -> &'static str {
        match self {
            PoseConvention::RobotFromCam => "robot_from_cam",
            PoseConvention::CamFromRobot => "cam_from_robot",
            PoseConvention::DroidXyzEuler => "droid-xyz-euler",
        }
    }

    /// Numbers per row the column must hold.
    fn values(self) -> usize {
        match self {
            PoseConvention::DroidXyzEuler => 6,
            _ => 16,
        }
    }
}

impl FromStr for PoseConvention {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        Ok(match s {
            "robot_from_cam" => PoseConvention::RobotFromCam,
            "cam_from_robot" => PoseConvention::CamFromRobot,
            "droid-xyz-euler" => PoseConvention::DroidXyzEuler,
            _ => {
                return Err(format!(
                    "`{s}` is not one of robot_from_cam, cam_from_robot, droid-xyz-euler"
                ));
            }
        })
    }
}

/// `[CAMERA=]COLUMN`: a per-frame column, for one camera or (bare) for the only camera.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CameraColumn {
    /// The camera key, when given.
    pub camera: Option<String>,
    /// The column (feature) name.
    pub column: String,
}

impl FromStr for CameraColumn {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let (camera, column) = match s.split_once('=') {
            Some((c, col)) => (Some(c.to_string()), col.to_string()),
            None => (None, s.to_string()),
        };
        if column.is_empty() || camera.as_deref() == Some("") {
            return Err(format!("`{s}` is not [CAMERA=]COLUMN"));
        }
        Ok(CameraColumn { camera, column })
    }
}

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
        out
    }
}

/// What the calibration of one camera comes from.
struct CameraPlan {
    key: String,
    feature: Feature,
    width: u32,
    height: u32,
    /// K from the table, already at the video size.
    table_k: Option<Intrinsics>,
    table_pose: Option<Matrix4<f64>>,
    k_column: Option<String>,
    pose_column: Option<String>,
    /// Scale per axis of column K to the video size.
    k_scale: Option<((u32, u32), (u32, u32))>,
}

/// One data row's values that frames need.
#[derive(Clone, Debug)]
struct RowData {
    episode_index: i64,
    frame_index: i64,
    timestamp: f32,
    task_index: i64,
    action: Option<Vec<f32>>,
    state: Option<Vec<f32>>,
    /// Values of each calibration column, by column name.
    calib: BTreeMap<String, Vec<f64>>,
}

/// The selected rows: per selected episode (position in `meta.episodes`), how many rows.
struct Selection {
    /// `(episode position, selected rows)` in order.
    episodes: Vec<(usize, u64)>,
    /// Selected rows before each entry of `episodes`.
    prefix: Vec<u64>,
    rows: u64,
}

impl Selection {
    fn new(meta: &Meta, opts: &LeRobotOptions) -> Selection {
        let every = opts.every.max(1) as u64;
        let (mut episodes, mut prefix, mut rows) = (Vec::new(), Vec::new(), 0u64);
        for (pos, e) in meta.episodes.iter().enumerate() {
            if let Some(r) = opts.episodes
                && !(r.start..r.end).contains(&e.index)
            {
                continue;
            }
            let n = e.length.div_ceil(every);
            if n == 0 {
                continue;
            }
            episodes.push((pos, n));
            prefix.push(rows);
            rows += n;
        }
        Selection {
            episodes,
            prefix,
            rows,
        }
    }

    /// The `(episode position, frame within the episode)` of selected row `p`.
    fn row(&self, p: u64, every: u64) -> (usize, u64) {
        let i = self.prefix.partition_point(|&x| x <= p) - 1;
        (self.episodes[i].0, (p - self.prefix[i]) * every)
    }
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
/// calibration route. Usage errors (no calibration, unknown camera) are `Error::Config`.
pub fn open(root: &Path, opts: &LeRobotOptions) -> Result<Opened> {
    let info = Info::read(root)?;
    if opts.every == 0 {
        return Err(Error::Config("--every must be at least 1".into()));
    }
    if opts.chunk == 0 {
        return Err(Error::Config("--chunk must be at least 1".into()));
    }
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
            msg: "the dataset has no video or image feature".into(),
            path: info.path.clone(),
        });
    }
    for k in &keys {
        info.feature(k, "video or image", Feature::is_visual)?;
    }
    let video_keys: Vec<String> = keys
        .iter()
        .filter(|k| info.features[k.as_str()].dtype == "video")
        .cloned()
        .collect();
    let meta = episodes::read(root, &info, &video_keys)?;
    let (table, table_bytes) = match &opts.calibration {
        None => (BTreeMap::new(), Vec::new()),
        Some(p) => {
            let bytes = std::fs::read(p).map_err(|e| Error::io("reading calibration", p, e))?;
            (
                crate::dataset::parse_cameras(&bytes, p, LoadOptions::default())?,
                bytes,
            )
        }
    };
    let cameras = keys
        .iter()
        .map(|k| camera_plan(k, &info, &table, opts))
        .collect::<Result<Vec<_>>>()?;
    let vector = |name: &str| -> Result<Option<usize>> {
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
    };
    let has_action = vector("action")?;
    let has_state = vector("observation.state")?;
    let mut h = blake3::Hasher::new();
    h.update(&info.bytes);
    for f in &meta.files {
        h.update(&std::fs::read(f).map_err(|e| Error::io("reading", f, e))?);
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

fn pick_column(
    cols: &[CameraColumn],
    key: &str,
    n_cameras: usize,
    flag: &str,
) -> Result<Option<String>> {
    let mut found = None;
    for c in cols {
        match &c.camera {
            Some(cam) if cam == key => found = Some(c.column.clone()),
            Some(_) => {}
            None if n_cameras == 1 => found = Some(c.column.clone()),
            None => {
                return Err(Error::Config(format!(
                    "{flag} {}: with several cameras, name the camera: {flag} CAMERA=COLUMN",
                    c.column
                )));
            }
        }
    }
    Ok(found)
}

const CALIBRATION_WAYS: &str = "give it one of three ways: --calibration cameras.json (viewbank's camera table keyed by the camera key), or per-frame columns --intrinsics-column [CAMERA=]COLUMN with --pose-column [CAMERA=]COLUMN and --pose-convention robot_from_cam|cam_from_robot|droid-xyz-euler (docs/LEROBOT.md)";

fn camera_plan(
    key: &str,
    info: &Info,
    table: &BTreeMap<String, Camera>,
    opts: &LeRobotOptions,
) -> Result<CameraPlan> {
    let feature = info.features[key].clone();
    let (width, height) = feature.image_size().ok_or_else(|| Error::Dataset {
        msg: format!(
            "feature `{key}` has shape {:?}; expected [height, width, 3]",
            feature.shape
        ),
        path: info.path.clone(),
    })?;
    let n = opts.cameras.len().max(1);
    let k_column = pick_column(&opts.intrinsics_columns, key, n, "--intrinsics-column")?;
    let pose_column = pick_column(&opts.pose_columns, key, n, "--pose-column")?;
    for (col, want, what) in [
        (&k_column, 9usize, "3×3 intrinsics"),
        (
            &pose_column,
            opts.pose_convention.values(),
            opts.pose_convention.name(),
        ),
    ] {
        if let Some(c) = col {
            info.feature(
                c,
                &format!("a numeric column of {want} values ({what})"),
                |f| f.len() == want && f.dtype.starts_with("float"),
            )?;
        }
    }
    let video = (width, height);
    let entry = table.get(key);
    if let (Some(cal), Some(cam)) = (opts.calibration_size, entry)
        && cal != (cam.width, cam.height)
    {
        return Err(Error::Config(format!(
            "camera `{key}`: --calibration-size {}x{} but the calibration table says {}x{}",
            cal.0, cal.1, cam.width, cam.height
        )));
    }
    let table_k = match entry {
        Some(cam) if (cam.width, cam.height) == video => Some(cam.k),
        Some(cam) if opts.calibration_size.is_some() => {
            Some(cam.k.scaled(cam.width, cam.height, width, height))
        }
        Some(cam) => {
            return Err(Error::Camera {
                camera: key.to_string(),
                msg: format!(
                    "calibrated at {}x{} but the video is {width}x{height}; pass --calibration-size {}x{} to rescale K",
                    cam.width, cam.height, cam.width, cam.height
                ),
                path: opts.calibration.clone().unwrap_or_default(),
            });
        }
        None => None,
    };
    if (k_column.is_none() && table_k.is_none()) || (pose_column.is_none() && entry.is_none()) {
        let missing = if k_column.is_none() && table_k.is_none() {
            "intrinsics"
        } else {
            "extrinsics"
        };
        return Err(Error::Config(format!(
            "camera `{key}` has no calibration ({missing}); {CALIBRATION_WAYS}"
        )));
    }
    let k_scale = opts
        .calibration_size
        .filter(|&c| c != video)
        .map(|c| (c, video));
    Ok(CameraPlan {
        key: key.to_string(),
        feature,
        width,
        height,
        table_k,
        table_pose: entry.map(|c| c.cam_from_robot),
        k_column,
        pose_column,
        k_scale,
    })
}

impl Opened {
    /// Frames in the whole selection (all tasks together).
    pub fn total_frames(&self) -> usize {
        (self.selection.rows as usize) * self.cameras.len()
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
        let data = self.read_rows(rows.clone())?;
        let mut frames = Vec::with_capacity(window.len());
        for pos in window.clone() {
            let (ep_pos, j) = self.selection.row((pos / nc) as u64, every);
            let cam = &self.cameras[pos % nc];
            frames.push(self.frame(pos, &self.meta.episodes[ep_pos], j, cam, &data)?);
        }
        let chunk = self.opts.chunk;
        let source = serde_json::json!({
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

    /// Global index ranges (per data file) that selected rows `rows` need, with the action look-ahead.
    fn needed(&self, rows: Range<u64>) -> BTreeMap<PathBuf, Vec<Range<u64>>> {
        let every = self.opts.every as u64;
        let ahead = if self.has_action.is_some() {
            self.opts.chunk as u64
        } else {
            1
        };
        let mut out: BTreeMap<PathBuf, Vec<Range<u64>>> = BTreeMap::new();
        let mut p = rows.start;
        while p < rows.end {
            let (ep_pos, j) = self.selection.row(p, every);
            let e = &self.meta.episodes[ep_pos];
            let i = self.selection.prefix.partition_point(|&x| x <= p) - 1;
            let last_p =
                (self.selection.prefix[i] + self.selection.episodes[i].1).min(rows.end) - 1;
            let j_last = (last_p - self.selection.prefix[i]) * every;
            let range = e.from_index + j..e.from_index + (j_last + ahead).min(e.length);
            out.entry(e.data_file.clone()).or_default().push(range);
            p = last_p + 1;
        }
        out
    }

    fn read_rows(&self, rows: Range<u64>) -> Result<HashMap<u64, RowData>> {
        let mut data = HashMap::new();
        if rows.is_empty() {
            return Ok(data);
        }
        let mut cols: Vec<String> = [
            "index",
            "episode_index",
            "frame_index",
            "timestamp",
            "task_index",
        ]
        .map(String::from)
        .to_vec();
        if self.has_action.is_some() {
            cols.push("action".into());
        }
        if self.has_state.is_some() {
            cols.push("observation.state".into());
        }
        let calib: Vec<String> = self
            .cameras
            .iter()
            .flat_map(|c| c.k_column.iter().chain(c.pose_column.iter()).cloned())
            .collect::<std::collections::BTreeSet<_>>()
            .into_iter()
            .collect();
        cols.extend(calib.iter().cloned());
        let names: Vec<&str> = cols.iter().map(String::as_str).collect();
        for (file, ranges) in self.needed(rows) {
            let t = Table::open(&file)?;
            let lo = ranges.iter().map(|r| r.start).min().unwrap_or(0);
            let hi = ranges.iter().map(|r| r.end).max().unwrap_or(0);
            t.for_each_row(&names, Some(lo..hi), |row| {
                let Some(index) = get(row, "index")
                    .and_then(as_i64)
                    .and_then(|i| u64::try_from(i).ok())
                else {
                    return Err(t.error("a row without an integer `index`"));
                };
                if ranges.iter().any(|r| r.contains(&index)) {
                    data.insert(index, self.row_data(&t, row, index, &calib)?);
                }
                Ok(true)
            })?;
        }
        Ok(data)
    }

    fn row_data(
        &self,
        t: &Table,
        row: &parquet::record::Row,
        index: u64,
        calib: &[String],
    ) -> Result<RowData> {
        let int = |c: &str| {
            get(row, c)
                .and_then(as_i64)
                .ok_or_else(|| t.error(format!("row index {index}: `{c}` must be an integer")))
        };
        let floats = |c: &str, n: usize| -> Result<Vec<f64>> {
            let f = get(row, c).ok_or_else(|| t.error(format!("row index {index}: no `{c}`")))?;
            let mut out = Vec::new();
            flatten_f64(f, &mut out)
                .filter(|_| out.len() == n)
                .ok_or_else(|| {
                    t.error(format!(
                        "row index {index}: `{c}` is {}; expected {n} numbers",
                        kind(f)
                    ))
                })?;
            Ok(out)
        };
        let f32s = |c: &str, n: Option<usize>| -> Result<Option<Vec<f32>>> {
            n.map(|n| floats(c, n).map(|v| v.into_iter().map(|x| x as f32).collect()))
                .transpose()
        };
        let timestamp = get(row, "timestamp")
            .and_then(as_f64)
            .filter(|x| x.is_finite())
            .ok_or_else(|| t.error(format!("row index {index}: `timestamp` must be a number")))?;
        let mut cal = BTreeMap::new();
        for c in calib {
            let n = self.info.features.get(c).map_or(0, Feature::len);
            cal.insert(c.clone(), floats(c, n)?);
        }
        Ok(RowData {
            episode_index: int("episode_index")?,
            frame_index: int("frame_index")?,
            timestamp: timestamp as f32,
            task_index: int("task_index")?,
            action: f32s("action", self.has_action)?,
            state: f32s("observation.state", self.has_state)?,
            calib: cal,
        })
    }

    fn frame(
        &self,
        pos: usize,
        e: &Episode,
        j: u64,
        cam: &CameraPlan,
        data: &HashMap<u64, RowData>,
    ) -> Result<Frame> {
        let id = format!("{}/ep{:06}/{:06}", cam.key, e.index, j);
        let index = e.from_index + j;
        let err = |msg: String, path: &Path| Error::Frame {
            frame_id: id.clone(),
            msg: format!("episode {}, frame {j}: {msg}", e.index),
            path: path.to_path_buf(),
        };
        let row = data
            .get(&index)
            .ok_or_else(|| err(format!("no data row with index {index}"), &e.data_file))?;
        if row.episode_index != e.index as i64 || row.frame_index != j as i64 {
            return Err(err(
                format!(
                    "the row with index {index} is episode {} frame {}; the episode metadata puts episode {} frame {j} there",
                    row.episode_index, row.frame_index, e.index
                ),
                &e.data_file,
            ));
        }
        let (k, cam_from_robot) = self
            .calibration(cam, row)
            .map_err(|m| err(m, &e.data_file))?;
        let (image, image_at) = match e.videos.get(&cam.key) {
            Some(v) => (
                v.file.clone(),
                ImageAt::VideoTime(v.from_timestamp_s + f64::from(row.timestamp)),
            ),
            None => (
                e.data_file.clone(),
                ImageAt::ParquetRow {
                    column: cam.key.clone(),
                    index,
                },
            ),
        };
        let instruction = self
            .meta
            .tasks
            .get(&row.task_index)
            .cloned()
            .ok_or_else(|| {
                err(
                    format!(
                        "task_index {} is not in the dataset's tasks",
                        row.task_index
                    ),
                    &self.info.path,
                )
            })?;
        let (actions, action_valid) = match self.has_action {
            None => (None, None),
            Some(d) => {
                let (a, v) = self
                    .action_chunk(e, j, d, data)
                    .map_err(|m| err(m, &e.data_file))?;
                (Some(a), Some(v))
            }
        };
        Ok(Frame {
            index: pos,
            line: 0,
            id,
            camera: cam.key.clone(),
            image,
            image_at,
            depth: None,
            width: cam.width,
            height: cam.height,
            k,
            cam_from_robot,
            depth_scale: crate::dataset::DEFAULT_DEPTH_SCALE,
            episode: Some(format!("ep{:06}", e.index)),
            instruction: Some(instruction),
            actions,
            action_valid,
            state: row.state.clone(),
            lerobot: Some(LeRobotRow {
                index: index as i64,
                episode_index: row.episode_index,
                frame_index: row.frame_index,
                timestamp: row.timestamp,
                task_index: row.task_index,
            }),
        })
    }

    /// The `--chunk` actions of episode `e` from its frame `j` on (the last one repeated past
    /// the episode's end) and which positions are real.
    fn action_chunk(
        &self,
        e: &Episode,
        j: u64,
        dims: usize,
        data: &HashMap<u64, RowData>,
    ) -> std::result::Result<(Actions, Vec<bool>), String> {
        let t = self.opts.chunk;
        let (mut values, mut valid) = (Vec::with_capacity(t * dims), Vec::with_capacity(t));
        for step in 0..t as u64 {
            let index = e.from_index + (j + step).min(e.length - 1);
            let r = data
                .get(&index)
                .ok_or_else(|| format!("no data row with index {index}"))?;
            values.extend(r.action.clone().unwrap_or_default());
            valid.push(j + step < e.length);
        }
        Ok((
            Actions {
                steps: t,
                dims,
                data: values,
            },
            valid,
        ))
    }

    fn calibration(
        &self,
        cam: &CameraPlan,
        row: &RowData,
    ) -> std::result::Result<(Intrinsics, Matrix4<f64>), String> {
        let k = match &cam.k_column {
            None => cam.table_k.ok_or("no intrinsics")?,
            Some(c) => {
                let v = &row.calib[c];
                let rows: Vec<Vec<f64>> = v.chunks(3).map(<[f64]>::to_vec).collect();
                let k = Intrinsics::from_json(&serde_json::json!(rows))
                    .map_err(|m| format!("`{c}`: {m}"))?;
                match cam.k_scale {
                    Some(((w0, h0), (w1, h1))) => k.scaled(w0, h0, w1, h1),
                    None => k,
                }
            }
        };
        let pose = match &cam.pose_column {
            None => cam.table_pose.ok_or("no extrinsics")?,
            Some(c) => pose_from_column(&row.calib[c], self.opts.pose_convention)
                .map_err(|m| format!("`{c}` ({}): {m}", self.opts.pose_convention.name()))?,
        };
        let _ = &cam.feature;
        Ok((k, pose))
    }
}

/// The `cam_from_robot` a pose column's values give under `convention`.
pub fn pose_from_column(
    v: &[f64],
    convention: PoseConvention,
) -> std::result::Result<Matrix4<f64>, String> {
    let robot_from_cam = |m: Matrix4<f64>| rigid_inverse(&m);
    match convention {
        PoseConvention::DroidXyzEuler => {
            if v.len() != 6 || v.iter().any(|x| !x.is_finite()) {
                return Err(format!("expected 6 finite numbers, found {v:?}"));
            }
            let r = droid_rotation(v[3], v[4], v[5]);
            let m = rigid(&r, &Vector3::new(v[0], v[1], v[2]));
            // Through the same checks as a table pose (bounds, rigidity).
            let rows: Vec<Vec<f64>> = (0..4)
                .map(|i| (0..4).map(|j| m[(i, j)]).collect())
                .collect();
            Ok(robot_from_cam(parse_pose(&serde_json::json!(rows))?))
        }
        _ => {
            let rows: Vec<Vec<f64>> = v.chunks(4).map(<[f64]>::to_vec).collect();
            let m = parse_pose(&serde_json::json!(rows))?;
            Ok(if convention == PoseConvention::RobotFromCam {
                robot_from_cam(m)
            } else {
                m
            })
        }
    }
}

/// scipy's `Rotation.from_euler("xyz", [rx, ry, rz])` (lowercase = extrinsic axes):
/// `R = Rz(rz) · Ry(ry) · Rx(rx)`.
pub fn droid_rotation(rx: f64, ry: f64, rz: f64) -> Matrix3<f64> {
    let x = Rotation3::from_axis_angle(&Vector3::x_axis(), rx);
    let y = Rotation3::from_axis_angle(&Vector3::y_axis(), ry);
    let z = Rotation3::from_axis_angle(&Vector3::z_axis(), rz);
    *(z * y * x).matrix()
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

    #[test]
    fn camera_columns_parse() {
        assert_eq!(
            "observation.images.front=observation.front.k".parse(),
            Ok(CameraColumn {
                camera: Some("observation.images.front".into()),
                column: "observation.front.k".into()
            })
        );
        assert_eq!(
            "k".parse(),
            Ok(CameraColumn {
                camera: None,
                column: "k".into()
            })
        );
        assert!("=k".parse::<CameraColumn>().is_err());
    }

    #[test]
    fn droid_euler_is_extrinsic_xyz() {
        // Extrinsic x then z by 90°: x → x → y; y → z → z... check on basis vectors.
        let r = droid_rotation(
            std::f64::consts::FRAC_PI_2,
            0.0,
            std::f64::consts::FRAC_PI_2,
        );
        // Rx(90°) maps y → z, then Rz(90°) keeps z: so R·y = z.
        let ry = r * Vector3::y();
        assert!((ry - Vector3::z()).norm() < 1e-12, "{ry}");
        // Rx keeps x, Rz(90°) maps x → y: R·x = y.
        let rx = r * Vector3::x();
        assert!((rx - Vector3::y()).norm() < 1e-12, "{rx}");
    }

    #[test]
    fn pose_conventions_agree() {
        let r = droid_rotation(0.3, -0.2, 1.1);
        let t = Vector3::new(0.5, -0.1, 0.8);
        let robot_from_cam = rigid(&r, &t);
        let flat: Vec<f64> = (0..4)
            .flat_map(|i| (0..4).map(move |j| robot_from_cam[(i, j)]))
            .collect();
        let a = pose_from_column(&flat, PoseConvention::RobotFromCam).unwrap();
        let b = pose_from_column(
            &[0.5, -0.1, 0.8, 0.3, -0.2, 1.1],
            PoseConvention::DroidXyzEuler,
        )
        .unwrap();
        let inv = rigid_inverse(&robot_from_cam);
        let flat_inv: Vec<f64> = (0..4)
            .flat_map(|i| (0..4).map(move |j| inv[(i, j)]))
            .collect();
        let c = pose_from_column(&flat_inv, PoseConvention::CamFromRobot).unwrap();
        assert!((a - inv).norm() < 1e-12 && (b - inv).norm() < 1e-12 && (c - inv).norm() < 1e-12);
        assert!(pose_from_column(&[0.0; 6][..5], PoseConvention::DroidXyzEuler).is_err());
    }
}

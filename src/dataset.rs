//! The input dataset: a directory with `cameras.json` (calibration per camera) and
//! `frames.jsonl` (one frame per non-empty line). See docs/FORMAT.md.
//!
//! Everything that can be checked without decoding pixels is checked here, up front, so that a
//! bad manifest fails before any work is done and before anything is written.

use crate::camera::Intrinsics;
use crate::error::{Error, Result};
use crate::transform::{parse_pose, rigid_inverse};
use nalgebra::Matrix4;
use serde_json::{Map, Value};

use std::collections::{BTreeMap, HashSet};
use std::path::{Component, Path, PathBuf};

/// Default metres per 16-bit depth unit.
pub const DEFAULT_DEPTH_SCALE: f64 = 0.001;

const CAMERA_KEYS: &[&str] = &[
    "width",
    "height",
    "K",
    "robot_from_cam",
    "cam_from_robot",
    "depth_scale",
];
const FRAME_KEYS: &[&str] = &[
    "id",
    "image",
    "camera",
    "depth",
    "K",
    "robot_from_cam",
    "cam_from_robot",
    "episode",
    "instruction",
    "actions",
    "state",
];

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
    /// The file the image is in: an image file, a video, or a LeRobot data parquet.
    pub image: PathBuf,
    /// Where in `image` the frame's pixels are.
    pub image_at: ImageAt,
    /// Resolved depth path, if any.
    pub depth: Option<PathBuf>,
    /// Image width, pixels (the camera's).
    pub width: u32,
    /// Image height, pixels (the camera's).
    pub height: u32,
    /// Intrinsics K (pixels): the camera's, or the frame's `K` override.
    pub k: Intrinsics,
    /// Extrinsics, robot frame → camera frame: the camera's, or the frame's override.
    pub cam_from_robot: Matrix4<f64>,
    /// Metres per 16-bit PNG depth unit (the camera's).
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
}

/// The LeRobot row a frame came from: joins a bank frame back to its dataset row.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LeRobotRow {
    /// The row's global `index`.
    pub index: i64,
    /// `episode_index`.
    pub episode_index: i64,
    /// `frame_index`: the row's position within its episode.
    pub frame_index: i64,
    /// `timestamp`: seconds since the episode's start.
    pub timestamp: f32,
    /// `task_index`.
    pub task_index: i64,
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

/// Options of [`Dataset::load`].
#[derive(Clone, Copy, Debug, Default)]
pub struct LoadOptions {
    /// Unknown keys are an error (`--strict-manifest`).
    pub strict: bool,
}

impl Dataset {
    /// Loads and validates `root/cameras.json` and `root/frames.jsonl`.
    pub fn load(root: &Path, opts: LoadOptions) -> Result<Dataset> {
        Self::load_window(root, opts, |n| 0..n)
    }

    /// Loads the frames `window(n)` of a manifest of `n` frames (a partition task's shards):
    /// one streaming pass hashes `frames.jsonl` and records where each non-empty line starts
    /// (a compact line-offset index, 12 bytes a line), then only the window's lines are read
    /// and parsed. Checks across frames (duplicate ids, consistent actions/state) cover the
    /// window; with the whole manifest loaded that is every frame, and a partitioned bank's
    /// shards are checked against each other by `viewbank index` and `verify`.
    pub fn load_window(
        root: &Path,
        opts: LoadOptions,
        window: impl FnOnce(usize) -> std::ops::Range<usize>,
    ) -> Result<Dataset> {
        let cameras_path = root.join("cameras.json");
        let frames_path = root.join("frames.jsonl");
        let cameras_bytes = read_regular(&cameras_path)?;
        let cameras = parse_cameras(&cameras_bytes, &cameras_path, opts)?;
        let mut h = blake3::Hasher::new();
        h.update(&cameras_bytes);
        let lines = LineIndex::build(&frames_path, &mut h)?;
        if lines.starts.is_empty() {
            return Err(Error::Dataset {
                msg: "empty manifest: no frames".into(),
                path: frames_path,
            });
        }
        let total = lines.starts.len();
        let window = window(total);
        let text = lines.read(&frames_path, window.clone())?;
        let frames = parse_window(
            &text,
            &lines,
            window.start,
            root,
            &frames_path,
            &cameras,
            opts,
        )?;
        if frames.len() != window.len() {
            return Err(Error::Internal(format!(
                "read {} manifest lines for a window of {}",
                frames.len(),
                window.len()
            )));
        }
        if frames.is_empty() {
            return Ok(Dataset {
                root: root.to_path_buf(),
                cameras,
                frames,
                first_frame: window.start,
                total_frames: total,
                actions_shape: None,
                state_len: None,
                digest: h.finalize().to_hex().to_string(),
                manifest_path: frames_path,
                source: None,
            });
        }

        let actions_shape = consistent(&frames, &frames_path, "actions", |f| {
            f.actions.as_ref().map(|a| vec![a.steps, a.dims])
        })?
        .map(|s| (s[0], s[1]));
        let state_len = consistent(&frames, &frames_path, "state", |f| {
            f.state.as_ref().map(|s| vec![s.len()])
        })?
        .map(|s| s[0]);

        Ok(Dataset {
            root: root.to_path_buf(),
            cameras,
            first_frame: window.start,
            total_frames: total,
            frames,
            actions_shape,
            state_len,
            digest: h.finalize().to_hex().to_string(),
            manifest_path: frames_path,
            source: None,
        })
    }
}

/// Parses the manifest lines of a window (`text`, starting at non-empty line `first`): each
/// frame checked, its paths confined to the dataset, ids unique within the window.
fn parse_window(
    text: &str,
    lines: &LineIndex,
    first: usize,
    root: &Path,
    frames_path: &Path,
    cameras: &BTreeMap<String, Camera>,
    opts: LoadOptions,
) -> Result<Vec<Frame>> {
    let mut confinement = Confinement::new(root)?;
    let mut frames = Vec::new();
    let mut ids = HashSet::new();
    for (i, line) in text
        .split('\n')
        .filter(|l| !l.trim_start_matches('\u{feff}').trim().is_empty())
        .enumerate()
    {
        let line_no = lines.line_nos[first + i] as usize;
        let line = line.strip_suffix('\r').unwrap_or(line);
        let line = if first + i == 0 {
            line.strip_prefix('\u{feff}').unwrap_or(line)
        } else {
            line
        };
        let frame = parse_frame(line, line_no, first + i, root, frames_path, cameras, opts)?;
        for p in std::iter::once(&frame.image).chain(frame.depth.as_ref()) {
            confinement.check(p).map_err(|msg| Error::Manifest {
                line: line_no,
                frame_id: Some(frame.id.clone()),
                msg,
                path: frames_path.to_path_buf(),
            })?;
        }
        if !ids.insert(frame.id.clone()) {
            return Err(Error::Manifest {
                line: line_no,
                frame_id: Some(frame.id),
                msg: "duplicate frame id".into(),
                path: frames_path.to_path_buf(),
            });
        }
        frames.push(frame);
    }
    Ok(frames)
}

/// Where each non-empty line of a manifest starts, built in one streaming pass that also
/// feeds the bytes to the dataset digest.
struct LineIndex {
    /// Byte offset of each non-empty line.
    starts: Vec<u64>,
    /// Its 1-based line number.
    line_nos: Vec<u32>,
    /// The file's length, bytes.
    len: u64,
}

impl LineIndex {
    fn build(path: &Path, digest: &mut blake3::Hasher) -> Result<LineIndex> {
        use std::io::BufRead;
        let file = crate::imageio::open_regular(path).map_err(|msg| Error::Dataset {
            msg: format!("manifest: {msg}"),
            path: path.to_path_buf(),
        })?;
        let mut reader = std::io::BufReader::with_capacity(1 << 20, file);
        let (mut starts, mut line_nos) = (Vec::new(), Vec::new());
        let (mut offset, mut line_no) = (0u64, 0u32);
        let mut line = Vec::new();
        loop {
            line.clear();
            let n = reader
                .read_until(b'\n', &mut line)
                .map_err(|e| Error::io("reading manifest", path, e))?;
            if n == 0 {
                break;
            }
            digest.update(&line);
            line_no = line_no.checked_add(1).ok_or_else(|| Error::Dataset {
                msg: "manifest has more than 4294967295 lines".into(),
                path: path.to_path_buf(),
            })?;
            let body = if offset == 0 {
                line.strip_prefix(b"\xef\xbb\xbf").unwrap_or(&line)
            } else {
                &line[..]
            };
            if !body.iter().all(u8::is_ascii_whitespace) {
                starts.push(offset);
                line_nos.push(line_no);
            }
            offset += n as u64;
        }
        Ok(LineIndex {
            starts,
            line_nos,
            len: offset,
        })
    }

    /// The text of the non-empty lines `window` (with any empty lines between them).
    fn read(&self, path: &Path, window: std::ops::Range<usize>) -> Result<String> {
        use std::io::{Read, Seek, SeekFrom};
        if window.is_empty() {
            return Ok(String::new());
        }
        let start = self.starts[window.start];
        let end = self.starts.get(window.end).copied().unwrap_or(self.len);
        let mut file =
            std::fs::File::open(path).map_err(|e| Error::io("reading manifest", path, e))?;
        file.seek(SeekFrom::Start(start))
            .map_err(|e| Error::io("reading manifest", path, e))?;
        let mut bytes = Vec::with_capacity((end - start) as usize);
        file.take(end - start)
            .read_to_end(&mut bytes)
            .map_err(|e| Error::io("reading manifest", path, e))?;
        String::from_utf8(bytes).map_err(|e| Error::Manifest {
            line: self.line_nos[window.start] as usize,
            frame_id: None,
            msg: format!(
                "manifest is not UTF-8 (byte {} of these lines)",
                e.utf8_error().valid_up_to()
            ),
            path: path.to_path_buf(),
        })
    }
}

/// Refuses paths that resolve (through symbolic links, `..` after a linked directory, ...)
/// outside the canonical dataset directory. A path that does not exist is left to the "file
/// not found" check before any work. Directories are resolved once each (a manifest's frames
/// share a few), so a frame costs one `lstat` unless its file is itself a link.
struct Confinement {
    root: PathBuf,
    dirs: std::collections::HashMap<PathBuf, Option<PathBuf>>,
}

impl Confinement {
    fn new(root: &Path) -> Result<Confinement> {
        Ok(Confinement {
            root: std::fs::canonicalize(root).map_err(|e| Error::io("resolving", root, e))?,
            dirs: std::collections::HashMap::new(),
        })
    }

    fn check(&mut self, path: &Path) -> std::result::Result<(), String> {
        let (Some(parent), Some(name)) = (path.parent(), path.file_name()) else {
            return Ok(());
        };
        let real = match std::fs::symlink_metadata(path) {
            Err(_) => return Ok(()),
            Ok(m) if m.file_type().is_symlink() => std::fs::canonicalize(path).ok(),
            Ok(_) => {
                let dir = self
                    .dirs
                    .entry(parent.to_path_buf())
                    .or_insert_with(|| std::fs::canonicalize(parent).ok());
                dir.as_ref().map(|d| d.join(name))
            }
        };
        match real {
            Some(real) if !real.starts_with(&self.root) => Err(format!(
                "{} resolves to {}, outside the dataset directory {}",
                path.display(),
                real.display(),
                self.root.display()
            )),
            _ => Ok(()),
        }
    }
}

/// Reads a whole regular file (a FIFO, device or directory is an error, not a hang).
fn read_regular(path: &Path) -> Result<Vec<u8>> {
    let mut file = crate::imageio::open_regular(path).map_err(|msg| Error::Dataset {
        msg: format!("cannot read: {msg}"),
        path: path.to_path_buf(),
    })?;
    let mut bytes = Vec::new();
    std::io::Read::read_to_end(&mut file, &mut bytes).map_err(|e| Error::io("reading", path, e))?;
    Ok(bytes)
}

/// Lowercase hex of bytes.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// All frames have the field, with equal shape, or none has it.
fn consistent(
    frames: &[Frame],
    path: &Path,
    what: &str,
    get: impl Fn(&Frame) -> Option<Vec<usize>>,
) -> Result<Option<Vec<usize>>> {
    let show = |s: &Option<Vec<usize>>| match s {
        None => "missing".to_owned(),
        Some(d) => d.iter().map(usize::to_string).collect::<Vec<_>>().join("x"),
    };
    let first = get(&frames[0]);
    for f in frames {
        let this = get(f);
        if this != first {
            return Err(Error::Manifest {
                line: f.line,
                frame_id: Some(f.id.clone()),
                msg: format!(
                    "`{what}` is {} here but {} on the first frame; all frames of a bank must agree",
                    show(&this),
                    show(&first)
                ),
                path: path.to_path_buf(),
            });
        }
    }
    Ok(first)
}

pub(crate) fn parse_cameras(
    bytes: &[u8],
    path: &Path,
    opts: LoadOptions,
) -> Result<BTreeMap<String, Camera>> {
    // A UTF-8 byte-order mark (as some editors write) is not part of the JSON.
    let bytes = bytes.strip_prefix(b"\xef\xbb\xbf").unwrap_or(bytes);
    let value: Value = serde_json::from_slice(bytes).map_err(|e| Error::Dataset {
        msg: format!(
            "invalid JSON in cameras table (line {}, column {}: {e})",
            e.line(),
            e.column()
        ),
        path: path.to_path_buf(),
    })?;
    let obj = value.as_object().ok_or_else(|| Error::Dataset {
        msg: "cameras table must be a JSON object keyed by camera name".into(),
        path: path.to_path_buf(),
    })?;
    if obj.is_empty() {
        return Err(Error::Dataset {
            msg: "cameras table is empty".into(),
            path: path.to_path_buf(),
        });
    }
    if opts.strict
        && let Some((key, line)) = std::str::from_utf8(bytes).ok().and_then(repeated_key)
    {
        return Err(Error::Dataset {
            msg: format!("line {line}: camera `{key}` is defined twice (--strict-manifest)"),
            path: path.to_path_buf(),
        });
    }
    // serde_json's `Value` keeps no positions: find each camera's line for error messages.
    let key_lines = std::str::from_utf8(bytes)
        .map(top_level_key_lines)
        .unwrap_or_default();
    let mut cameras = BTreeMap::new();
    for (name, v) in obj {
        let line = key_lines.get(name).copied();
        let err = |msg: String| Error::Camera {
            camera: name.clone(),
            msg: match line {
                Some(l) => format!("line {l}: {msg}"),
                None => msg,
            },
            path: path.to_path_buf(),
        };
        let m = v
            .as_object()
            .ok_or_else(|| err("expected an object".into()))?;
        if opts.strict {
            check_keys(m, CAMERA_KEYS).map_err(err)?;
        }
        let dim = |key: &str| -> std::result::Result<u32, String> {
            m.get(key)
                .and_then(Value::as_u64)
                .filter(|&x| x > 0 && x <= 65_535)
                .map(|x| x as u32)
                .ok_or_else(|| format!("`{key}` must be an integer in 1..=65535 (pixels)"))
        };
        let width = dim("width").map_err(err)?;
        let height = dim("height").map_err(err)?;
        let k = Intrinsics::from_json(m.get("K").ok_or_else(|| err("missing `K`".into()))?)
            .map_err(err)?;
        let cam_from_robot = pose_from(m).map_err(err)?.ok_or_else(|| {
            err(
                "exactly one of `robot_from_cam` or `cam_from_robot` is required, found neither"
                    .into(),
            )
        })?;
        let depth_scale = match m.get("depth_scale") {
            None => DEFAULT_DEPTH_SCALE,
            Some(v) => v
                .as_f64()
                .filter(|x| x.is_finite() && *x > 0.0)
                .ok_or_else(|| {
                    err(format!(
                        "`depth_scale` must be a positive number (metres per depth unit), found {v}"
                    ))
                })?,
        };
        cameras.insert(
            name.clone(),
            Camera {
                name: name.clone(),
                width,
                height,
                k,
                cam_from_robot,
                depth_scale,
            },
        );
    }
    Ok(cameras)
}

/// The 1-based line of each key of the top-level JSON object in `text` (the last occurrence
/// when a key repeats, as serde_json keeps the last value). Assumes `text` is valid JSON.
fn top_level_key_lines(text: &str) -> BTreeMap<String, usize> {
    top_level_keys(text).into_iter().collect()
}

/// Every key of the top-level JSON object in `text` with its 1-based line, in order (a
/// repeated key appears each time). Assumes `text` is valid JSON.
fn top_level_keys(text: &str) -> Vec<(String, usize)> {
    let bytes = text.as_bytes();
    let mut keys = Vec::new();
    let (mut depth, mut line, mut i) = (0usize, 1usize, 0usize);
    while i < bytes.len() {
        match bytes[i] {
            b'\n' => line += 1,
            b'{' | b'[' => depth += 1,
            b'}' | b']' => depth = depth.saturating_sub(1),
            b'"' => {
                let start = i;
                i += 1;
                while i < bytes.len() && bytes[i] != b'"' {
                    i += if bytes[i] == b'\\' { 2 } else { 1 };
                }
                if i < bytes.len()
                    && depth == 1
                    && text[i + 1..].trim_start().starts_with(':')
                    && let Ok(key) = serde_json::from_str::<String>(&text[start..=i])
                {
                    keys.push((key, line));
                }
            }
            _ => {}
        }
        i += 1;
    }
    keys
}

/// The first top-level key that `text` (a JSON object) repeats, with its line: JSON parsers
/// keep the last value silently, so `--strict-manifest` refuses it.
fn repeated_key(text: &str) -> Option<(String, usize)> {
    let mut seen = HashSet::new();
    top_level_keys(text)
        .into_iter()
        .find(|(k, _)| !seen.insert(k.clone()))
}

fn check_keys(m: &Map<String, Value>, allowed: &[&str]) -> std::result::Result<(), String> {
    let mut unknown: Vec<&String> = m
        .keys()
        .filter(|k| !allowed.contains(&k.as_str()))
        .collect();
    unknown.sort();
    match unknown.first() {
        None => Ok(()),
        Some(k) => Err(format!(
            "unknown key `{k}` (--strict-manifest; allowed: {})",
            allowed.join(", ")
        )),
    }
}

/// `cam_from_robot` from exactly one of the two pose keys, `None` when neither is present.
fn pose_from(m: &Map<String, Value>) -> std::result::Result<Option<Matrix4<f64>>, String> {
    match (m.get("robot_from_cam"), m.get("cam_from_robot")) {
        (Some(_), Some(_)) => {
            Err("exactly one of `robot_from_cam` or `cam_from_robot` is allowed, found both".into())
        }
        (Some(v), None) => parse_pose(v)
            .map(|robot_from_cam| Some(rigid_inverse(&robot_from_cam)))
            .map_err(|e| format!("robot_from_cam: {e}")),
        (None, Some(v)) => parse_pose(v)
            .map(Some)
            .map_err(|e| format!("cam_from_robot: {e}")),
        (None, None) => Ok(None),
    }
}

/// Resolves a dataset-relative path; absolute paths and paths that leave the directory are errors.
fn resolve(root: &Path, rel: &str) -> std::result::Result<PathBuf, String> {
    let p = Path::new(rel);
    let mut depth = 0i32;
    for c in p.components() {
        match c {
            Component::Prefix(_) | Component::RootDir => {
                return Err(format!(
                    "path `{rel}` is absolute; paths must be relative to the dataset directory"
                ));
            }
            Component::ParentDir => {
                depth -= 1;
                if depth < 0 {
                    return Err(format!("path `{rel}` leaves the dataset directory"));
                }
            }
            Component::Normal(_) => depth += 1,
            Component::CurDir => {}
        }
    }
    if rel.is_empty() || depth == 0 {
        return Err(format!("path `{rel}` names no file"));
    }
    Ok(root.join(p))
}

/// A frame's `actions`: a non-empty T×D array of finite numbers (`None` when absent or null).
fn parse_actions(v: Option<&Value>) -> std::result::Result<Option<Actions>, String> {
    let Some(v) = v.filter(|v| !v.is_null()) else {
        return Ok(None);
    };
    let bad = || "`actions` must be a non-empty T×D array of numbers".to_string();
    let rows = v.as_array().filter(|r| !r.is_empty()).ok_or_else(bad)?;
    let d = rows[0].as_array().map_or(0, Vec::len);
    if d == 0 {
        return Err(bad());
    }
    let mut flat = Vec::with_capacity(rows.len() * d);
    for (t, row) in rows.iter().enumerate() {
        let row = row
            .as_array()
            .filter(|r| r.len() == d)
            .ok_or_else(|| format!("`actions` row {t} must have {d} numbers like row 0"))?;
        for x in row {
            flat.push(
                crate::transform::finite_number(x).map_err(|m| format!("`actions`: {m}"))? as f32,
            );
        }
    }
    Ok(Some(Actions {
        steps: rows.len(),
        dims: d,
        data: flat,
    }))
}

/// A frame's `state`: an array of finite numbers (`None` when absent or null).
fn parse_state(v: Option<&Value>) -> std::result::Result<Option<Vec<f32>>, String> {
    let Some(v) = v.filter(|v| !v.is_null()) else {
        return Ok(None);
    };
    let arr = v
        .as_array()
        .ok_or_else(|| "`state` must be an array of numbers".to_string())?;
    arr.iter()
        .map(|x| crate::transform::finite_number(x).map(|x| x as f32))
        .collect::<std::result::Result<Vec<_>, _>>()
        .map(Some)
        .map_err(|m| format!("`state`: {m}"))
}

fn parse_frame(
    line: &str,
    line_no: usize,
    index: usize,
    root: &Path,
    path: &Path,
    cameras: &BTreeMap<String, Camera>,
    opts: LoadOptions,
) -> Result<Frame> {
    let mk = |msg: String, id: Option<&str>| Error::Manifest {
        line: line_no,
        frame_id: id.map(str::to_owned),
        msg,
        path: path.to_path_buf(),
    };
    let value: Value =
        serde_json::from_str(line).map_err(|e| mk(format!("invalid JSON ({e})"), None))?;
    let m = value
        .as_object()
        .ok_or_else(|| mk("expected a JSON object".into(), None))?;
    let id = m
        .get("id")
        .and_then(Value::as_str)
        .filter(|s| !s.is_empty())
        .ok_or_else(|| mk("`id` must be a non-empty string".into(), None))?
        .to_owned();
    let e = |msg: String| mk(msg, Some(&id));
    if opts.strict {
        check_keys(m, FRAME_KEYS).map_err(e)?;
        if let Some((key, _)) = repeated_key(line) {
            return Err(e(format!("key `{key}` appears twice (--strict-manifest)")));
        }
    }
    let str_field = |key: &str| -> std::result::Result<Option<String>, String> {
        match m.get(key) {
            None | Some(Value::Null) => Ok(None),
            Some(Value::String(s)) => Ok(Some(s.clone())),
            Some(v) => Err(format!("`{key}` must be a string, found {v}")),
        }
    };
    let image_rel = str_field("image")
        .map_err(e)?
        .ok_or_else(|| e("missing `image`".into()))?;
    let image = resolve(root, &image_rel).map_err(e)?;
    let camera_name = str_field("camera")
        .map_err(e)?
        .ok_or_else(|| e("missing `camera`".into()))?;
    let camera = cameras.get(&camera_name).ok_or_else(|| {
        e(format!(
            "unknown camera `{camera_name}` (cameras.json has: {})",
            cameras.keys().cloned().collect::<Vec<_>>().join(", ")
        ))
    })?;
    let depth = match str_field("depth").map_err(e)? {
        None => None,
        Some(rel) => Some(resolve(root, &rel).map_err(e)?),
    };
    let k = match m.get("K") {
        None => camera.k,
        Some(v) => Intrinsics::from_json(v).map_err(e)?,
    };
    let cam_from_robot = pose_from(m).map_err(e)?.unwrap_or(camera.cam_from_robot);
    let actions = parse_actions(m.get("actions")).map_err(e)?;
    let state = parse_state(m.get("state")).map_err(e)?;
    let episode = str_field("episode").map_err(e)?;
    let instruction = str_field("instruction").map_err(e)?;
    Ok(Frame {
        index,
        line: line_no,
        id: id.clone(),
        camera: camera_name.clone(),
        image,
        image_at: ImageAt::File,
        depth,
        width: camera.width,
        height: camera.height,
        k,
        cam_from_robot,
        depth_scale: camera.depth_scale,
        episode,
        instruction,
        actions,
        action_valid: None,
        state,
        lerobot: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_the_lines_of_top_level_keys() {
        let text = "{\n  \"front\": {\"K\": [1, {\"a\": 2}],\n \"x\": \"}\"},\n\n  \"s\\\"ide\"\n  : {\"front\": 1}\n}";
        let lines = top_level_key_lines(text);
        assert_eq!(lines.len(), 2, "{lines:?}");
        assert_eq!(lines["front"], 2);
        assert_eq!(lines["s\"ide"], 5);
        assert_eq!(repeated_key(text), None);
        assert_eq!(
            repeated_key("{\"id\": \"a\", \"x\": {\"id\": 1}, \"id\": \"b\"}"),
            Some(("id".to_string(), 1))
        );
    }

    #[test]
    fn resolve_rejects_escapes() {
        let root = Path::new("/data");
        assert!(resolve(root, "a/b.png").is_ok());
        assert!(resolve(root, "a/../b.png").is_ok());
        assert!(resolve(root, "../b.png").unwrap_err().contains("leaves"));
        assert!(resolve(root, "a/../../b.png").is_err());
        assert!(
            resolve(root, "/etc/passwd")
                .unwrap_err()
                .contains("absolute")
        );
        assert!(resolve(root, "").is_err());
    }
}

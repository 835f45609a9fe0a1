//! viewbank's directory format: a directory with `cameras.json` (calibration per camera) and
//! `frames.jsonl` (one frame per non-empty line). See docs/FORMAT.md.
//!
//! Everything that can be checked without decoding pixels is checked here, up front, so that a
//! bad manifest fails before any work is done and before anything is written.

use super::cameras::{check_keys, parse_cameras, pose_from, repeated_key};
use super::confine::{Confinement, read_regular, resolve};
use super::frame::{Actions, Camera, Dataset, DepthAt, EpisodeSpan, Frame, ImageAt};
use crate::camera::Intrinsics;
use crate::error::{Error, Result};
use serde_json::Value;
use std::collections::{BTreeMap, HashSet};
use std::ops::Range;
use std::path::{Path, PathBuf};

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

/// Options of the directory format.
#[derive(Clone, Copy, Debug, Default)]
pub struct LoadOptions {
    /// Unknown keys are an error (`--strict-manifest`).
    pub strict: bool,
}

/// A directory dataset opened for a run: its cameras, the digest and where each manifest line
/// starts (one streaming pass over `frames.jsonl`, a compact line-offset index of 12 bytes a
/// line); frames are parsed only for the window a run loads.
pub struct Opened {
    root: PathBuf,
    frames_path: PathBuf,
    cameras: BTreeMap<String, Camera>,
    lines: LineIndex,
    digest: String,
    opts: LoadOptions,
}

/// Opens `root/cameras.json` and indexes `root/frames.jsonl`.
pub fn open(root: &Path, opts: LoadOptions) -> Result<Opened> {
    let cameras_path = root.join("cameras.json");
    let frames_path = root.join("frames.jsonl");
    let cameras_bytes = read_regular(&cameras_path)?;
    let cameras = parse_cameras(&cameras_bytes, &cameras_path, opts.strict)?;
    let mut h = blake3::Hasher::new();
    h.update(&cameras_bytes);
    let lines = LineIndex::build(&frames_path, &mut h)?;
    if lines.starts.is_empty() {
        return Err(Error::Dataset {
            msg: "empty manifest: no frames".into(),
            path: frames_path,
        });
    }
    Ok(Opened {
        root: root.to_path_buf(),
        frames_path,
        cameras,
        lines,
        digest: h.finalize().to_hex().to_string(),
        opts,
    })
}

impl Opened {
    /// Frames in the whole manifest (its non-empty lines).
    pub fn total_frames(&self) -> usize {
        self.lines.starts.len()
    }

    /// Reads and parses only the manifest lines of `window`. Checks across frames (duplicate
    /// ids, consistent actions/state) cover the window; with the whole manifest loaded that is
    /// every frame, and a partitioned bank's shards are checked against each other by
    /// `viewbank index` and `verify`.
    pub fn load(&self, window: Range<usize>) -> Result<Dataset> {
        let total = self.total_frames();
        if window.end > total || window.start > window.end {
            return Err(Error::Internal(format!(
                "window {window:?} of a {total}-frame manifest"
            )));
        }
        let frames_path = &self.frames_path;
        let text = self.lines.read(frames_path, window.clone())?;
        let frames = parse_window(
            &text,
            &self.lines,
            window.start,
            &self.root,
            frames_path,
            &self.cameras,
            self.opts,
        )?;
        if frames.len() != window.len() {
            return Err(Error::Internal(format!(
                "read {} manifest lines for a window of {}",
                frames.len(),
                window.len()
            )));
        }
        let (mut actions_shape, mut state_len) = (None, None);
        if !frames.is_empty() {
            actions_shape = consistent(&frames, frames_path, "actions", |f| {
                f.actions.as_ref().map(|a| vec![a.steps, a.dims])
            })?
            .map(|s| (s[0], s[1]));
            state_len = consistent(&frames, frames_path, "state", |f| {
                f.state.as_ref().map(|s| vec![s.len()])
            })?
            .map(|s| s[0]);
        }
        Ok(Dataset {
            root: self.root.clone(),
            cameras: self.cameras.clone(),
            first_frame: window.start,
            total_frames: total,
            frames,
            actions_shape,
            state_len,
            digest: self.digest.clone(),
            manifest_path: frames_path.clone(),
            source: None,
        })
    }
}

impl Opened {
    /// Every episode of the manifest as a range of frame positions (`--perturb-per episode`):
    /// one streaming pass over `frames.jsonl` reading only each line's `id` and `episode`
    /// (memory: the episode names). A frame without an episode, or an episode whose lines are
    /// not consecutive, is a usage error naming the frame.
    pub fn episode_spans(&self) -> Result<Vec<EpisodeSpan>> {
        use std::io::BufRead;
        #[derive(serde::Deserialize)]
        struct IdAndEpisode {
            id: Option<Value>,
            episode: Option<Value>,
        }
        let path = &self.frames_path;
        let file = crate::fsio::open_regular(path).map_err(|msg| Error::Dataset {
            msg: format!("manifest: {msg}"),
            path: path.clone(),
        })?;
        let reader = std::io::BufReader::with_capacity(1 << 20, file);
        let mut spans: Vec<EpisodeSpan> = Vec::new();
        let mut seen: HashSet<String> = HashSet::new();
        let mut pos = 0usize;
        for (n, line) in reader.split(b'\n').enumerate() {
            let line = line.map_err(|e| Error::io("reading manifest", path, e))?;
            let line_no = n + 1;
            let body = if n == 0 {
                line.strip_prefix(b"\xef\xbb\xbf").unwrap_or(&line)
            } else {
                &line[..]
            };
            if body.iter().all(u8::is_ascii_whitespace) {
                continue;
            }
            let bad = |msg: String, id: Option<String>| Error::Manifest {
                line: line_no,
                frame_id: id,
                msg,
                path: path.clone(),
            };
            let f: IdAndEpisode = serde_json::from_slice(body)
                .map_err(|e| bad(format!("invalid JSON ({e})"), None))?;
            let id = f.id.as_ref().and_then(Value::as_str).map(str::to_owned);
            let episode = match f.episode {
                Some(Value::String(e)) => e,
                None | Some(Value::Null) => {
                    return Err(Error::Config(format!(
                        "frame {} (frames.jsonl line {line_no}) has no episode; --perturb-per episode needs an `episode` on every frame",
                        id.as_deref().unwrap_or("?")
                    )));
                }
                Some(v) => return Err(bad(format!("`episode` must be a string, found {v}"), id)),
            };
            match spans.last_mut() {
                Some(last) if last.episode == episode => last.frames.end = pos + 1,
                _ if seen.contains(&episode) => {
                    return Err(Error::Config(format!(
                        "frame {} (frames.jsonl line {line_no}) is in episode {episode}, whose earlier frames are not on the lines just before it; --perturb-per episode needs each episode's frames on consecutive lines",
                        id.as_deref().unwrap_or("?")
                    )));
                }
                _ => {
                    seen.insert(episode.clone());
                    spans.push(EpisodeSpan {
                        episode,
                        frames: pos..pos + 1,
                    });
                }
            }
            pos += 1;
        }
        if pos != self.total_frames() {
            return Err(Error::Dataset {
                msg: format!(
                    "manifest changed while it was read ({pos} frames now, {} before)",
                    self.total_frames()
                ),
                path: path.clone(),
            });
        }
        Ok(spans)
    }
}

impl Dataset {
    /// Loads and validates a whole directory dataset (`root/cameras.json` and
    /// `root/frames.jsonl`).
    pub fn load(root: &Path, opts: LoadOptions) -> Result<Dataset> {
        let opened = open(root, opts)?;
        opened.load(0..opened.total_frames())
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
        let file = crate::fsio::open_regular(path).map_err(|msg| Error::Dataset {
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
        depth_at: DepthAt::File,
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

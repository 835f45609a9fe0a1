//! RLDS datasets (TFDS's TFRecord shards, `dataset_info.json`, `features.json`) as a
//! `generate` input, read without TensorFlow: the TFRecord framing with both CRCs checked
//! ([`tfrecord`]), `tf.train.Example` through hand-written `prost` messages ([`example`]), the
//! feature tree of `features.json` ([`features`]). docs/RLDS.md is the user's guide.
//!
//! **Frames.** One record is one episode; its per-step features (`steps/...`) are the stacked
//! lists of its steps. Episodes are taken in shard order, then record order; each step gives
//! one frame per `--camera`, in the order given. A frame's id is
//! `{camera}/ep{episode:06}/{step:06}`, `camera` the image feature without
//! `steps/observation/` and `episode` the episode's position in the split (0-based); its
//! episode name is `episode_metadata/file_path` when the dataset has it, else
//! `{shard file}:{record}`.
//!
//! **Reading.** Opening needs every record's step count: from the step table kept in the bank
//! ([`table`]) where it still describes the file, else by walking the record's protobuf
//! framing without reading its data ([`walk`]). A window then reads only the TFRecord files
//! and records of its episodes — each record whole, both CRCs, the features the run uses and
//! the step count checked — and the decoder re-reads a record's images per camera when it
//! gets to them.

pub mod episode;
pub mod example;
pub mod features;
mod plan;
mod steps;
pub mod table;
pub mod tfrecord;
pub mod walk;

use crate::error::{Error, Result};
use crate::input::frame::{Actions, Dataset, DepthAt, EpisodeSpan, Frame, ImageAt};
use crate::input::lerobot::LeRobotOptions;
use episode::Episode;
use features::{Kind, Spec};
pub use plan::OBSERVATION;
use plan::{CameraPlan, camera_plan, camera_spec, images, vector};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufReader;
use std::ops::Range;
use std::path::{Path, PathBuf};
use tfrecord::RecordAt;

/// The default `--action-key`.
pub const DEFAULT_ACTION_KEY: &str = "steps/action";
/// The state feature used when `--state-key` is not given (when the dataset has it).
pub const DEFAULT_STATE_KEY: &str = "steps/observation/state";
/// The per-step instruction feature.
pub const INSTRUCTION_KEY: &str = "steps/language_instruction";
/// The episode feature that names episodes.
pub const FILE_PATH_KEY: &str = "episode_metadata/file_path";

/// The RLDS settings of `generate` beyond the camera, calibration and chunk flags it shares
/// with LeRobot ([`LeRobotOptions`]).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RldsOptions {
    /// `--action-key`: the per-step action feature (default [`DEFAULT_ACTION_KEY`]).
    pub action_key: Option<String>,
    /// `--state-key`: the per-step state feature (default [`DEFAULT_STATE_KEY`] when present).
    pub state_key: Option<String>,
    /// The directory that keeps the step table ([`table`]; `generate` sets the bank's);
    /// `None`: count the steps on every open.
    pub steps_table_dir: Option<PathBuf>,
}

impl RldsOptions {
    /// The flags given that only an RLDS dataset takes.
    pub fn given_flags(&self) -> Vec<&'static str> {
        let mut out = Vec::new();
        if self.action_key.is_some() {
            out.push("--action-key");
        }
        if self.state_key.is_some() {
            out.push("--state-key");
        }
        out
    }
}

/// Whether `root` is a TFDS dataset directory (has `dataset_info.json` and `features.json`).
pub fn is_rlds(root: &Path) -> bool {
    std::fs::symlink_metadata(root.join("dataset_info.json")).is_ok()
        && std::fs::symlink_metadata(root.join("features.json")).is_ok()
}

/// One episode's record.
struct EpisodeEntry {
    /// Its position in the split (the `ep` of its frame ids).
    position: usize,
    shard: usize,
    record: usize,
    at: RecordAt,
    steps: usize,
    name: String,
}

/// One episode's record read for a window: what its frames take from it.
struct LoadedEpisode<'a> {
    /// Its position in the split.
    position: usize,
    entry: &'a EpisodeEntry,
    path: &'a PathBuf,
    ep: Episode,
    texts: Option<Vec<String>>,
    actions: Option<Vec<f64>>,
    state: Option<Vec<f64>>,
}

/// An RLDS dataset opened for a run.
pub struct Opened {
    root: PathBuf,
    name: String,
    split: String,
    shards: Vec<(PathBuf, u64)>,
    episodes: Vec<EpisodeEntry>,
    /// Frames before each episode.
    prefix: Vec<usize>,
    cameras: Vec<CameraPlan>,
    action: Option<(Spec, usize)>,
    state: Option<(Spec, usize)>,
    instruction: Option<Spec>,
    opts: LeRobotOptions,
    rlds: RldsOptions,
    specs: BTreeMap<String, Spec>,
    digest: String,
    info_path: PathBuf,
}

fn dataset_err(path: &Path, msg: String) -> Error {
    Error::Dataset {
        msg,
        path: path.to_path_buf(),
    }
}

/// The split a run reads: its name and shard files with their episode counts.
struct Split {
    dataset: String,
    name: String,
    shards: Vec<(PathBuf, u64)>,
}

/// The split to read (`train`, else the first) and its shard files with their episode counts.
fn shard_files(root: &Path, info: &serde_json::Value, path: &Path) -> Result<Split> {
    let name = info
        .get("name")
        .and_then(|v| v.as_str())
        .ok_or_else(|| dataset_err(path, "dataset_info.json has no `name`".into()))?
        .to_string();
    let splits = info
        .get("splits")
        .and_then(|v| v.as_array())
        .ok_or_else(|| dataset_err(path, "dataset_info.json has no `splits` list".into()))?;
    let split = splits
        .iter()
        .find(|s| s.get("name").and_then(|n| n.as_str()) == Some("train"))
        .or_else(|| splits.first())
        .ok_or_else(|| dataset_err(path, "dataset_info.json lists no split".into()))?;
    let split_name = split
        .get("name")
        .and_then(|n| n.as_str())
        .unwrap_or("train")
        .to_string();
    let lengths: Vec<u64> = split
        .get("shardLengths")
        .and_then(|v| v.as_array())
        .ok_or_else(|| dataset_err(path, format!("split `{split_name}` has no `shardLengths`")))?
        .iter()
        .map(|v| {
            v.as_u64()
                .or_else(|| v.as_str().and_then(|s| s.parse().ok()))
        })
        .collect::<Option<_>>()
        .ok_or_else(|| {
            dataset_err(
                path,
                format!("split `{split_name}`: `shardLengths` are not counts"),
            )
        })?;
    let format = info
        .get("fileFormat")
        .and_then(|v| v.as_str())
        .unwrap_or("tfrecord");
    if format != "tfrecord" {
        return Err(dataset_err(
            path,
            format!("file format `{format}`; this reader reads tfrecord"),
        ));
    }
    let template = split
        .get("filepathTemplate")
        .and_then(|v| v.as_str())
        .unwrap_or("{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}");
    let n = lengths.len();
    let files = lengths
        .iter()
        .enumerate()
        .map(|(i, &len)| {
            let file = template
                .replace("{DATASET}", &name)
                .replace("{SPLIT}", &split_name)
                .replace("{FILEFORMAT}", format)
                .replace("{SHARD_X_OF_Y}", &format!("{i:05}-of-{n:05}"));
            (root.join(file), len)
        })
        .collect();
    Ok(Split {
        dataset: name,
        name: split_name,
        shards: files,
    })
}

/// Opens `root` for a run: reads the metadata, checks the cameras, calibration and features
/// the run uses, and gets every selected episode's step count from the step table or a
/// header walk (see the module docs).
pub fn open(root: &Path, opts: &LeRobotOptions, rlds: &RldsOptions) -> Result<Opened> {
    let info_path = root.join("dataset_info.json");
    let info_bytes = crate::input::confine::read_regular(&info_path)?;
    let info: serde_json::Value = serde_json::from_slice(&info_bytes)
        .map_err(|e| dataset_err(&info_path, format!("not JSON: {e}")))?;
    let features_path = root.join("features.json");
    let features_bytes = crate::input::confine::read_regular(&features_path)?;
    let specs = features::parse(&features_bytes).map_err(|m| dataset_err(&features_path, m))?;
    let Split {
        dataset: name,
        name: split,
        shards,
    } = shard_files(root, &info, &info_path)?;

    let keys: Vec<Spec> = if opts.cameras.is_empty() {
        let all = images(&specs);
        if all.is_empty() {
            return Err(dataset_err(
                &features_path,
                "the dataset has no step image feature".into(),
            ));
        }
        all.iter().map(|k| specs[k].clone()).collect()
    } else {
        opts.cameras
            .iter()
            .map(|c| camera_spec(&specs, c, &features_path).cloned())
            .collect::<Result<_>>()?
    };
    let (table, table_bytes) =
        crate::input::cameras::read_camera_table(opts.calibration.as_deref())?;
    let cameras = keys
        .iter()
        .map(|s| camera_plan(s, &specs, &table, opts, keys.len()))
        .collect::<Result<Vec<_>>>()?;
    let action = vector(
        &specs,
        rlds.action_key.as_deref(),
        DEFAULT_ACTION_KEY,
        "--action-key",
    )?;
    let state = vector(
        &specs,
        rlds.state_key.as_deref(),
        DEFAULT_STATE_KEY,
        "--state-key",
    )?;
    let instruction = specs
        .get(INSTRUCTION_KEY)
        .filter(|s| s.per_step && s.kind == Kind::Text)
        .cloned();
    let file_path = specs
        .get(FILE_PATH_KEY)
        .filter(|s| !s.per_step && s.kind == Kind::Text)
        .cloned();

    let mut opened = Opened {
        root: root.to_path_buf(),
        name,
        split,
        shards,
        episodes: Vec::new(),
        prefix: Vec::new(),
        cameras,
        action,
        state,
        instruction,
        opts: opts.clone(),
        rlds: rlds.clone(),
        specs,
        digest: String::new(),
        info_path,
    };
    let mut h = blake3::Hasher::new();
    for b in [&info_bytes, &features_bytes, &table_bytes] {
        h.update(&(b.len() as u64).to_le_bytes());
        h.update(b);
    }
    let features_blake3 = blake3::hash(&features_bytes).to_hex().to_string();
    opened.index(file_path.as_ref(), &features_blake3, &mut h)?;
    opened.digest = h.finalize().to_hex().to_string();
    Ok(opened)
}

impl Opened {
    /// The features the run reads, each present with the right number of values.
    fn check_episode(&self, ep: &Episode) -> std::result::Result<(), String> {
        for c in &self.cameras {
            ep.bytes(&c.spec)?;
            for s in c.k_column.iter().chain(&c.pose_column) {
                ep.numbers(s)?;
            }
        }
        for (s, _) in self.action.iter().chain(&self.state) {
            ep.numbers(s)?;
        }
        if let Some(s) = &self.instruction {
            ep.texts(s)?;
        }
        Ok(())
    }

    /// Frames of an episode: its steps 0, N, 2N, … (`--every N`), one per camera.
    fn frames_of(&self, e: &EpisodeEntry) -> usize {
        e.steps.div_ceil(self.opts.every.max(1)) * self.cameras.len()
    }

    /// Frames in the whole selection (every selected episode of the split).
    pub fn total_frames(&self) -> usize {
        self.episodes.iter().map(|e| self.frames_of(e)).sum()
    }

    /// Every episode's frames (each record's steps times the cameras, together).
    pub fn episode_spans(&self) -> Vec<EpisodeSpan> {
        self.episodes
            .iter()
            .zip(&self.prefix)
            .map(|(e, &before)| EpisodeSpan {
                episode: e.name.clone(),
                frames: before..before + self.frames_of(e),
            })
            .collect()
    }

    /// Loads the frames `window` as a [`Dataset`], reading only the records of its episodes.
    pub fn load(&self, window: Range<usize>) -> Result<Dataset> {
        let mut frames = Vec::with_capacity(window.len());
        let first = self
            .prefix
            .partition_point(|&p| p <= window.start)
            .saturating_sub(1);
        for (e, entry) in self.episodes.iter().enumerate().skip(first) {
            let span = self.prefix[e]..self.prefix[e] + self.frames_of(entry);
            if span.start >= window.end {
                break;
            }
            let lo = span.start.max(window.start);
            let hi = span.end.min(window.end);
            if lo >= hi {
                continue;
            }
            let (path, _) = &self.shards[entry.shard];
            let fail = |m: String| {
                dataset_err(
                    path,
                    format!("record {} (byte {}): {m}", entry.record, entry.at.offset),
                )
            };
            let mut r = open_shard(path)?;
            let bytes = tfrecord::read_record(&mut r, entry.at, file_len(path)?).map_err(&fail)?;
            let ep = Episode::decode(&bytes, &self.specs).map_err(&fail)?;
            self.check_episode(&ep).map_err(&fail)?;
            if ep.steps != entry.steps {
                return Err(fail(format!(
                    "has {} steps, but {} were counted when the dataset was opened (a file changed without changing its size and time? remove {} from the bank to count again)",
                    ep.steps,
                    entry.steps,
                    table::FILE_NAME
                )));
            }
            let texts = match &self.instruction {
                Some(s) => Some(ep.texts(s).map_err(&fail)?),
                None => None,
            };
            let actions = match &self.action {
                Some((s, _)) => Some(ep.numbers(s).map_err(&fail)?),
                None => None,
            };
            let state = match &self.state {
                Some((s, _)) => Some(ep.numbers(s).map_err(&fail)?),
                None => None,
            };
            let loaded = LoadedEpisode {
                position: entry.position,
                entry,
                path,
                ep,
                texts,
                actions,
                state,
            };
            for pos in lo..hi {
                frames.push(self.frame(&loaded, pos, pos - span.start)?);
            }
        }
        Ok(Dataset {
            root: self.root.clone(),
            cameras: BTreeMap::new(),
            frames,
            first_frame: window.start,
            total_frames: self.total_frames(),
            actions_shape: self.action.as_ref().map(|(_, d)| (self.opts.chunk, *d)),
            state_len: self.state.as_ref().map(|(_, n)| *n),
            digest: self.digest.clone(),
            manifest_path: self.info_path.clone(),
            source: Some(self.source()),
        })
    }

    /// The frame at position `pos`, the `at`-th of its episode's frames (step-major; step
    /// `k · --every` for the k-th).
    fn frame(&self, l: &LoadedEpisode, pos: usize, at: usize) -> Result<Frame> {
        let nc = self.cameras.len();
        let (step, c) = ((at / nc) * self.opts.every.max(1), at % nc);
        let (e, entry, path) = (l.position, l.entry, l.path);
        let cam = &self.cameras[c];
        let id = format!("{}/ep{e:06}/{step:06}", cam.name);
        let (k, cam_from_robot) = cam
            .calibration(&l.ep, step, self.opts.pose_convention)
            .map_err(|m| Error::Frame {
                frame_id: id.clone(),
                msg: format!("record {}, step {step}: {m}", entry.record),
                path: path.clone(),
            })?;
        let (actions, action_valid) = match (&l.actions, &self.action) {
            (Some(v), Some((_, d))) => {
                let (a, valid) = self.chunk(v, *d, step, entry.steps, &id)?;
                (Some(a), Some(valid))
            }
            _ => (None, None),
        };
        Ok(Frame {
            index: pos,
            line: 0,
            id,
            camera: cam.name.clone(),
            image: path.clone(),
            image_at: ImageAt::TfRecord {
                feature: cam.spec.key.clone(),
                offset: entry.at.offset,
                len: entry.at.len,
                step,
            },
            depth: None,
            depth_at: DepthAt::File,
            width: cam.width,
            height: cam.height,
            k,
            cam_from_robot,
            depth_scale: crate::input::DEFAULT_DEPTH_SCALE,
            episode: Some(entry.name.clone()),
            instruction: l.texts.as_ref().map(|t| t[step].clone()),
            actions,
            action_valid,
            state: match (&l.state, &self.state) {
                (Some(v), Some((_, n))) => Some(
                    v[step * n..(step + 1) * n]
                        .iter()
                        .map(|&x| x as f32)
                        .collect(),
                ),
                _ => None,
            },
            lerobot: None,
        })
    }

    /// The `--chunk` actions from step `step` on (the episode's last repeated past its end)
    /// and which are real.
    fn chunk(
        &self,
        v: &[f64],
        dims: usize,
        step: usize,
        steps: usize,
        id: &str,
    ) -> Result<(Actions, Vec<bool>)> {
        let t = self.opts.chunk;
        let n = t.checked_mul(dims).ok_or_else(|| Error::OutOfMemory {
            what: format!("frame {id}'s --chunk {t} actions ({t} × {dims} float32)"),
            bytes: u64::MAX,
        })?;
        let mut data = Vec::new();
        data.try_reserve_exact(n).map_err(|_| Error::OutOfMemory {
            what: format!("frame {id}'s --chunk {t} actions ({t} × {dims} float32)"),
            bytes: (n as u64).saturating_mul(4),
        })?;
        let mut valid = Vec::with_capacity(t.min(steps + 1));
        for i in 0..t {
            let s = (step + i).min(steps - 1);
            data.extend(v[s * dims..(s + 1) * dims].iter().map(|&x| x as f32));
            valid.push(step + i < steps);
        }
        Ok((
            Actions {
                steps: t,
                dims,
                data,
            },
            valid,
        ))
    }

    /// The run's RLDS settings for the bank config.
    fn source(&self) -> serde_json::Value {
        let cols = |f: fn(&CameraPlan) -> &Option<Spec>| {
            self.cameras
                .iter()
                .filter_map(|c| f(c).as_ref().map(|s| (c.name.clone(), s.key.clone())))
                .collect::<BTreeMap<_, _>>()
        };
        serde_json::json!({
            "kind": "rlds",
            "name": self.name,
            "split": self.split,
            "cameras": self.cameras.iter().map(|c| c.spec.key.clone()).collect::<Vec<_>>(),
            "action_key": self.action.as_ref().map(|(s, _)| s.key.clone()),
            "state_key": self.state.as_ref().map(|(s, _)| s.key.clone()),
            "chunk": self.action.as_ref().map(|_| self.opts.chunk),
            "every": self.opts.every,
            "episodes": self.opts.episodes.map(|r| serde_json::json!([r.start, r.end])),
            "calibration": {
                "table": self.opts.calibration.is_some(),
                "intrinsics_columns": cols(|c| &c.k_column),
                "pose_columns": cols(|c| &c.pose_column),
                "pose_convention": self.cameras.iter().any(|c| c.pose_column.is_some()).then(|| self.opts.pose_convention.name()),
            },
            "requested": {"action_key": self.rlds.action_key, "state_key": self.rlds.state_key},
        })
    }
}

fn open_shard(path: &Path) -> Result<BufReader<File>> {
    let f = crate::fsio::open_regular(path)
        .map_err(|m| dataset_err(path, format!("cannot read: {m}")))?;
    Ok(BufReader::new(f))
}

fn file_len(path: &Path) -> Result<u64> {
    std::fs::metadata(path)
        .map(|m| m.len())
        .map_err(|e| Error::io("reading the size of", path, e))
}

/// The images of feature `feature` in the record at `at` of the shard `path`, one per step
/// (the decoder's read of a frame's pixels).
pub fn record_images(
    path: &Path,
    feature: &str,
    at: RecordAt,
) -> std::result::Result<Vec<Vec<u8>>, String> {
    let len = std::fs::metadata(path).map_err(|e| e.to_string())?.len();
    let mut r = BufReader::new(crate::fsio::open_regular(path)?);
    let bytes = tfrecord::read_record(&mut r, at, len)?;
    let mut f = example::decode(&bytes)?;
    match f.remove(feature).and_then(|f| f.kind) {
        Some(example::Kind::BytesList(l)) => Ok(l.value),
        _ => Err(format!(
            "the record at byte {} has no bytes feature `{feature}`",
            at.offset
        )),
    }
}

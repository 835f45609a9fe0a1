//! A bank read as dataset rows: the frames of one time step (one per camera of the bank)
//! together, with the episode, the position in it, the timestamp and the task. Both the plan
//! (a first pass) and every export pass read the bank through [`Rows`], one shard in memory.

use crate::bank::{BankFrame, BankFrames};
use crate::error::{Error, Result};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The camera name of a directory-format bank's frames (LeRobot's single-camera key).
pub const DIR_CAMERA: &str = "observation.image";

/// Where the bank's frames came from, and what that says about rows.
#[derive(Clone, Debug, PartialEq)]
pub enum RowSource {
    /// A LeRobot dataset: each row holds one frame per camera, in this order; task strings by
    /// `task_index` (from the config's `source`).
    LeRobot {
        cameras: Vec<String>,
        tasks: BTreeMap<i64, String>,
        fps: u32,
    },
    /// viewbank's directory format: one frame per row, episodes by name.
    Dir,
    /// An RLDS dataset: each row (step) holds one frame per camera, in this order (the
    /// bank's camera names, the image features without `steps/observation/`); frame ids
    /// `{camera}/ep{episode:06}/{step:06}`.
    Rlds { cameras: Vec<String> },
}

impl RowSource {
    /// The bank's cameras, in row order.
    pub fn cameras(&self) -> Vec<String> {
        match self {
            RowSource::LeRobot { cameras, .. } | RowSource::Rlds { cameras } => cameras.clone(),
            RowSource::Dir => vec![DIR_CAMERA.to_string()],
        }
    }
}

/// The episode and step of an RLDS frame id `{camera}/ep{episode:06}/{step:06}`.
fn rlds_position(id: &str) -> Option<(i64, i64)> {
    let mut parts = id.rsplit('/');
    let step = parts.next()?.parse().ok()?;
    let episode = parts.next()?.strip_prefix("ep")?.parse().ok()?;
    Some((episode, step))
}

/// One time step of the bank.
#[derive(Debug)]
pub struct Row {
    /// The episode's key: LeRobot's `episode_index`, or the position of the episode's name
    /// among the bank's episodes (directory format).
    pub episode: i64,
    /// The episode's name (`ep000001`, or the manifest's `episode`).
    pub episode_name: String,
    /// Position within the episode as the source numbers it (LeRobot `frame_index`; for the
    /// directory format the bank's `frame_index`, the manifest position).
    pub source_position: i64,
    /// LeRobot `timestamp` (none for the directory format).
    pub timestamp: Option<f32>,
    /// The task string.
    pub task: String,
    /// One frame per camera of the bank, in the bank's camera order.
    pub frames: Vec<BankFrame>,
}

/// The rows of a bank, in order.
pub struct Rows {
    frames: BankFrames,
    source: RowSource,
    bank: PathBuf,
    names: BTreeMap<String, i64>,
}

impl Rows {
    /// Opens the bank.
    pub fn open(bank: &Path, source: RowSource) -> Result<Rows> {
        Ok(Rows {
            frames: crate::bank::read_frames(bank)?,
            source,
            bank: bank.to_path_buf(),
            names: BTreeMap::new(),
        })
    }

    fn bad(&self, frame: &str, msg: String) -> Error {
        Error::Export {
            msg: format!("{}: frame {frame}: {msg}", self.bank.display()),
        }
    }

    fn next_row(&mut self) -> Result<Option<Row>> {
        let cameras = self.source.cameras().len();
        let mut frames = Vec::with_capacity(cameras);
        for c in 0..cameras {
            match self.frames.next() {
                Some(f) => frames.push(f?),
                None if c == 0 => return Ok(None),
                None => {
                    let id = frames
                        .last()
                        .map_or(String::new(), |f: &BankFrame| f.id.clone());
                    return Err(self.bad(
                        &id,
                        format!("the bank ends inside a row ({c} of its {cameras} cameras)"),
                    ));
                }
            }
        }
        match self.source {
            RowSource::LeRobot { .. } => self.lerobot_row(frames),
            RowSource::Dir => self.dir_row(frames),
            RowSource::Rlds { .. } => self.rlds_row(frames),
        }
    }

    /// A LeRobot row: one frame per camera of the same LeRobot `index`, in the config's order.
    fn lerobot_row(&self, frames: Vec<BankFrame>) -> Result<Option<Row>> {
        let RowSource::LeRobot { cameras, tasks, .. } = &self.source else {
            return Err(Error::Internal("lerobot_row on another source".into()));
        };
        let first = &frames[0];
        let row = first.record.lerobot.ok_or_else(|| {
            self.bad(
                &first.id,
                "a LeRobot bank's frame without its LeRobot row".into(),
            )
        })?;
        for (f, cam) in frames.iter().zip(cameras) {
            let same = f.record.lerobot.as_ref().map(|r| r.index) == Some(row.index);
            if !same || !f.id.starts_with(&format!("{cam}/")) {
                return Err(self.bad(
                    &f.id,
                    format!(
                        "expected camera {cam} of row {} here (every row holds one frame per camera, in the config's camera order)",
                        row.index
                    ),
                ));
            }
        }
        let task = tasks.get(&row.task_index).cloned().ok_or_else(|| {
            self.bad(
                &first.id,
                format!(
                    "task_index {} is not among the config's tasks",
                    row.task_index
                ),
            )
        })?;
        Ok(Some(Row {
            episode: row.episode_index,
            episode_name: format!("ep{:06}", row.episode_index),
            source_position: row.frame_index,
            timestamp: Some(row.timestamp),
            task,
            frames,
        }))
    }

    /// A directory-format row: one frame, its episode by name.
    fn dir_row(&mut self, frames: Vec<BankFrame>) -> Result<Option<Row>> {
        let first = &frames[0];
        let name = first.episode.clone().ok_or_else(|| {
            self.bad(
                &first.id,
                "has no episode; export needs episodes (the manifest's `episode`)".into(),
            )
        })?;
        let next = self.names.len() as i64;
        let episode = *self.names.entry(name.clone()).or_insert(next);
        Ok(Some(Row {
            episode,
            episode_name: name,
            source_position: first.record.frame_index as i64,
            timestamp: None,
            task: first.instruction.clone().unwrap_or_default(),
            frames,
        }))
    }

    /// An RLDS row: one frame per camera of the same episode and step, in the config's order.
    fn rlds_row(&self, frames: Vec<BankFrame>) -> Result<Option<Row>> {
        let RowSource::Rlds { cameras } = &self.source else {
            return Err(Error::Internal("rlds_row on another source".into()));
        };
        let first = &frames[0];
        let at = rlds_position(&first.id).ok_or_else(|| {
            self.bad(
                &first.id,
                "an RLDS bank's frame id is not {camera}/ep{episode}/{step}".into(),
            )
        })?;
        for (f, cam) in frames.iter().zip(cameras) {
            if rlds_position(&f.id) != Some(at) || !f.id.starts_with(&format!("{cam}/")) {
                return Err(self.bad(
                    &f.id,
                    format!(
                        "expected camera {cam} of episode {} step {} here (every step holds one frame per camera, in the config's camera order)",
                        at.0, at.1
                    ),
                ));
            }
        }
        Ok(Some(Row {
            episode: at.0,
            episode_name: first
                .episode
                .clone()
                .unwrap_or_else(|| format!("ep{:06}", at.0)),
            source_position: at.1,
            timestamp: None,
            task: first.instruction.clone().unwrap_or_default(),
            frames,
        }))
    }
}

impl Iterator for Rows {
    type Item = Result<Row>;

    fn next(&mut self) -> Option<Result<Row>> {
        self.next_row().transpose()
    }
}

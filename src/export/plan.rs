//! What an export will write, settled before anything is written: the options checked against
//! the bank (usage errors), then one pass over the bank's rows to find its episodes, their
//! lengths and tasks, and the episodes the bank does not hold whole.

use super::rows::{RowSource, Rows};
use super::{ExportFormat, ExportOptions};
use crate::bank::BankIndex;
use crate::error::{Error, Result};
use std::collections::{BTreeMap, BTreeSet};

/// One episode of the export.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodePlan {
    /// The episode's key in the bank ([`super::rows::Row::episode`]).
    pub key: i64,
    /// Its name (`ep000003`, or the manifest's `episode`).
    pub name: String,
    /// Rows (time steps) it has.
    pub rows: usize,
    /// Its task strings, in the order they first appear.
    pub tasks: Vec<String>,
    /// Why it is not whole in the bank, when it is not.
    pub incomplete: Option<String>,
}

/// The checked plan of an export.
#[derive(Clone, Debug)]
pub struct ExportPlan {
    /// How the bank's frames form rows.
    pub source: RowSource,
    /// Every camera of the bank, in row order.
    pub bank_cameras: Vec<String>,
    /// The exported cameras: (position in a row, feature key).
    pub cameras: Vec<(usize, String)>,
    /// Image size of the bank.
    pub width: u32,
    /// Image size of the bank.
    pub height: u32,
    /// View slots exported (each one augmented copy of every episode).
    pub views: usize,
    /// Frames per second of the dataset (0 for an RLDS export of a bank that records none).
    pub fps: u32,
    /// The exported episodes, in bank order.
    pub episodes: Vec<EpisodePlan>,
    /// Episodes left out (`--drop-incomplete`).
    pub dropped: Vec<EpisodePlan>,
    /// Task strings by task index.
    pub tasks: BTreeMap<i64, String>,
    /// Action length D (the first row of each frame's T×D chunk), when the bank has actions.
    pub action_len: Option<usize>,
    /// State length S, when the bank has a state.
    pub state_len: Option<usize>,
}

impl ExportPlan {
    /// The position of the episode with this key among the exported ones.
    pub fn position(&self, key: i64) -> Option<usize> {
        self.episodes.iter().position(|e| e.key == key)
    }

    /// The LeRobot feature key of the bank camera `name`: the name itself for LeRobot and
    /// directory banks, `observation.images.{name}` for an RLDS bank's cameras.
    pub fn lerobot_key(&self, name: &str) -> String {
        match self.source {
            RowSource::Rlds { .. } => format!("observation.images.{name}"),
            _ => name.to_string(),
        }
    }

    /// The RLDS feature name of the bank camera `name` (under `steps/observation/`): an RLDS
    /// bank's name itself; a LeRobot key without `observation.images.` (or `observation.`),
    /// its other dots as `_`.
    pub fn rlds_key(&self, name: &str) -> String {
        let short = name
            .strip_prefix("observation.images.")
            .or_else(|| name.strip_prefix("observation."))
            .unwrap_or(name);
        short.replace(['.', '/'], "_")
    }

    /// Rows of every exported episode together (one copy).
    pub fn rows(&self) -> usize {
        self.episodes.iter().map(|e| e.rows).sum()
    }
}

fn usage(msg: String) -> Error {
    Error::Config(msg)
}

/// How the bank's rows are formed, from its config's `source` (LeRobot and RLDS banks; none
/// for the directory format), and the frame rate it records (LeRobot's only).
fn row_source(index: &BankIndex, opts: &ExportOptions) -> Result<(RowSource, Option<u32>)> {
    let src = index.config.source.clone().unwrap_or_default();
    let kind = src.get("kind").and_then(|k| k.as_str()).unwrap_or_default();
    let every = src.get("every").and_then(|v| v.as_u64()).unwrap_or(1);
    if every != 1 {
        return Err(usage(format!(
            "{}: the bank was made with --every {every}, so it holds every {every}th frame; export writes whole episodes at the dataset's frame rate: regenerate with --every 1",
            opts.bank.display()
        )));
    }
    let cameras: Vec<String> = src
        .get("cameras")
        .and_then(|c| c.as_array())
        .map(|a| {
            a.iter()
                .filter_map(|c| c.as_str().map(str::to_string))
                .collect()
        })
        .unwrap_or_default();
    if (kind == "lerobot" || kind == "rlds") && cameras.is_empty() {
        return Err(Error::Export {
            msg: format!(
                "{}: the config's source lists no cameras",
                opts.bank.display()
            ),
        });
    }
    match kind {
        "lerobot" => {}
        "rlds" => {
            let cameras = cameras
                .iter()
                .map(|c| {
                    c.strip_prefix(crate::input::rlds::OBSERVATION)
                        .unwrap_or(c)
                        .to_string()
                })
                .collect();
            return Ok((RowSource::Rlds { cameras }, None));
        }
        _ => return Ok((RowSource::Dir, None)),
    }
    let fps_f = src.get("fps").and_then(|v| v.as_f64()).unwrap_or(0.0);
    if fps_f < 1.0 || fps_f.fract() != 0.0 {
        return Err(Error::Export {
            msg: format!(
                "{}: the config's source fps is {fps_f}, expected a whole number of frames per second",
                opts.bank.display()
            ),
        });
    }
    let fps = fps_f as u32;
    if let Some(f) = opts.fps.filter(|&f| f != fps) {
        return Err(usage(format!(
            "--fps {f} differs from the dataset's {fps} frames per second (leave --fps out for LeRobot banks)"
        )));
    }
    let tasks: BTreeMap<i64, String> = src
        .get("tasks")
        .and_then(|t| t.as_object())
        .map(|o| {
            o.iter()
                .filter_map(|(k, v)| Some((k.parse().ok()?, v.as_str()?.to_string())))
                .collect()
        })
        .unwrap_or_default();
    Ok((
        RowSource::LeRobot {
            cameras,
            tasks,
            fps,
        },
        Some(fps),
    ))
}

/// Checks `opts` against the bank and reads its rows once (see the module doc).
pub fn plan(opts: &ExportOptions, index: &BankIndex) -> Result<ExportPlan> {
    let (source, recorded_fps) = row_source(index, opts)?;
    let fps = match opts.format {
        ExportFormat::Lerobot => match recorded_fps.or(opts.fps) {
            Some(f) => f,
            None => {
                return Err(usage(format!(
                    "{}: a bank made from {} records no frame rate; pass --fps",
                    opts.bank.display(),
                    if source == RowSource::Dir {
                        "viewbank's directory format"
                    } else {
                        "an RLDS dataset"
                    }
                )));
            }
        },
        ExportFormat::Rlds => {
            if opts.fps.is_some() {
                return Err(usage(
                    "--fps is for --to lerobot (an RLDS dataset has no frame rate)".into(),
                ));
            }
            recorded_fps.unwrap_or(0)
        }
    };
    let bank_cameras = source.cameras();
    let mut cameras = Vec::new();
    for c in &opts.cameras {
        let Some(pos) = bank_cameras.iter().position(|b| b == c) else {
            return Err(usage(format!(
                "--camera {c} is not a camera of the bank {} (it has: {})",
                opts.bank.display(),
                bank_cameras.join(", ")
            )));
        };
        if cameras.iter().any(|(p, _)| *p == pos) {
            return Err(usage(format!("--camera {c} is given twice")));
        }
        cameras.push((pos, c.clone()));
    }
    if cameras.is_empty() {
        cameras = bank_cameras.iter().cloned().enumerate().collect();
    }
    let bank_views = index.views as usize;
    let views = match opts.views {
        None => bank_views,
        Some(n) if n as usize <= bank_views => n as usize,
        Some(n) => {
            return Err(usage(format!(
                "--views {n} is more than the bank's {bank_views} views per frame"
            )));
        }
    };
    if opts.format == ExportFormat::Lerobot
        && (!index.width.is_multiple_of(2) || !index.height.is_multiple_of(2))
    {
        return Err(Error::Export {
            msg: format!(
                "{}: the bank's images are {}x{}; yuv420p video needs an even width and height (regenerate with --resize)",
                opts.bank.display(),
                index.width,
                index.height
            ),
        });
    }
    let mut plan = ExportPlan {
        source,
        bank_cameras,
        cameras,
        width: index.width,
        height: index.height,
        views,
        fps,
        episodes: Vec::new(),
        dropped: Vec::new(),
        tasks: BTreeMap::new(),
        action_len: None,
        state_len: None,
    };
    read_episodes(opts, index, &mut plan)?;
    Ok(plan)
}

/// The pass over the rows: episodes in order, contiguous, their lengths and gaps.
fn read_episodes(opts: &ExportOptions, index: &BankIndex, plan: &mut ExportPlan) -> Result<()> {
    let mut episodes: Vec<EpisodePlan> = Vec::new();
    let mut seen = BTreeSet::new();
    // (first, last) bank frame_index of each episode (directory banks' gaps).
    let mut spans: Vec<(i64, i64)> = Vec::new();
    let mut last_position = 0i64;
    let mut task_ids: BTreeMap<String, i64> = BTreeMap::new();
    let lerobot_tasks = match &plan.source {
        RowSource::LeRobot { tasks, .. } => Some(tasks.clone()),
        RowSource::Dir | RowSource::Rlds { .. } => None,
    };
    // LeRobot and RLDS number an episode's frames from 0 (the directory format's positions
    // are the manifest's).
    let from_zero = plan.source != RowSource::Dir;
    for row in Rows::open(&opts.bank, plan.source.clone())? {
        let row = row?;
        let rec = &row.frames[0].record;
        if episodes.is_empty() {
            plan.action_len = rec.actions.as_ref().and(action_len(opts, index)?);
            plan.state_len = rec.state.as_ref().map(Vec::len);
        }
        let is_new = episodes.last().is_none_or(|e| e.key != row.episode);
        if is_new {
            if !seen.insert(row.episode) {
                return Err(Error::Export {
                    msg: format!(
                        "{}: frame {}: episode {} appears again after other episodes; export needs each episode's frames together",
                        opts.bank.display(),
                        row.frames[0].id,
                        row.episode_name
                    ),
                });
            }
            let incomplete = (from_zero && row.source_position != 0).then(|| {
                format!(
                    "its first frame in the bank is frame {} (frame {} is the start)",
                    row.source_position, 0
                )
            });
            episodes.push(EpisodePlan {
                key: row.episode,
                name: row.episode_name.clone(),
                rows: 0,
                tasks: Vec::new(),
                incomplete,
            });
            spans.push((row.source_position, row.source_position));
        } else if row.source_position != last_position + 1 {
            let e = episodes.last_mut().unwrap_or_else(|| unreachable!());
            e.incomplete.get_or_insert_with(|| {
                format!(
                    "frame {} follows frame {last_position}: the frames between are not in the bank",
                    row.source_position
                )
            });
        }
        last_position = row.source_position;
        if let Some(span) = spans.last_mut() {
            span.1 = row.source_position;
        }
        let e = episodes.last_mut().unwrap_or_else(|| unreachable!());
        e.rows += 1;
        if !e.tasks.contains(&row.task) {
            e.tasks.push(row.task.clone());
        }
        if lerobot_tasks.is_none() {
            let next = task_ids.len() as i64;
            task_ids.entry(row.task.clone()).or_insert(next);
        }
    }
    mark_failed(index, &plan.source, &mut episodes, &spans);
    plan.tasks = match lerobot_tasks {
        Some(t) => t,
        None => task_ids.into_iter().map(|(t, i)| (i, t)).collect(),
    };
    let (whole, broken): (Vec<_>, Vec<_>) =
        episodes.into_iter().partition(|e| e.incomplete.is_none());
    if let Some(e) = broken.first().filter(|_| !opts.drop_incomplete) {
        return Err(Error::Export {
            msg: format!(
                "{}: episode {} is not whole in the bank ({}); export writes whole episodes: pass --drop-incomplete to leave out the {} such episode(s)",
                opts.bank.display(),
                e.name,
                e.incomplete.as_deref().unwrap_or_default(),
                broken.len()
            ),
        });
    }
    if whole.is_empty() {
        return Err(Error::Export {
            msg: format!(
                "{}: no episode of the bank is whole ({} left out); nothing to export",
                opts.bank.display(),
                broken.len()
            ),
        });
    }
    plan.episodes = whole;
    plan.dropped = broken;
    Ok(())
}

/// D of the bank's `[f, T, D]` action chunks, from its first shard's header.
fn action_len(opts: &ExportOptions, index: &BankIndex) -> Result<Option<usize>> {
    let Some(first) = index.shards.first() else {
        return Ok(None);
    };
    let shard = crate::bank::ShardFile::open_header(&opts.bank.join(&first.file))?;
    Ok(shard
        .header
        .tensors
        .get(crate::schema::tensor::ACTIONS)
        .and_then(|t| (t.shape.len() == 3).then(|| t.shape[2])))
}

/// Marks the episodes that hold a frame recorded as failed (LeRobot ids name the episode;
/// in a directory bank, the episode whose span holds the failed position, or both neighbours
/// when it falls between two episodes).
fn mark_failed(
    index: &BankIndex,
    source: &RowSource,
    episodes: &mut [EpisodePlan],
    spans: &[(i64, i64)],
) {
    for f in &index.failed {
        let why = format!("frame {} failed at generation ({})", f.id, f.reason);
        match source {
            RowSource::LeRobot { .. } | RowSource::Rlds { .. } => {
                let ep =
                    f.id.rsplit('/')
                        .nth(1)
                        .and_then(|s| s.strip_prefix("ep"))
                        .and_then(|s| s.parse::<i64>().ok());
                if let Some(e) = episodes.iter_mut().find(|e| Some(e.key) == ep) {
                    e.incomplete.get_or_insert(why);
                }
            }
            RowSource::Dir => {
                let p = f.frame_index as i64;
                let inside = spans.iter().position(|&(a, b)| a <= p && p <= b);
                let hit: Vec<usize> = match inside {
                    Some(i) => vec![i],
                    None => {
                        let before = spans.iter().rposition(|&(_, b)| b < p);
                        let after = spans.iter().position(|&(a, _)| a > p);
                        before.into_iter().chain(after).collect()
                    }
                };
                for i in hit {
                    episodes[i].incomplete.get_or_insert_with(|| why.clone());
                }
            }
        }
    }
}

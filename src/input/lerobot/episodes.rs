//! Episode and task metadata of a LeRobot dataset, read once per run: which rows (global
//! `index` range) and which data / video files each episode has, and the task strings.
//!
//! Checked here, before any data row is read: the files the path templates give stay inside
//! the dataset (no `..` out of it, no absolute path, no link out of it), v3.0's `length`
//! agrees with `dataset_from_index..dataset_to_index`, and each episode's video span
//! (`from_timestamp..to_timestamp`) is as long as its frames at the dataset's fps and overlaps
//! no other episode's span of the same file. The rows themselves are checked against the
//! lengths when a run reads them (`rows.rs`).

use super::info::{Info, Version, fill_template};
use crate::error::{Error, Result};
use crate::input::confine::{Confinement, read_regular, resolve};
use crate::input::parquet::{Table, as_f64, as_i64, as_str, get};
use crate::input::video::TOLERANCE_S;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Where one camera's frames of an episode are.
#[derive(Clone, Debug, PartialEq)]
pub struct VideoSpan {
    /// The mp4 file.
    pub file: PathBuf,
    /// The episode's first frame's time in that file, seconds (0 in v2.1).
    pub from_timestamp_s: f64,
    /// The end of the episode's span in that file, seconds (v2.1: its length over the fps).
    pub to_timestamp_s: f64,
}

/// One episode.
#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    /// `episode_index`.
    pub index: u64,
    /// Rows (frames) in the episode.
    pub length: u64,
    /// Global `index` of its first row.
    pub from_index: u64,
    /// The data parquet file holding its rows.
    pub data_file: PathBuf,
    /// Per video key, where its frames are.
    pub videos: BTreeMap<String, VideoSpan>,
    /// The metadata file that lists it (`meta/episodes.jsonl`, a `meta/episodes/` parquet).
    pub listed_in: PathBuf,
}

/// Episodes (in `episode_index` order) and tasks (`task_index` → string).
#[derive(Clone, Debug)]
pub struct Meta {
    /// The episodes, in increasing `episode_index`.
    pub episodes: Vec<Episode>,
    /// Task strings by `task_index`.
    pub tasks: BTreeMap<i64, String>,
    /// The metadata files read (part of the dataset digest), in order.
    pub files: Vec<PathBuf>,
}

/// Reads the episode and task metadata; video spans only for `video_keys`.
pub fn read(root: &Path, info: &Info, video_keys: &[String]) -> Result<Meta> {
    let meta = match info.version {
        Version::V30 => read_v30(root, info, video_keys)?,
        Version::V21 => read_v21(root, info, video_keys)?,
    };
    if meta.episodes.is_empty() {
        return Err(Error::Dataset {
            msg: "LeRobot dataset has no episodes".into(),
            path: root.join("meta"),
        });
    }
    for w in meta.episodes.windows(2) {
        if w[1].index <= w[0].index {
            return Err(Error::Dataset {
                msg: format!(
                    "episode {} is listed after episode {}; episodes must be in increasing order",
                    w[1].index, w[0].index
                ),
                path: root.join("meta"),
            });
        }
    }
    confine_files(root, &meta)?;
    check_video_spans(root, info, &meta)?;
    Ok(meta)
}

/// The files of every episode stay inside the dataset: a data parquet or mp4 that is a link
/// out of it is refused, naming the episode.
fn confine_files(root: &Path, meta: &Meta) -> Result<()> {
    let mut c = Confinement::new(root)?;
    for e in &meta.episodes {
        let files = std::iter::once(("data", &e.data_file))
            .chain(e.videos.iter().map(|(k, v)| (k.as_str(), &v.file)));
        for (what, file) in files {
            if let Some(real) = c.escape(file) {
                return Err(Error::Dataset {
                    msg: format!(
                        "episode {}: its {} file resolves to {}, outside the dataset directory {}",
                        e.index,
                        if what == "data" {
                            "data".to_string()
                        } else {
                            format!("`{what}` video")
                        },
                        real.display(),
                        c.root().display()
                    ),
                    path: file.clone(),
                });
            }
        }
    }
    Ok(())
}

/// Each episode's span of each video is as long as its frames at the dataset's fps (half a
/// frame of slack), and no two spans of one file overlap: a wrong `from_timestamp` would
/// otherwise give an episode another episode's images.
fn check_video_spans(root: &Path, info: &Info, meta: &Meta) -> Result<()> {
    let rel = |p: &Path| p.strip_prefix(root).unwrap_or(p).display().to_string();
    let half_frame = 0.5 / info.fps;
    // (video key, file) → (from, to, episode) of each span in it.
    type Spans<'a> = Vec<(f64, f64, &'a Episode)>;
    let mut by_file: BTreeMap<(&str, &Path), Spans> = BTreeMap::new();
    for e in &meta.episodes {
        for (k, v) in &e.videos {
            let span = v.to_timestamp_s - v.from_timestamp_s;
            let want = e.length as f64 / info.fps;
            if (span - want).abs() > half_frame + TOLERANCE_S {
                return Err(Error::Dataset {
                    msg: format!(
                        "episode {}: its `{k}` span of {} (videos/{k}/from_timestamp..to_timestamp) is {}..{} s, {span:.4} s long, but its {} frames at {} fps take {want:.4} s",
                        e.index,
                        rel(&v.file),
                        v.from_timestamp_s,
                        v.to_timestamp_s,
                        e.length,
                        info.fps
                    ),
                    path: e.listed_in.clone(),
                });
            }
            by_file
                .entry((k.as_str(), v.file.as_path()))
                .or_default()
                .push((v.from_timestamp_s, v.to_timestamp_s, e));
        }
    }
    for ((k, file), mut spans) in by_file {
        spans.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.2.index.cmp(&b.2.index)));
        for w in spans.windows(2) {
            let ((a_from, a_to, a), (b_from, b_to, b)) = (w[0], w[1]);
            if b_from < a_to - TOLERANCE_S {
                return Err(Error::Dataset {
                    msg: format!(
                        "episode {}: its `{k}` span {b_from}..{b_to} s of {} overlaps episode {}'s {a_from}..{a_to} s (each episode's frames must have their own span of the file)",
                        b.index,
                        rel(file),
                        a.index
                    ),
                    path: b.listed_in.clone(),
                });
            }
        }
    }
    Ok(())
}

/// The dataset file that template `name` (`data_path`, `video_path`) gives for these values:
/// a relative path that stays inside the dataset.
fn template(
    root: &Path,
    info: &Info,
    name: &str,
    t: &str,
    strs: &[(&str, &str)],
    ints: &[(&str, u64)],
) -> Result<PathBuf> {
    let bad = |msg: String| Error::Dataset {
        msg: format!("LeRobot info: `{name}` `{t}`: {msg}"),
        path: info.path.clone(),
    };
    let rel = fill_template(t, strs, ints).map_err(bad)?;
    resolve(root, &rel).map_err(bad)
}

fn read_v30(root: &Path, info: &Info, video_keys: &[String]) -> Result<Meta> {
    let dir = root.join("meta").join("episodes");
    let mut files = parquet_files(&dir)?;
    files.sort();
    if files.is_empty() {
        return Err(Error::Dataset {
            msg: "no episode metadata (meta/episodes/chunk-*/file-*.parquet)".into(),
            path: dir,
        });
    }
    let mut episodes = Vec::new();
    for file in &files {
        let t = Table::open(file)?;
        let mut cols: Vec<String> = [
            "episode_index",
            "length",
            "dataset_from_index",
            "dataset_to_index",
            "data/chunk_index",
            "data/file_index",
        ]
        .map(String::from)
        .to_vec();
        for k in video_keys {
            for c in [
                "chunk_index",
                "file_index",
                "from_timestamp",
                "to_timestamp",
            ] {
                cols.push(format!("videos/{k}/{c}"));
            }
        }
        let names: Vec<&str> = cols.iter().map(String::as_str).collect();
        t.for_each_row(&names, None, |row| {
            let int = |c: &str| {
                get(row, c)
                    .and_then(as_i64)
                    .and_then(|x| u64::try_from(x).ok())
                    .ok_or_else(|| {
                        t.error(format!("episode row: `{c}` must be a non-negative integer"))
                    })
            };
            let index = int("episode_index")?;
            let (length, from_index) = (int("length")?, int("dataset_from_index")?);
            let to_index = int("dataset_to_index")?;
            if to_index.checked_sub(from_index) != Some(length) {
                return Err(t.error(format!(
                    "episode {index}: length {length} disagrees with its dataset_from_index..dataset_to_index, {from_index}..{to_index} ({} rows)",
                    to_index as i128 - from_index as i128
                )));
            }
            let data_file = template(
                root,
                info,
                "data_path",
                &info.data_path,
                &[],
                &[
                    ("chunk_index", int("data/chunk_index")?),
                    ("file_index", int("data/file_index")?),
                ],
            )?;
            let videos = video_spans(root, info, video_keys, &t, row, index)?;
            episodes.push(Episode {
                index,
                length,
                from_index,
                data_file,
                videos,
                listed_in: file.clone(),
            });
            Ok(true)
        })?;
    }
    episodes.sort_by_key(|e| e.index);
    let tasks_path = root.join("meta").join("tasks.parquet");
    let tasks = read_tasks_parquet(&tasks_path)?;
    files.push(tasks_path);
    Ok(Meta {
        episodes,
        tasks,
        files,
    })
}

/// An episode row's span of each camera's video (v3.0: `videos/<key>/{chunk,file}_index`,
/// `from_timestamp`, `to_timestamp`).
fn video_spans(
    root: &Path,
    info: &Info,
    video_keys: &[String],
    t: &Table,
    row: &parquet::record::Row,
    index: u64,
) -> Result<BTreeMap<String, VideoSpan>> {
    let int = |c: &str| {
        get(row, c)
            .and_then(as_i64)
            .and_then(|x| u64::try_from(x).ok())
            .ok_or_else(|| t.error(format!("episode row: `{c}` must be a non-negative integer")))
    };
    let mut videos = BTreeMap::new();
    for k in video_keys {
        let video_path = info.video_path.as_deref().ok_or_else(|| {
            t.error(format!(
                "episode {index}: `{k}` is a video but info.json has no video_path"
            ))
        })?;
        let file = template(
            root,
            info,
            "video_path",
            video_path,
            &[("video_key", k)],
            &[
                ("chunk_index", int(&format!("videos/{k}/chunk_index"))?),
                ("file_index", int(&format!("videos/{k}/file_index"))?),
            ],
        )?;
        let time = |c: &str| {
            let c = format!("videos/{k}/{c}");
            get(row, &c)
                .and_then(as_f64)
                .filter(|x| x.is_finite() && *x >= 0.0)
                .ok_or_else(|| {
                    t.error(format!(
                        "episode {index}: `{c}` must be a non-negative number"
                    ))
                })
        };
        videos.insert(
            k.clone(),
            VideoSpan {
                file,
                from_timestamp_s: time("from_timestamp")?,
                to_timestamp_s: time("to_timestamp")?,
            },
        );
    }
    Ok(videos)
}

fn read_tasks_parquet(path: &Path) -> Result<BTreeMap<i64, String>> {
    let t = Table::open(path)?;
    let columns = t.columns();
    let text_col = ["task", "__index_level_0__"]
        .into_iter()
        .find(|c| columns.iter().any(|x| x == c))
        .ok_or_else(|| {
            t.error("no task string column (`task` or the pandas index `__index_level_0__`)")
        })?;
    let mut tasks = BTreeMap::new();
    t.for_each_row(&["task_index", text_col], None, |row| {
        let i = get(row, "task_index").and_then(as_i64);
        let s = get(row, text_col).and_then(as_str);
        match (i, s) {
            (Some(i), Some(s)) => {
                tasks.insert(i, s.to_string());
                Ok(true)
            }
            _ => Err(t.error(format!(
                "a row without an integer `task_index` and a string `{text_col}`"
            ))),
        }
    })?;
    Ok(tasks)
}

fn parquet_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let rd = std::fs::read_dir(dir).map_err(|e| Error::io("listing", dir, e))?;
    for entry in rd {
        let p = entry.map_err(|e| Error::io("listing", dir, e))?.path();
        if p.is_dir() {
            out.extend(parquet_files(&p)?);
        } else if p.extension().is_some_and(|x| x == "parquet") {
            out.push(p);
        }
    }
    Ok(out)
}

fn jsonl(path: &Path) -> Result<Vec<(usize, Value)>> {
    let bytes = read_regular(path)?;
    let text = String::from_utf8(bytes).map_err(|e| Error::Dataset {
        msg: format!("not UTF-8 text ({e})"),
        path: path.to_path_buf(),
    })?;
    let text = text.strip_prefix('\u{feff}').unwrap_or(&text);
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let v = serde_json::from_str(line).map_err(|e| Error::Manifest {
            line: i + 1,
            frame_id: None,
            msg: format!("invalid JSON ({e})"),
            path: path.to_path_buf(),
        })?;
        out.push((i + 1, v));
    }
    Ok(out)
}

fn read_v21(root: &Path, info: &Info, video_keys: &[String]) -> Result<Meta> {
    let ep_path = root.join("meta").join("episodes.jsonl");
    let mut rows = Vec::new();
    for (line, v) in jsonl(&ep_path)? {
        let int = |k: &str| {
            v.get(k)
                .and_then(Value::as_u64)
                .ok_or_else(|| Error::Manifest {
                    line,
                    frame_id: None,
                    msg: format!("`{k}` must be a non-negative integer"),
                    path: ep_path.clone(),
                })
        };
        rows.push((int("episode_index")?, int("length")?));
    }
    rows.sort();
    let mut episodes = Vec::new();
    let mut from_index = 0;
    for (index, length) in rows {
        let chunk = index / info.chunks_size;
        let data_file = template(
            root,
            info,
            "data_path",
            &info.data_path,
            &[],
            &[("episode_chunk", chunk), ("episode_index", index)],
        )?;
        let mut videos = BTreeMap::new();
        for k in video_keys {
            let vp = info.video_path.as_deref().ok_or_else(|| Error::Dataset {
                msg: format!("`{k}` is a video but info.json has no video_path"),
                path: info.path.clone(),
            })?;
            let file = template(
                root,
                info,
                "video_path",
                vp,
                &[("video_key", k)],
                &[("episode_chunk", chunk), ("episode_index", index)],
            )?;
            videos.insert(
                k.clone(),
                VideoSpan {
                    file,
                    from_timestamp_s: 0.0,
                    to_timestamp_s: length as f64 / info.fps,
                },
            );
        }
        episodes.push(Episode {
            index,
            length,
            from_index,
            data_file,
            videos,
            listed_in: ep_path.clone(),
        });
        from_index = from_index
            .checked_add(length)
            .ok_or_else(|| Error::Dataset {
                msg: format!("episode {index}: the episodes' lengths add up past 2^64 rows"),
                path: ep_path.clone(),
            })?;
    }
    let tasks_path = root.join("meta").join("tasks.jsonl");
    let mut tasks = BTreeMap::new();
    for (line, v) in jsonl(&tasks_path)? {
        match (
            v.get("task_index").and_then(Value::as_i64),
            v.get("task").and_then(Value::as_str),
        ) {
            (Some(i), Some(s)) => {
                tasks.insert(i, s.to_string());
            }
            _ => {
                return Err(Error::Manifest {
                    line,
                    frame_id: None,
                    msg: "expected {\"task_index\": integer, \"task\": string}".into(),
                    path: tasks_path,
                });
            }
        }
    }
    Ok(Meta {
        episodes,
        tasks,
        files: vec![ep_path, tasks_path],
    })
}

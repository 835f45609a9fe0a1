//! Episode and task metadata of a LeRobot dataset, read once per run: which rows (global
//! `index` range) and which data / video files each episode has, and the task strings.

use super::info::{Info, Version, fill_template};
use crate::error::{Error, Result};
use crate::input::parquet::{Table, as_f64, as_i64, as_str, get};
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
    Ok(meta)
}

fn template(info: &Info, t: &str, strs: &[(&str, &str)], ints: &[(&str, u64)]) -> Result<PathBuf> {
    fill_template(t, strs, ints)
        .map(PathBuf::from)
        .map_err(|msg| Error::Dataset {
            msg,
            path: info.path.clone(),
        })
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
            "data/chunk_index",
            "data/file_index",
        ]
        .map(String::from)
        .to_vec();
        for k in video_keys {
            for c in ["chunk_index", "file_index", "from_timestamp"] {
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
            let data_file = root.join(template(
                info,
                &info.data_path,
                &[],
                &[
                    ("chunk_index", int("data/chunk_index")?),
                    ("file_index", int("data/file_index")?),
                ],
            )?);
            let mut videos = BTreeMap::new();
            for k in video_keys {
                let video_path = info.video_path.as_deref().ok_or_else(|| {
                    t.error(format!(
                        "episode {index}: `{k}` is a video but info.json has no video_path"
                    ))
                })?;
                let file = root.join(template(
                    info,
                    video_path,
                    &[("video_key", k)],
                    &[
                        ("chunk_index", int(&format!("videos/{k}/chunk_index"))?),
                        ("file_index", int(&format!("videos/{k}/file_index"))?),
                    ],
                )?);
                let c = format!("videos/{k}/from_timestamp");
                let from = get(row, &c)
                    .and_then(as_f64)
                    .filter(|x| x.is_finite() && *x >= 0.0);
                let from_timestamp_s = from.ok_or_else(|| {
                    t.error(format!(
                        "episode {index}: `{c}` must be a non-negative number"
                    ))
                })?;
                videos.insert(
                    k.clone(),
                    VideoSpan {
                        file,
                        from_timestamp_s,
                    },
                );
            }
            episodes.push(Episode {
                index,
                length: int("length")?,
                from_index: int("dataset_from_index")?,
                data_file,
                videos,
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
    let text = std::fs::read_to_string(path).map_err(|e| Error::io("reading", path, e))?;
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
        let data_file = root.join(template(
            info,
            &info.data_path,
            &[],
            &[("episode_chunk", chunk), ("episode_index", index)],
        )?);
        let mut videos = BTreeMap::new();
        for k in video_keys {
            let vp = info.video_path.as_deref().ok_or_else(|| Error::Dataset {
                msg: format!("`{k}` is a video but info.json has no video_path"),
                path: info.path.clone(),
            })?;
            let file = root.join(template(
                info,
                vp,
                &[("video_key", k)],
                &[("episode_chunk", chunk), ("episode_index", index)],
            )?);
            videos.insert(
                k.clone(),
                VideoSpan {
                    file,
                    from_timestamp_s: 0.0,
                },
            );
        }
        episodes.push(Episode {
            index,
            length,
            from_index,
            data_file,
            videos,
        });
        from_index += length;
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

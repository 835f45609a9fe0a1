//! Reading the data rows a window needs: only the needed columns, from the row groups whose
//! `index` statistics meet the window; and, first, checking the rows of the window's episodes
//! against their metadata ([`Opened::check_episode_rows`]).

use super::Opened;
use super::episodes::Episode;
use super::info::{Feature, Version};
use crate::error::Result;
use crate::input::parquet::{Table, as_f64, as_i64, flatten_f64, get, kind};
use std::collections::{BTreeMap, HashMap};
use std::ops::Range;
use std::path::{Path, PathBuf};

/// One data row's values that frames need.
#[derive(Clone, Debug)]
pub(super) struct RowData {
    pub(super) episode_index: i64,
    pub(super) frame_index: i64,
    pub(super) timestamp: f32,
    pub(super) task_index: i64,
    pub(super) action: Option<Vec<f32>>,
    pub(super) state: Option<Vec<f32>>,
    /// Values of each calibration column, by column name.
    pub(super) calib: BTreeMap<String, Vec<f64>>,
}

impl Opened {
    pub(super) fn read_rows(&self, rows: Range<u64>) -> Result<HashMap<u64, RowData>> {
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
        self.check_episode_rows(rows.clone())?;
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

    /// Checks the rows of every episode that selected rows `rows` belong to against the
    /// episode metadata, before anything relies on it: its data file holds exactly `length`
    /// rows of the episode, at global `index` `from_index..from_index + length` with
    /// `frame_index` 0, 1, ... in that order, and no `index` twice. Reads three integer
    /// columns of the row groups whose `episode_index` statistics meet those episodes.
    fn check_episode_rows(&self, rows: Range<u64>) -> Result<()> {
        let mut by_file: BTreeMap<&Path, Vec<&Episode>> = BTreeMap::new();
        for pos in self.touched(rows) {
            let e = &self.meta.episodes[pos];
            by_file.entry(&e.data_file).or_default().push(e);
        }
        for (file, episodes) in by_file {
            let t = Table::open(file)?;
            let lo = episodes.iter().map(|e| e.index).min().unwrap_or(0);
            let hi = episodes.iter().map(|e| e.index).max().unwrap_or(0);
            // index → (episode, frame) of every row read; rows of the checked episodes by episode.
            let mut at: HashMap<u64, (i64, i64)> = HashMap::new();
            let mut of: BTreeMap<u64, Vec<(u64, i64)>> = BTreeMap::new();
            let wanted: std::collections::HashSet<u64> = episodes.iter().map(|e| e.index).collect();
            t.for_each_row_where(
                &["index", "episode_index", "frame_index"],
                Some(("episode_index", lo..hi + 1)),
                |row| {
                    let int = |c: &str| get(row, c).and_then(as_i64);
                    let (Some(index), Some(ep), Some(frame)) =
                        (int("index"), int("episode_index"), int("frame_index"))
                    else {
                        return Err(t.error(
                            "a row without integer `index`, `episode_index` and `frame_index`",
                        ));
                    };
                    let index = u64::try_from(index)
                        .map_err(|_| t.error(format!("a row with a negative `index` ({index})")))?;
                    if let Some((e0, f0)) = at.insert(index, (ep, frame)) {
                        return Err(t.error(format!(
                            "index {index} appears in 2 rows of this data file (episode {e0} frame {f0} and episode {ep} frame {frame}); each row needs its own index"
                        )));
                    }
                    if let Ok(e) = u64::try_from(ep)
                        && wanted.contains(&e)
                    {
                        of.entry(e).or_default().push((index, frame));
                    }
                    Ok(true)
                },
            )?;
            for e in episodes {
                let mut rows = of.remove(&e.index).unwrap_or_default();
                rows.sort_unstable();
                self.check_one_episode(e, &rows, &t)?;
            }
        }
        Ok(())
    }

    /// [`Opened::check_episode_rows`] for one episode whose rows in its data file are `rows`
    /// (`(index, frame_index)`, sorted by index, no index twice).
    fn check_one_episode(&self, e: &Episode, rows: &[(u64, i64)], t: &Table) -> Result<()> {
        let listed = rel(&self.root, &e.listed_in);
        let (from, len) = (e.from_index, e.length);
        if rows.len() as u64 != len {
            return Err(t.error(format!(
                "episode {}: {listed} gives it length {len}, but this data file has {} rows of episode {}",
                e.index,
                rows.len(),
                e.index
            )));
        }
        let (Some(&(first, _)), Some(&(last, _))) = (rows.first(), rows.last()) else {
            return Ok(());
        };
        if first != from || last + 1 != from + len {
            let why = match self.info.version {
                Version::V21 => "v2.1: after the lengths of the episodes before it",
                Version::V30 => "dataset_from_index..dataset_to_index",
            };
            return Err(t.error(format!(
                "episode {}: the episode metadata puts its {len} rows at index {from}..{} ({why}), but this data file holds them at index {first}..{}",
                e.index,
                from + len,
                last + 1
            )));
        }
        for (k, &(index, frame)) in rows.iter().enumerate() {
            if frame != k as i64 {
                return Err(t.error(format!(
                    "episode {}: the row with index {index} has frame_index {frame}; expected {k} (rows in index order number the episode's frames 0, 1, ...)",
                    e.index
                )));
            }
        }
        Ok(())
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
}

/// `path` relative to the dataset directory, for messages.
fn rel(root: &Path, path: &Path) -> String {
    path.strip_prefix(root)
        .map(PathBuf::from)
        .unwrap_or_else(|_| path.to_path_buf())
        .display()
        .to_string()
}

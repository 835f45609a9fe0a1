//! Reading the data rows a window needs: only the needed columns, from the row groups whose
//! `index` statistics meet the window.

use super::Opened;
use super::info::Feature;
use crate::error::Result;
use crate::input::parquet::{Table, as_f64, as_i64, flatten_f64, get, kind};
use std::collections::{BTreeMap, HashMap};
use std::ops::Range;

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
}

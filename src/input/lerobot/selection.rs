//! Which rows a run reads: the selected episodes and frames (`--episodes`, `--every`) as
//! positions, and the data-file index ranges a window of them needs (with the action chunk's
//! look-ahead).

use super::episodes::Meta;
use super::{LeRobotOptions, Opened};
use std::collections::BTreeMap;
use std::ops::Range;
use std::path::PathBuf;

/// The selected rows: per selected episode (position in `meta.episodes`), how many rows.
pub(super) struct Selection {
    /// `(episode position, selected rows)` in order.
    pub(super) episodes: Vec<(usize, u64)>,
    /// Selected rows before each entry of `episodes`.
    pub(super) prefix: Vec<u64>,
    pub(super) rows: u64,
}

impl Selection {
    pub(super) fn new(meta: &Meta, opts: &LeRobotOptions) -> Selection {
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
    pub(super) fn row(&self, p: u64, every: u64) -> (usize, u64) {
        let i = self.prefix.partition_point(|&x| x <= p) - 1;
        (self.episodes[i].0, (p - self.prefix[i]) * every)
    }
}

impl Opened {
    /// The episodes (positions in `meta.episodes`) that selected rows `rows` belong to, in order.
    pub(super) fn touched(&self, rows: Range<u64>) -> Vec<usize> {
        let mut out = Vec::new();
        if rows.is_empty() {
            return out;
        }
        let first = self.selection.prefix.partition_point(|&x| x <= rows.start) - 1;
        let last = self.selection.prefix.partition_point(|&x| x < rows.end) - 1;
        for i in first..=last {
            out.push(self.selection.episodes[i].0);
        }
        out
    }

    /// Global index ranges (per data file) that selected rows `rows` need, with the action look-ahead.
    pub(super) fn needed(&self, rows: Range<u64>) -> BTreeMap<PathBuf, Vec<Range<u64>>> {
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
}

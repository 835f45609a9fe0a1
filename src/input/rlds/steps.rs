//! Every selected episode's place and step count, for [`Opened::index`]: from the step
//! table kept in the bank ([`super::table`]) where it still describes the file, else by a
//! header walk of the file's records ([`super::walk`]).

use super::features::{Kind, Spec};
use super::tfrecord::{self, RecordAt};
use super::{EpisodeEntry, Opened, dataset_err, episode, table, walk};
use crate::error::{Error, Result};
use std::io::BufReader;
use std::path::Path;

impl Opened {
    /// Every record of every shard: its place, steps and episode name, from the step table
    /// where it still describes the file, else counted by a header walk (and the table
    /// updated); the shards' sizes go into the digest.
    pub(super) fn index(
        &mut self,
        file_path: Option<&Spec>,
        features_blake3: &str,
        h: &mut blake3::Hasher,
    ) -> Result<()> {
        let dir = self.rlds.steps_table_dir.clone();
        let _lock = dir.as_deref().map(table::TableLock::acquire).transpose()?;
        let cached = dir.as_ref().and_then(|d| {
            table::StepTable::read(
                &d.join(table::FILE_NAME),
                &self.name,
                &self.split,
                features_blake3,
            )
        });
        // Entries of files this run does not look at (--episodes) are kept.
        let mut fresh = cached
            .clone()
            .unwrap_or_else(|| table::StepTable::new(&self.name, &self.split, features_blake3));
        let mut counted = false;
        let nc = self.cameras.len();
        let every = self.opts.every.max(1);
        let selected = self.opts.episodes.map_or(0..u64::MAX, |r| r.start..r.end);
        let mut frames = 0usize;
        let mut first_position = 0u64;
        for (shard, (path, want)) in self.shards.iter().enumerate() {
            // `shardLengths` places the file's episodes in the split without opening it.
            let positions = first_position..first_position.saturating_add(*want);
            first_position = positions.end;
            if positions.end <= selected.start || positions.start >= selected.end {
                continue;
            }
            let (file, entry, fresh_count) =
                self.file_entry(path, cached.as_ref(), file_path, h)?;
            counted |= fresh_count;
            if entry.records.len() as u64 != *want {
                return Err(dataset_err(
                    path,
                    format!(
                        "holds {} records; dataset_info.json's shardLengths says {want}",
                        entry.records.len()
                    ),
                ));
            }
            for (record, (offset, data_len, steps, name)) in entry.records.iter().enumerate() {
                let position = positions.start + record as u64;
                if !selected.contains(&position) {
                    continue;
                }
                self.prefix.push(frames);
                frames += steps.div_ceil(every) * nc;
                self.episodes.push(EpisodeEntry {
                    position: position as usize,
                    shard,
                    record,
                    at: RecordAt {
                        offset: *offset,
                        len: *data_len,
                    },
                    steps: *steps,
                    name: name.clone(),
                });
            }
            fresh.files.insert(file, entry);
        }
        if let Some(d) = dir.as_deref().filter(|_| counted) {
            fresh.write(d)?;
        }
        if let Some(r) = self.opts.episodes.filter(|_| self.episodes.is_empty()) {
            let end = if r.end == u64::MAX {
                String::new()
            } else {
                r.end.to_string()
            };
            return Err(Error::Config(format!(
                "no frames selected: --episodes {}..{end} matches none of the split's {first_position} episodes (0..{first_position})",
                r.start
            )));
        }
        if frames == 0 {
            return Err(dataset_err(
                &self.info_path,
                format!("split `{}` has no steps", self.split),
            ));
        }
        Ok(())
    }

    /// One shard file's name and records: the table's entry while it describes the file,
    /// else counted (`true`); its size goes into the digest.
    fn file_entry(
        &self,
        path: &Path,
        cached: Option<&table::StepTable>,
        file_path: Option<&Spec>,
        h: &mut blake3::Hasher,
    ) -> Result<(String, table::FileEntry, bool)> {
        let (len, modified_ns) = table::file_state(path)?;
        h.update(&len.to_le_bytes());
        let file = path
            .file_name()
            .unwrap_or_default()
            .to_string_lossy()
            .into_owned();
        if let Some(e) = cached.and_then(|t| t.entry(&file, len, modified_ns)) {
            return Ok((file, e.clone(), false));
        }
        let records = self.count_file(path, len, file_path)?;
        let entry = table::FileEntry {
            bytes: len,
            modified_ns,
            records,
        };
        Ok((file, entry, true))
    }

    /// The records of one shard file with their steps and names, by a header walk.
    fn count_file(
        &self,
        path: &Path,
        len: u64,
        file_path: Option<&Spec>,
    ) -> Result<Vec<table::RecordRow>> {
        let step_keys: walk::StepKeys = self
            .specs
            .values()
            .filter(|s| s.per_step)
            .filter_map(|s| match &s.kind {
                Kind::Image { .. } | Kind::Text => Some((s.key.clone(), 1)),
                Kind::Ragged { .. } => Some((episode::ragged_keys(&s.key).1, 1)),
                Kind::Tensor { .. } => s
                    .numbers_per_item()
                    .filter(|&n| n > 0)
                    .map(|n| (s.key.clone(), n)),
                Kind::Other(_) => None,
            })
            .collect();
        // A small buffer: the walk reads a few short runs of each record and seeks over the
        // rest, so a larger one would only read more of what it skips.
        let f = crate::fsio::open_regular(path)
            .map_err(|m| dataset_err(path, format!("cannot read: {m}")))?;
        let mut r = BufReader::with_capacity(1024, f);
        let at = tfrecord::scan(&mut r, len).map_err(|m| dataset_err(path, m))?;
        let file = path.file_name().unwrap_or_default().to_string_lossy();
        let mut out = Vec::with_capacity(at.len());
        for (record, &at) in at.iter().enumerate() {
            let fail =
                |m: String| dataset_err(path, format!("record {record} (byte {}): {m}", at.offset));
            let p = walk::probe(
                &mut r,
                at.offset + 12,
                at.len,
                &step_keys,
                file_path.map(|s| s.key.as_str()),
            )
            .map_err(&fail)?;
            let name = match (file_path, p.name) {
                (Some(_), Some(n)) => n,
                (Some(s), None) => {
                    return Err(fail(format!(
                        "features.json names `{}` but the record has no such feature",
                        s.key
                    )));
                }
                (None, _) => format!("{file}:{record}"),
            };
            out.push((at.offset, at.len, p.steps.unwrap_or(0), name));
        }
        Ok(out)
    }
}

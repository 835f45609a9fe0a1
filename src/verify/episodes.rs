//! `verify` of a bank made with `--perturb-per episode`: every written frame of an episode has
//! the same `cam_k_from_cam` per view slot (across shards too); every shard records its
//! episodes' kept slots (`episode_views`), identically where an episode spans shards; a view
//! below `--min-coverage` only in a slot recorded as not reaching it; each record's
//! `min_coverage` is the smallest coverage of its slot over the episode's written frames; and
//! the index's `episode_views` summary matches the shards.

use crate::bank::episode_views::{self, EpisodeViews, SlotChoice};
use crate::bank::reader::read_f64s;
use crate::bank::{BankIndex, ShardData};
use crate::schema::tensor;
use nalgebra::Matrix4;
use std::collections::BTreeMap;

/// What the first written frame of an episode showed.
struct Seen {
    /// Its id.
    frame: String,
    /// Its `cam_k_from_cam` per slot.
    deltas: Vec<Matrix4<f64>>,
    /// The smallest coverage per slot over the episode's frames seen so far.
    min_coverage: Vec<f32>,
}

/// The checks across shards, fed one parsed shard at a time.
#[derive(Default)]
pub(super) struct EpisodeCheck {
    seen: BTreeMap<String, Seen>,
    /// Each episode's record and the shard that first gave it.
    records: BTreeMap<String, (Vec<SlotChoice>, String)>,
}

/// Which views of a shard may be below the minimum coverage (`--perturb-per episode`: those
/// of slots recorded as not reaching it), by frame and slot.
pub(super) type BelowAllowed = Vec<Vec<bool>>;

impl EpisodeCheck {
    /// Checks one shard whose schema holds (`file` names it in problems across shards, `id`
    /// gives frame ids); returns its problems and which views may be below the minimum.
    pub(super) fn shard(
        &mut self,
        index: &BankIndex,
        file: &str,
        shard: &ShardData<Vec<u8>>,
        cov: &[f32],
        id: &dyn Fn(usize) -> String,
    ) -> (Vec<String>, BelowAllowed) {
        let (f, k) = (shard.file.frames(), index.config.views as usize);
        let mut p = Vec::new();
        let mut allowed = vec![vec![false; k]; f];
        let records = match shard.file.episode_views() {
            Ok(Some(r)) => r,
            Ok(None) => {
                p.push("no episode_views metadata (the config says --perturb-per episode)".into());
                return (p, allowed);
            }
            Err(e) => {
                p.push(e.to_string());
                return (p, allowed);
            }
        };
        let mine = self.take_records(k, file, &records, &mut p);
        let episodes = shard.file.episodes().ok().flatten().unwrap_or_default();
        let deltas = read_f64s(shard.tensor_bytes(tensor::CAM_K_FROM_CAM));
        for (fi, allowed) in allowed.iter_mut().enumerate() {
            let Some(Some(e)) = episodes.get(fi) else {
                p.push(format!(
                    "frame {}: no episode (--perturb-per episode)",
                    id(fi)
                ));
                continue;
            };
            match mine.get(e) {
                Some(slots) => {
                    for (a, s) in allowed.iter_mut().zip(slots.iter()) {
                        *a = !s.reached;
                    }
                }
                None => p.push(format!(
                    "frame {}: its episode {e} has no episode_views record in this shard",
                    id(fi)
                )),
            }
            let d: Vec<Matrix4<f64>> = (0..k)
                .map(|v| {
                    let j = 16 * (fi * k + v);
                    Matrix4::from_row_slice(&deltas[j..j + 16])
                })
                .collect();
            let c = &cov[fi * k..(fi + 1) * k];
            match self.seen.get_mut(e.as_str()) {
                None => {
                    self.seen.insert(
                        e.clone(),
                        Seen {
                            frame: id(fi),
                            deltas: d,
                            min_coverage: c.to_vec(),
                        },
                    );
                }
                Some(first) => {
                    for v in (0..k).filter(|&v| d[v] != first.deltas[v]) {
                        p.push(format!(
                            "episode {e} slot {v}: frame {} has a cam_k_from_cam different from frame {}'s (--perturb-per episode gives every frame of an episode one per slot)",
                            id(fi),
                            first.frame
                        ));
                    }
                    for (m, &x) in first.min_coverage.iter_mut().zip(c) {
                        *m = m.min(x);
                    }
                }
            }
        }
        (p, allowed)
    }

    /// A shard's records by episode (those with `k` slots), each checked against the same
    /// episode's record from an earlier shard.
    fn take_records(
        &mut self,
        k: usize,
        file: &str,
        records: &[EpisodeViews],
        p: &mut Vec<String>,
    ) -> BTreeMap<String, Vec<SlotChoice>> {
        let mut mine = BTreeMap::new();
        for r in records {
            if r.slots.len() != k {
                p.push(format!(
                    "episode {}: episode_views records {} slots, the bank has {k} views",
                    r.episode,
                    r.slots.len()
                ));
                continue;
            }
            mine.insert(r.episode.clone(), r.slots.clone());
            match self.records.get(&r.episode) {
                Some((slots, other)) if *slots != r.slots => p.push(format!(
                    "episode {}: its episode_views record differs from {other}'s",
                    r.episode
                )),
                Some(_) => {}
                None => {
                    self.records
                        .insert(r.episode.clone(), (r.slots.clone(), file.to_string()));
                }
            }
        }
        mine
    }

    /// The checks that need every shard: each record's `min_coverage` against the written
    /// frames, and the index's summary (`complete`: every shard could be read).
    pub(super) fn finish(self, index: &BankIndex, complete: bool) -> Vec<String> {
        let mut p = Vec::new();
        if !complete {
            return p;
        }
        for (e, seen) in &self.seen {
            let Some((slots, file)) = self.records.get(e) else {
                continue;
            };
            for (v, (s, &m)) in slots.iter().zip(&seen.min_coverage).enumerate() {
                if s.min_coverage.map(|x| x as f32) != Some(m) {
                    p.push(format!(
                        "{file}: episode {e} slot {v}: episode_views records min_coverage {:?}, its frames' smallest coverage is {m}",
                        s.min_coverage
                    ));
                }
            }
        }
        let merged: BTreeMap<String, Vec<SlotChoice>> =
            self.records.into_iter().map(|(e, (s, _))| (e, s)).collect();
        if index.episode_views.as_ref() != Some(&episode_views::summarize(&merged)) {
            p.push("index.json: episode_views does not match the shards".into());
        }
        p
    }
}

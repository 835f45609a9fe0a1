//! What `--perturb-per episode` kept, as the bank records it: per shard, the `episode_views`
//! metadata lists, for each episode with a frame in the shard's range, each view slot's kept
//! attempt and whether it reached `--min-coverage` on every frame of the episode
//! ([`EpisodeViews`]); `index.json`'s `episode_views` sums them up and lists the slots that did
//! not ([`EpisodeViewsSummary`], as `failed` lists the frames that failed). docs/FORMAT.md.

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// What one view slot of an episode kept.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SlotChoice {
    /// The kept draw of the slot's generator, 0-based (`perturb::episode_rng`).
    pub attempt: u32,
    /// Whether its coverage reached `--min-coverage` on every evaluated frame of the episode
    /// (false: no attempt did, and this one had the largest minimum).
    pub reached: bool,
    /// Its smallest coverage over the episode's evaluated frames; `None` when no frame of the
    /// episode had geometry (none of them is written).
    pub min_coverage: Option<f64>,
}

/// What every view slot of one episode kept (slot k at position k).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeViews {
    /// The episode's name (the shards' `episodes` entries).
    pub episode: String,
    /// One entry per view slot.
    pub slots: Vec<SlotChoice>,
}

/// A slot whose kept ΔT did not reach `--min-coverage` on every frame of its episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SlotBelow {
    /// The episode.
    pub episode: String,
    /// The view slot k.
    pub slot: usize,
    /// The kept attempt (the largest minimum coverage).
    pub attempt: u32,
    /// That minimum (`None`: no frame of the episode had geometry).
    pub min_coverage: Option<f64>,
}

/// `index.json`'s `episode_views`: banks made with `--perturb-per episode` only.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeViewsSummary {
    /// Episodes recorded.
    pub episodes: usize,
    /// Slots recorded (episodes × views).
    pub slots: usize,
    /// Slots whose kept ΔT reached the minimum coverage on every frame.
    pub reached: usize,
    /// The others, by episode name then slot.
    pub not_reached: Vec<SlotBelow>,
}

/// The records of every shard merged by episode name (an episode cut by a shard boundary is
/// recorded by each of its shards, identically); `shards` gives each shard's file name and
/// records, in order. Two different records of one episode are an error naming both shards.
pub fn merge(
    bank: &Path,
    shards: &[(&str, &[EpisodeViews])],
) -> Result<BTreeMap<String, Vec<SlotChoice>>> {
    let mut all: BTreeMap<String, (Vec<SlotChoice>, &str)> = BTreeMap::new();
    for &(file, records) in shards {
        for r in records {
            match all.get(&r.episode) {
                Some((slots, other)) if *slots != r.slots => {
                    return Err(Error::bank_layout(
                        bank.join(file),
                        format!(
                            "its episode_views record of episode {} differs from {other}'s",
                            r.episode
                        ),
                    ));
                }
                Some(_) => {}
                None => {
                    all.insert(r.episode.clone(), (r.slots.clone(), file));
                }
            }
        }
    }
    Ok(all.into_iter().map(|(e, (s, _))| (e, s)).collect())
}

/// The summary of merged records.
pub fn summarize(merged: &BTreeMap<String, Vec<SlotChoice>>) -> EpisodeViewsSummary {
    let mut not_reached = Vec::new();
    let mut slots = 0;
    for (episode, choices) in merged {
        slots += choices.len();
        for (slot, c) in choices.iter().enumerate().filter(|(_, c)| !c.reached) {
            not_reached.push(SlotBelow {
                episode: episode.clone(),
                slot,
                attempt: c.attempt,
                min_coverage: c.min_coverage,
            });
        }
    }
    EpisodeViewsSummary {
        episodes: merged.len(),
        slots,
        reached: slots - not_reached.len(),
        not_reached,
    }
}

//! Resume: prepares the output directory (the bank, or its staging directory under
//! `--overwrite`, `bank::staging`), removes this partition's temporary files left by killed
//! runs, and splits this partition's shards into those kept from an earlier run and those
//! still to do. A shard is kept only when it is complete with this config, follows the schema,
//! still has the bytes `index.json` recorded (when there is one) and its inputs are unchanged;
//! anything else is rebuilt, never re-hashed into trust.

use super::plan::Plan;
use crate::bank::lock::{BankLock, partition_lock_name};
use crate::bank::reader::ShardFile;
use crate::bank::{FailedFrame, dir, staging};
use crate::error::{Error, Result};
use crate::schema;

/// This partition's shards, split by what an earlier run left.
pub(crate) struct ResumeState {
    /// Shards of this partition, in order.
    pub mine: Vec<usize>,
    /// Shards found complete with this config, kept as they are.
    pub kept: Vec<usize>,
    /// Shards to (re)write, in order.
    pub todo: Vec<usize>,
    /// Frames held by the kept shards.
    pub kept_frames: usize,
    /// Failed frames recorded by the kept shards.
    pub kept_failures: Vec<FailedFrame>,
    /// Shards complete with this config but rebuilt, and why (`inputs changed`).
    pub rebuilt: Vec<(usize, &'static str)>,
    /// This partition's lock, held until the run ends.
    pub _lock: BankLock,
}

impl ResumeState {
    /// Frames the run will process (those of the shards to do).
    pub fn frames_to_do(&self, plan: &Plan<'_>) -> usize {
        self.todo.iter().map(|&s| plan.layout.frames(s).len()).sum()
    }
}

/// Prepares `plan.out()` (the bank, or its staging directory for `--overwrite`) and finds
/// what is left to do for this partition.
pub(crate) fn resume(plan: &Plan<'_>) -> Result<ResumeState> {
    let mine: Vec<usize> = plan.opts.partition.shards(plan.layout.shards()).collect();
    let out = plan.out();
    std::fs::create_dir_all(out).map_err(|e| Error::io("creating output directory", out, e))?;
    let p = plan.opts.partition;
    let lock = BankLock::acquire(
        out,
        &partition_lock_name(p.index, p.count),
        &format!("partition {}/{}", p.index, p.count),
    )?;
    staging::prepare(
        out,
        &plan.config,
        plan.staging,
        |s| mine.contains(&s),
        plan.opts.partition.count == 1,
    )?;
    // `--overwrite` rebuilds every shard of a bank; shards already staged by an interrupted
    // overwrite with this config are its own, and kept.
    let keep_complete = !plan.opts.overwrite || plan.staging;
    let recorded = staging::RecordedDigests::read(out);
    let candidates: Vec<(usize, Candidate)> = mine
        .iter()
        .map(|&s| {
            let found = if keep_complete {
                complete_shard(plan, s)
            } else {
                Candidate::Absent
            };
            (s, found)
        })
        .collect();
    let (mut kept, mut todo, mut rebuilt) = (Vec::new(), Vec::new(), Vec::new());
    let (mut kept_frames, mut kept_failures) = (0usize, Vec::new());
    for (s, check) in check_candidates(plan, candidates, &recorded)? {
        match check {
            Kept::Yes(shard) => {
                kept_frames += shard.frames();
                kept_failures.extend(shard.failed()?);
                kept.push(s);
            }
            Kept::No(Some(why)) => {
                rebuilt.push((s, why));
                todo.push(s);
            }
            Kept::No(None) => todo.push(s),
        }
    }
    if !todo.is_empty() {
        dir::drop_stale_index(out)?;
    }
    Ok(ResumeState {
        mine,
        kept,
        todo,
        kept_frames,
        kept_failures,
        rebuilt,
        _lock: lock,
    })
}

/// Whether a shard already present is kept; when not, why it is rebuilt (`None`: it was
/// missing, incomplete or of another config).
enum Kept {
    Yes(Box<ShardFile>),
    No(Option<&'static str>),
}

/// Why a complete shard whose inputs no longer match is rebuilt.
pub(crate) const REBUILT_INPUTS_CHANGED: &str = "inputs changed";
/// Why a complete shard written before input digests were recorded is rebuilt.
pub(crate) const REBUILT_INPUTS_UNKNOWN: &str = "inputs not recorded (an older viewbank wrote it)";

/// Why a complete shard whose bytes differ from what `index.json` recorded is rebuilt.
pub(crate) const REBUILT_CHANGED: &str =
    "its bytes differ from the digest index.json recorded (changed after it was written)";
/// Why a shard whose header departs from the schema is rebuilt.
pub(crate) const REBUILT_SCHEMA: &str = "its tensors do not follow the schema";

/// A shard found in the directory.
enum Candidate {
    /// Missing, incomplete, or of another config.
    Absent,
    /// Complete with this config, its header following the schema.
    Complete(Box<ShardFile>),
    /// Complete with this config but its header departs from the schema.
    BadSchema,
}

/// Checks each complete shard (in parallel, on the run's thread count): that it records its
/// inputs' digest, that its bytes are those `index.json` recorded, and that its inputs are
/// unchanged (the first that fails is the reason it is rebuilt).
fn check_candidates(
    plan: &Plan<'_>,
    candidates: Vec<(usize, Candidate)>,
    recorded: &staging::RecordedDigests,
) -> Result<Vec<(usize, Kept)>> {
    use rayon::prelude::*;
    let pool = plan.budget.worker_pool()?;
    pool.install(|| {
        candidates
            .into_par_iter()
            .map(|(s, found)| {
                let shard = match found {
                    Candidate::Absent => return Ok((s, Kept::No(None))),
                    Candidate::BadSchema => return Ok((s, Kept::No(Some(REBUILT_SCHEMA)))),
                    Candidate::Complete(shard) => shard,
                };
                let Some(inputs) = shard.header.metadata.get(schema::meta::INPUTS_BLAKE3) else {
                    return Ok((s, Kept::No(Some(REBUILT_INPUTS_UNKNOWN))));
                };
                if !recorded.matches(plan.out(), &schema::shard_file_name(s))? {
                    return Ok((s, Kept::No(Some(REBUILT_CHANGED))));
                }
                let now = plan.shard_inputs(s)?;
                Ok(if *inputs == now {
                    (s, Kept::Yes(shard))
                } else {
                    (s, Kept::No(Some(REBUILT_INPUTS_CHANGED)))
                })
            })
            .collect()
    })
}

/// A shard already present is a candidate to keep when its header is intact and its config
/// matches; it is kept only if its tensors also follow the schema for this run's dimensions.
fn complete_shard(plan: &Plan<'_>, s: usize) -> Candidate {
    let path = plan.out().join(schema::shard_file_name(s));
    let Ok(shard) = ShardFile::open_header(&path) else {
        return Candidate::Absent;
    };
    if shard.config().ok().as_ref() != Some(&plan.config) {
        return Candidate::Absent;
    }
    if !shard
        .schema_violations(&plan.shard_dims(shard.frames()))
        .is_empty()
    {
        return Candidate::BadSchema;
    }
    Candidate::Complete(Box::new(shard))
}

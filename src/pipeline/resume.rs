//! Resume: prepares the output directory, refuses (or with `--overwrite` replaces) a bank of
//! another config, removes this partition's temporary files left by killed runs, and splits
//! this partition's shards into those kept from an earlier run and those still to do.

use super::plan::Plan;
use crate::bank::lock::{BankLock, partition_lock_name};
use crate::bank::reader::{self, ShardFile};
use crate::bank::{FailedFrame, dir};
use crate::config::BankConfig;
use crate::error::{Error, Result};
use crate::schema;
use std::path::{Path, PathBuf};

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

/// Prepares `plan.out()` and finds what is left to do for this partition.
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
    prepare_out_dir(plan, &mine)?;
    let (mut kept, mut todo, mut rebuilt) = (Vec::new(), Vec::new(), Vec::new());
    let (mut kept_frames, mut kept_failures) = (0usize, Vec::new());
    let candidates: Vec<(usize, Option<ShardFile>)> = mine
        .iter()
        .map(|&s| {
            let complete = (!plan.opts.overwrite)
                .then(|| complete_shard(plan.out(), s, &plan.config))
                .flatten();
            (s, complete)
        })
        .collect();
    for (s, check) in check_inputs_of(plan, candidates)? {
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

/// Creates the output directory, refuses a bank of another config (unless `--overwrite`, which
/// removes it), and removes temporary files of this partition's shards left by killed runs.
fn prepare_out_dir(plan: &Plan<'_>, mine: &[usize]) -> Result<()> {
    let out = plan.out();
    std::fs::create_dir_all(out).map_err(|e| Error::io("creating output directory", out, e))?;
    if let Some((cfg, path)) = existing_config(out)?
        && cfg != plan.config
    {
        if !plan.opts.overwrite {
            return Err(Error::ConfigMismatch {
                path,
                diff: plan.config.diff(&cfg),
            });
        }
        for s in dir::shards_present(out)? {
            dir::remove(&out.join(schema::shard_file_name(s)))?;
        }
        let index = out.join(schema::INDEX_FILE);
        if index.exists() {
            dir::remove(&index)?;
        }
    }
    let single = plan.opts.partition.count == 1;
    dir::remove_temps(out, |t| match t.shard {
        Some(s) => mine.contains(&s),
        None => t.is_index() && single,
    })
}

/// The config of a bank already in `out` (from `index.json`, else from its first shard with a
/// readable header), with the file it came from.
fn existing_config(out: &Path) -> Result<Option<(BankConfig, PathBuf)>> {
    let index = out.join(schema::INDEX_FILE);
    if index.exists() {
        return Ok(Some((reader::read_index_config(out)?, index)));
    }
    for s in dir::shards_present(out)? {
        let path = out.join(schema::shard_file_name(s));
        if let Ok(shard) = ShardFile::open_header(&path)
            && let Ok(c) = shard.config()
        {
            return Ok(Some((c, path)));
        }
    }
    Ok(None)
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

/// Hashes the inputs of each complete shard (in parallel, on the run's thread count) and
/// keeps those whose recorded `inputs_blake3` still matches.
fn check_inputs_of(
    plan: &Plan<'_>,
    candidates: Vec<(usize, Option<ShardFile>)>,
) -> Result<Vec<(usize, Kept)>> {
    use rayon::prelude::*;
    let pool = plan.budget.worker_pool()?;
    pool.install(|| {
        candidates
            .into_par_iter()
            .map(|(s, shard)| {
                let Some(shard) = shard else {
                    return Ok((s, Kept::No(None)));
                };
                let Some(recorded) = shard.header.metadata.get(schema::meta::INPUTS_BLAKE3) else {
                    return Ok((s, Kept::No(Some(REBUILT_INPUTS_UNKNOWN))));
                };
                let now = plan.shard_inputs(s)?;
                Ok(if *recorded == now {
                    (s, Kept::Yes(Box::new(shard)))
                } else {
                    (s, Kept::No(Some(REBUILT_INPUTS_CHANGED)))
                })
            })
            .collect()
    })
}

/// A shard already present is kept when its header is intact and its config matches.
fn complete_shard(out: &Path, s: usize, config: &BankConfig) -> Option<ShardFile> {
    let shard = ShardFile::open_header(&out.join(schema::shard_file_name(s))).ok()?;
    (shard.config().ok().as_ref() == Some(config)).then_some(shard)
}

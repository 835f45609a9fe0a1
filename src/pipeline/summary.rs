//! [`GenerateSummary`]: what a run did (printed as `--json`), and the index written at its end.

use super::plan::Plan;
use super::resume::ResumeState;
use super::stages::StagesOutput;
use crate::bank::FailedFrame;
use crate::bank::dir::shards_present;
use crate::bank::index::build_index_with_hashes;
use crate::error::Result;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::PathBuf;

/// What a `generate` run did (also printed as `--json`).
#[derive(Clone, Debug, Serialize)]
pub struct GenerateSummary {
    /// `ok`, or `some_failed` when frames failed (exit code 3).
    pub status: &'static str,
    /// The bank directory.
    pub out: PathBuf,
    /// This process's partition, `I/N`.
    pub partition: String,
    /// Frames in the manifest.
    pub manifest_frames: usize,
    /// Shards this partition owns.
    pub shards_in_partition: usize,
    /// Shards this run wrote.
    pub shards_written: usize,
    /// Shards found complete from an earlier run and kept.
    pub shards_kept: usize,
    /// Shards found complete with this config but rebuilt because their inputs changed (or
    /// were not recorded), by file name, with the reason.
    pub shards_rebuilt: Vec<RebuiltShard>,
    /// Frames this run processed (those of the shards it wrote).
    pub frames_processed: usize,
    /// Frames held by this partition's shards (written now or kept).
    pub frames_written: usize,
    /// Frames of this partition's shards recorded as failed.
    pub frames_failed: usize,
    /// Those failed frames, by manifest position.
    pub failed: Vec<FailedFrame>,
    /// Views this run wrote.
    pub views_written: u64,
    /// Bytes of the shards this run wrote.
    pub bytes_written: u64,
    /// Whether this run wrote `index.json` (it does when every shard of the bank is present).
    pub index_written: bool,
    /// Wall time of the run, seconds.
    pub elapsed_s: f64,
    /// Frames processed per second of wall time.
    pub frames_per_s: f64,
    /// Views written per second of wall time.
    pub views_per_s: f64,
    /// Seconds spent inside the geometry source (depth-file reads, or model inference and
    /// post-processing), on its own thread, overlapping the rest.
    pub geometry_s: f64,
    /// Worker threads used (see [`super::plan::worker_threads`]).
    pub worker_threads: usize,
}

/// A complete shard that was rebuilt, and why.
#[derive(Clone, Debug, Serialize)]
pub struct RebuiltShard {
    /// Its file name.
    pub file: String,
    /// `inputs changed`, or `inputs not recorded (...)`.
    pub reason: &'static str,
}

/// Writes `index.json` when every shard of the bank is now present (this run covers the whole
/// bank, or it is the last partition to finish; concurrent writers write identical bytes).
/// Returns whether it did.
pub(crate) fn write_index_if_complete(plan: &Plan<'_>, stages: &StagesOutput) -> Result<bool> {
    let n_shards = plan.layout.shards();
    let present = shards_present(plan.out())?;
    if present.len() != n_shards || !(0..n_shards).all(|s| present.contains(&s)) {
        return Ok(false);
    }
    let known: BTreeMap<String, (u64, String)> = stages
        .written
        .iter()
        .map(|w| (w.file.clone(), (w.bytes, w.blake3.clone())))
        .collect();
    let _lock = crate::bank::lock::BankLock::acquire(
        plan.out(),
        crate::bank::lock::INDEX_LOCK,
        "index.json",
    )?;
    build_index_with_hashes(plan.out(), false, &known)?.write(plan.out())?;
    drop(_lock);
    if plan.staging {
        crate::bank::staging::swap_in(&plan.opts.out)?;
    }
    Ok(true)
}

/// The summary of a finished run.
pub(crate) fn summarize(
    plan: &Plan<'_>,
    resume: ResumeState,
    stages: &StagesOutput,
    index_written: bool,
    elapsed_s: f64,
) -> GenerateSummary {
    let frames_processed = resume.frames_to_do(plan);
    let mut failed = resume.kept_failures;
    let mut frames_written = resume.kept_frames;
    let (mut views_written, mut bytes_written) = (0u64, 0u64);
    for w in &stages.written {
        frames_written += w.frames;
        views_written += w.views;
        bytes_written += w.bytes;
        failed.extend(w.failures.iter().cloned());
    }
    failed.sort_by_key(|f| f.frame_index);
    GenerateSummary {
        status: if failed.is_empty() {
            "ok"
        } else {
            "some_failed"
        },
        out: plan.opts.out.clone(),
        partition: plan.opts.partition.to_string(),
        manifest_frames: plan.layout.manifest_frames,
        shards_in_partition: resume.mine.len(),
        shards_written: stages.written.len(),
        shards_kept: resume.kept.len(),
        shards_rebuilt: resume
            .rebuilt
            .iter()
            .map(|&(s, reason)| RebuiltShard {
                file: crate::schema::shard_file_name(s),
                reason,
            })
            .collect(),
        frames_processed,
        frames_written,
        frames_failed: failed.len(),
        failed,
        views_written,
        bytes_written,
        index_written,
        elapsed_s,
        frames_per_s: frames_processed as f64 / elapsed_s.max(1e-9),
        views_per_s: views_written as f64 / elapsed_s.max(1e-9),
        geometry_s: stages.geometry_s,
        worker_threads: plan.budget.workers,
    }
}

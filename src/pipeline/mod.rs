//! `generate`: the pipeline from a dataset to a bank, as named stages.
//!
//! ```text
//! GenerateOptions ──checked()──▶ CheckedOptions ──Plan::new──▶ Plan (dataset, config,
//!   ShardLayout, Budget, buffer pools)
//!     └─▶ resume: out dir, config check, kept vs to-do shards      (resume.rs)
//!     └─▶ check inputs of the to-do frames, before any work
//!     └─▶ stages: geometry → render (OrderedWindow) → writer → syncer (stages.rs,
//!           per-frame work in render.rs, shard files in writer.rs)
//!     └─▶ index.json when the bank is complete; GenerateSummary    (summary.rs)
//! ```
//!
//! Memory is bounded by the [`plan::Budget`], not by the dataset (docs/SCALING.md).
//!
//! **Determinism.** Output bytes depend only on the input and the [`BankConfig`], never on
//! thread count, partitioning or scheduling: a frame's randomness is
//! [`crate::perturb::frame_rng`]`(seed, frame id)`, view selection takes, in draw order, the
//! first `views` candidates whose coverage reaches the minimum, and frames reach the writer in
//! manifest order. With `--perturb-per episode` the ΔTs are chosen per episode first, from
//! (seed, episode, slot) and the episode's own frames (`episodes.rs`). docs/ARCHITECTURE.md describes the stages and who owns what.
//!
//! [`BankConfig`]: crate::config::BankConfig

mod episodes;
mod inputs;
mod options;
mod partition;
/// The checked plan: shard layout and budget.
pub mod plan;
mod pool;
mod render;
mod resume;
mod spans;
mod stages;
mod summary;
mod writer;

pub use options::{
    CheckedOptions, DEFAULT_FRAMES_PER_SHARD, DEFAULT_MAX_ATTEMPTS, DEFAULT_MAX_ROTATION_DEG,
    DEFAULT_MAX_TRANSLATION_M, DEFAULT_MIN_COVERAGE, DEFAULT_SEED, DEFAULT_VIEWS, GenerateOptions,
    GeometryRequest, MAX_RESIZE_SIDE,
};
pub use partition::Partition;
pub use plan::{Budget, ShardLayout, available_cores, worker_threads};
pub use render::{FailReason, REASON_COVERAGE, REASON_METADATA_TOO_LARGE, REASON_NO_GEOMETRY};
pub use summary::{GenerateSummary, RebuiltShard};

use crate::error::{Error, Result};
use crate::geometry::GeometrySource;
use crate::progress::Progress;
use crate::schema;
use plan::Plan;
use std::time::Instant;

/// Runs `generate`. Frames that fail (coverage, no geometry) are recorded and skipped; bad
/// input is an error that leaves no shard of the affected range under its final name.
pub fn generate(
    opts: &CheckedOptions,
    geometry: &dyn GeometrySource,
    progress: &dyn Progress,
) -> Result<GenerateSummary> {
    let started = Instant::now();
    let mut plan = Plan::new(opts, geometry)?;
    let resume = resume::resume(&plan)?;
    check_inputs(&plan, &resume.todo, geometry)?;
    plan.choices = episodes::choose(&plan, &resume.todo, geometry, progress)?;
    for &s in &resume.kept {
        progress.shard_done(&schema::shard_file_name(s), 0, true);
    }
    for (s, why) in &resume.rebuilt {
        progress.note(&format!("{} rebuilt: {why}", schema::shard_file_name(*s)));
    }
    progress.start(resume.frames_to_do(&plan) as u64);
    let stages = stages::run_stages(&plan, &resume.todo, geometry, progress)?;
    progress.finish();
    let index_written = summary::write_index_if_complete(&plan, &stages)?;
    let elapsed_s = started.elapsed().as_secs_f64();
    Ok(summary::summarize(
        &plan,
        resume,
        &stages,
        index_written,
        elapsed_s,
    ))
}

/// Checks, before any work, that every frame of the shards to do can get geometry and that
/// its files exist (with `--perturb-per episode`, every frame of their episodes).
fn check_inputs(plan: &Plan<'_>, todo: &[usize], geometry: &dyn GeometrySource) -> Result<()> {
    for frame in episodes::frames_read(plan, todo) {
        geometry.check_frame(frame)?;
        for p in std::iter::once(&frame.image).chain(frame.depth.as_ref()) {
            let problem = match std::fs::metadata(p) {
                Ok(m) if m.is_file() => continue,
                Ok(m) if m.is_dir() => "not a regular file (a directory)",
                Ok(_) => "not a regular file (a FIFO, socket or device)",
                Err(_) => "file not found",
            };
            return Err(Error::Frame {
                frame_id: frame.id.clone(),
                msg: match frame.line {
                    0 => problem.to_string(),
                    line => format!("manifest line {line}: {problem}"),
                },
                path: p.clone(),
            });
        }
    }
    Ok(())
}

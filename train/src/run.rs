//! A whole training run: `RUN/log.jsonl` (one JSON object per step, [`StepLog`]), checkpoints
//! every N steps and at the end, and resume from `RUN/latest`.

use crate::bank::Bank;
use crate::checkpoint;
use crate::config::TrainConfig;
use crate::error::{Result, TrainError};
use crate::trainer::{StepLog, Trainer};
use candle_core::Device;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The log's file name.
pub const LOG_FILE: &str = "log.jsonl";

/// Settings that do not change the numbers.
#[derive(Clone, Debug)]
pub struct RunOptions {
    /// Loader worker threads (0 = decode on the training thread).
    pub workers: usize,
    /// Batches each worker may decode ahead.
    pub prefetch: usize,
    /// Checkpoint every this many steps (and always after the last).
    pub checkpoint_every: u64,
    /// Continue from `RUN/latest` when there is one (start fresh when there is none).
    pub resume: bool,
}

/// What a run did.
#[derive(Clone, Debug)]
pub struct RunSummary {
    /// The step the run started from (0 unless resumed).
    pub started_at: u64,
    /// Steps done at the end (the run's total, counting resumed ones).
    pub steps: u64,
    /// Directory of the newest checkpoint.
    pub checkpoint: PathBuf,
    /// The log of the last step this run took (`None` if it took none).
    pub last: Option<StepLog>,
}

/// Trains `cfg` on the bank at `bank_dir`, writing into `run`; `on_step` sees every step's log.
pub fn train(
    bank_dir: &Path,
    run: &Path,
    cfg: TrainConfig,
    device: Device,
    opts: &RunOptions,
    on_step: &mut dyn FnMut(&StepLog),
) -> Result<RunSummary> {
    cfg.validate()?;
    let bank = Arc::new(Bank::open(bank_dir)?);
    let has_checkpoint = run.join(checkpoint::LATEST_FILE).is_file();
    if has_checkpoint && !opts.resume {
        return Err(TrainError::Config(format!(
            "{} already holds a run; pass --resume to continue it or choose another --out",
            run.display()
        )));
    }
    std::fs::create_dir_all(run).map_err(|e| TrainError::io("creating run directory", run, e))?;
    let mut trainer = if has_checkpoint {
        let dir = checkpoint::resolve(run)?;
        let t = checkpoint::load_trainer(bank, &dir, device)?;
        if t.cfg != cfg {
            return Err(TrainError::Config(format!(
                "--resume needs the run's settings; {} was made with {}",
                dir.display(),
                serde_json::to_string(&t.cfg).unwrap_or_default()
            )));
        }
        t
    } else {
        Trainer::new(bank, cfg, device)?
    };
    let started_at = trainer.step;
    let mut log = open_log(&run.join(LOG_FILE), started_at)?;
    let mut loader = trainer.loader(opts.workers, opts.prefetch);
    let every = opts.checkpoint_every.max(1);
    let mut last = None;
    let mut ckpt = None;
    while trainer.step < trainer.cfg.steps {
        let hb = loader.next_batch()?;
        let entry = trainer.train_step(&hb)?;
        if !entry.loss.is_finite() {
            return Err(TrainError::NonFinite { step: entry.step });
        }
        let line = serde_json::to_string(&entry).unwrap_or_default();
        writeln!(log, "{line}").map_err(|e| TrainError::io("writing", run.join(LOG_FILE), e))?;
        on_step(&entry);
        if trainer.step.is_multiple_of(every) || trainer.step == trainer.cfg.steps {
            log.flush()
                .map_err(|e| TrainError::io("writing", run.join(LOG_FILE), e))?;
            ckpt = Some(checkpoint::save(&trainer, run)?);
        }
        last = Some(entry);
    }
    log.flush()
        .map_err(|e| TrainError::io("writing", run.join(LOG_FILE), e))?;
    let checkpoint = match ckpt {
        Some(c) => c,
        None => checkpoint::resolve(run)?,
    };
    Ok(RunSummary {
        started_at,
        steps: trainer.step,
        checkpoint,
        last,
    })
}

/// Opens the log for appending after keeping only the lines of steps ≤ `keep_through` (a
/// resumed run rewrites what followed its checkpoint).
fn open_log(path: &Path, keep_through: u64) -> Result<std::io::BufWriter<std::fs::File>> {
    let kept: Vec<String> = match std::fs::read_to_string(path) {
        Ok(text) if keep_through > 0 => text
            .lines()
            .filter(|l| {
                serde_json::from_str::<serde_json::Value>(l)
                    .ok()
                    .and_then(|v| v.get("step").and_then(|s| s.as_u64()))
                    .is_some_and(|s| s <= keep_through)
            })
            .map(str::to_owned)
            .collect(),
        _ => Vec::new(),
    };
    let mut f = std::fs::File::create(path).map_err(|e| TrainError::io("creating", path, e))?;
    for l in kept {
        writeln!(f, "{l}").map_err(|e| TrainError::io("writing", path, e))?;
    }
    Ok(std::io::BufWriter::new(f))
}

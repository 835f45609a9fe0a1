//! Checkpoints: `RUN/step-NNNNNNNN/` holding `model.safetensors` (PyTorch layout and names),
//! `optimizer.safetensors` (AdamW moments `m.NAME`, `v.NAME`) and `checkpoint.json` (format,
//! step, the training config, the policy's shapes, the normalization statistics, the split and
//! the bank's identity); `RUN/latest` names the newest. Each checkpoint is written into a
//! temporary directory and renamed, so a killed run never leaves a half-written one.

use crate::bank::Bank;
use crate::config::TrainConfig;
use crate::data::{Normalizer, Split};
use crate::error::{Result, TrainError};
use crate::model::{Params, PolicyConfig};
use crate::optim::AdamW;
use crate::trainer::Trainer;
use candle_core::Device;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use viewbank::config::BankConfig;

/// Format tag of `checkpoint.json`.
pub const FORMAT: &str = "viewbank-train/1";
/// File of the model weights in a checkpoint directory.
pub const MODEL_FILE: &str = "model.safetensors";
/// File of the AdamW moments in a checkpoint directory.
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";
/// The EMA of the weights (runs with `--ema`), the weights `eval` uses by default.
pub const EMA_FILE: &str = "ema.safetensors";
/// File of the [`CheckpointMeta`] in a checkpoint directory.
pub const META_FILE: &str = "checkpoint.json";
/// File in the run directory naming the newest checkpoint directory.
pub const LATEST_FILE: &str = "latest";

/// Which bank a run trained on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BankInfo {
    /// The bank's config.
    pub config: BankConfig,
    /// Frames in the bank.
    pub frames: usize,
}

impl BankInfo {
    /// The identity of `bank`.
    pub fn of(bank: &Bank) -> BankInfo {
        BankInfo {
            config: bank.index.config.clone(),
            frames: bank.len(),
        }
    }
}

/// `checkpoint.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    /// The format tag, [`FORMAT`].
    pub format: String,
    /// Optimizer steps done.
    pub step: u64,
    /// The run's training settings.
    pub train: TrainConfig,
    /// The policy's shapes.
    pub policy: PolicyConfig,
    /// Normalization statistics fit on the training frames.
    pub normalizer: Normalizer,
    /// Which frames trained and which are held out.
    pub split: Split,
    /// The bank the run trained on.
    pub bank: BankInfo,
}

/// Directory name of the checkpoint after `step` steps.
pub fn dir_name(step: u64) -> String {
    format!("step-{step:08}")
}

/// Writes the trainer's checkpoint into `run` and points `run/latest` at it.
pub fn save(trainer: &Trainer, run: &Path) -> Result<PathBuf> {
    let name = dir_name(trainer.step);
    let tmp = run.join(format!(".{name}.tmp-{}", std::process::id()));
    let fin = run.join(&name);
    let io = |op, p: &Path| {
        let p = p.to_path_buf();
        move |e| TrainError::io(op, p, e)
    };
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io("removing", &tmp))?;
    }
    std::fs::create_dir_all(&tmp).map_err(io("creating checkpoint", &tmp))?;
    trainer.params.save(&tmp.join(MODEL_FILE))?;
    if let Some(ema) = &trainer.ema {
        ema.save(&tmp.join(EMA_FILE))?;
    }
    trainer.opt.save(&tmp.join(OPTIMIZER_FILE))?;
    let meta = CheckpointMeta {
        format: FORMAT.into(),
        step: trainer.step,
        train: trainer.cfg.clone(),
        policy: trainer.policy.clone(),
        normalizer: trainer.norm.clone(),
        split: trainer.split.clone(),
        bank: BankInfo::of(&trainer.maker.bank),
    };
    let json =
        serde_json::to_string_pretty(&meta).map_err(|e| TrainError::Config(e.to_string()))? + "\n";
    std::fs::write(tmp.join(META_FILE), json).map_err(io("writing", &tmp.join(META_FILE)))?;
    if fin.exists() {
        std::fs::remove_dir_all(&fin).map_err(io("replacing checkpoint", &fin))?;
    }
    std::fs::rename(&tmp, &fin).map_err(io("renaming checkpoint", &fin))?;
    let latest_tmp = run.join(format!(".{LATEST_FILE}.tmp-{}", std::process::id()));
    std::fs::write(&latest_tmp, format!("{name}\n")).map_err(io("writing", &latest_tmp))?;
    std::fs::rename(&latest_tmp, run.join(LATEST_FILE))
        .map_err(io("writing", &run.join(LATEST_FILE)))?;
    Ok(fin)
}

/// A checkpoint directory from `path`: the checkpoint itself, or a run directory (its latest).
pub fn resolve(path: &Path) -> Result<PathBuf> {
    if path.join(META_FILE).is_file() {
        return Ok(path.to_path_buf());
    }
    let latest = path.join(LATEST_FILE);
    match std::fs::read_to_string(&latest) {
        Ok(name) => Ok(path.join(name.trim())),
        Err(_) => Err(TrainError::Checkpoint {
            msg: format!(
                "neither a checkpoint (no {META_FILE}) nor a run directory (no {LATEST_FILE})"
            ),
            path: path.into(),
        }),
    }
}

/// Reads `checkpoint.json` of checkpoint `dir`.
pub fn read_meta(dir: &Path) -> Result<CheckpointMeta> {
    let path = dir.join(META_FILE);
    let text = std::fs::read_to_string(&path)
        .map_err(|e| TrainError::io("reading checkpoint", &path, e))?;
    let meta: CheckpointMeta = serde_json::from_str(&text).map_err(|e| TrainError::Checkpoint {
        msg: format!("bad {META_FILE} ({e})"),
        path: path.clone(),
    })?;
    if meta.format != FORMAT {
        return Err(TrainError::Checkpoint {
            msg: format!("format is `{}`, this tool reads `{FORMAT}`", meta.format),
            path,
        });
    }
    Ok(meta)
}

/// The metadata and weights of checkpoint `dir`.
pub fn load_policy(dir: &Path, device: &Device) -> Result<(CheckpointMeta, Params)> {
    let meta = read_meta(dir)?;
    let params = Params::load(&dir.join(MODEL_FILE), &meta.policy, device)?;
    Ok((meta, params))
}

/// Which weights of a checkpoint to evaluate.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Weights {
    /// The EMA when the run kept one (`--ema`), else the raw weights.
    Default,
    /// The optimizer's own weights.
    Raw,
}

/// The metadata and the weights `which` of checkpoint `dir`, and whether they are the EMA.
pub fn load_eval_policy(
    dir: &Path,
    device: &Device,
    which: Weights,
) -> Result<(CheckpointMeta, Params, bool)> {
    let meta = read_meta(dir)?;
    let use_ema = which == Weights::Default && meta.train.ema.enabled;
    let file = if use_ema { EMA_FILE } else { MODEL_FILE };
    let params = Params::load(&dir.join(file), &meta.policy, device)?;
    Ok((meta, params, use_ema))
}

/// A trainer restored from checkpoint `dir` on `bank`, which must be the bank it trained on.
pub fn load_trainer(bank: Arc<Bank>, dir: &Path, device: Device) -> Result<Trainer> {
    let (meta, params) = load_policy(dir, &device)?;
    if meta.bank != BankInfo::of(&bank) {
        return Err(TrainError::Checkpoint {
            msg: format!(
                "was trained on another bank than {} (config or frame count differ)",
                bank.root.display()
            ),
            path: dir.into(),
        });
    }
    let opt = AdamW::load(
        &dir.join(OPTIMIZER_FILE),
        meta.train.adamw,
        meta.step,
        &params,
        &device,
    )?;
    let ema = match meta.train.ema.enabled {
        true => Some(Params::load(&dir.join(EMA_FILE), &meta.policy, &device)?),
        false => None,
    };
    Trainer::assemble(
        bank,
        meta.train,
        meta.policy,
        (params, ema),
        opt,
        meta.normalizer,
        meta.split,
        device,
        meta.step,
    )
}

//! `viewbank export`: a bank back into the formats users train from (docs/EXPORT.md): a
//! LeRobot v3.0 dataset ([`lerobot`]) or an RLDS dataset as TFDS writes it ([`rlds`]). Both
//! hold the original episodes and, per view slot k, one augmented copy of every episode whose
//! camera frames are view k, with the robot-frame actions, state and tasks copied and each
//! camera's extrinsics and intrinsics as extra `viewbank` features.
//!
//! Nothing half-written: the dataset is built in a temporary directory next to `--out` and
//! renamed to it when complete; any error removes it.

pub mod ffmpeg;
pub mod lerobot;
pub mod plan;
pub mod rlds;
pub mod rows;
pub mod stats;
pub mod table;

use crate::error::{Error, Result};
use crate::progress::Progress;
pub use ffmpeg::VideoCodec;
use std::path::PathBuf;

/// The format an export writes (`--to`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ExportFormat {
    /// A LeRobot v3.0 dataset (lerobot ≥ 0.4).
    Lerobot,
    /// An RLDS dataset: TFDS TFRecord shards, features.json, dataset_info.json.
    Rlds,
}

/// What to export, and how.
#[derive(Clone, Debug)]
pub struct ExportOptions {
    /// The bank directory.
    pub bank: PathBuf,
    /// The dataset directory to create (absent or empty).
    pub out: PathBuf,
    /// The target format.
    pub format: ExportFormat,
    /// View slots to export (the first N); `None` = all of the bank's.
    pub views: Option<u32>,
    /// The dataset's repo id (recorded in the summary; lerobot takes it when loading).
    pub repo_id: String,
    /// Frames per second (required for directory-format banks; LeRobot banks have theirs).
    pub fps: Option<u32>,
    /// Video codec.
    pub vcodec: VideoCodec,
    /// Cameras to export (feature keys); empty = every camera of the bank.
    pub cameras: Vec<String>,
    /// Leave out episodes the bank does not hold whole instead of refusing.
    pub drop_incomplete: bool,
    /// Add each camera's validity mask as a video feature `viewbank.<camera>.mask`.
    pub masks: bool,
    /// The RLDS dataset's name (`--name`; its shard files are `NAME-train.tfrecord-…`).
    pub rlds_name: String,
    /// The size at which an RLDS shard file rolls over, in MiB (fractions allowed).
    pub shard_mb: f64,
}

/// An episode left out of the export.
#[derive(Clone, Debug, serde::Serialize)]
pub struct DroppedEpisode {
    /// Its name.
    pub episode: String,
    /// Why.
    pub reason: String,
}

/// The machine-readable summary of an export (`--json`).
#[derive(Clone, Debug, serde::Serialize)]
pub struct ExportSummary {
    /// The dataset written.
    pub out: PathBuf,
    /// `lerobot` or `rlds`.
    pub format: ExportFormat,
    /// `v3.0` (LeRobot).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub codebase_version: Option<&'static str>,
    /// The repo id to load it with (LeRobot).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub repo_id: Option<String>,
    /// The dataset's name (RLDS: `tfds.builder_from_directory(OUT)` finds it).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// Frames per second (LeRobot).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fps: Option<u32>,
    /// Exported camera keys.
    pub cameras: Vec<String>,
    /// View slots exported (augmented copies of each episode).
    pub views: usize,
    /// Episodes of the bank exported (the original copy).
    pub source_episodes: usize,
    /// Episodes in the dataset (originals and copies).
    pub episodes: usize,
    /// Frames (rows) in the dataset.
    pub frames: usize,
    /// The ffmpeg encoder used (LeRobot).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub encoder: Option<&'static str>,
    /// Files written (LeRobot).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub files: Option<lerobot::WrittenFiles>,
    /// Shards written (RLDS).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub shards: Option<rlds::RldsFiles>,
    /// Episodes left out (`--drop-incomplete`).
    pub dropped_episodes: Vec<DroppedEpisode>,
}

/// Checks `--name`: a TFDS dataset name (`[a-z][a-z0-9_]*`).
fn check_rlds_name(name: &str) -> Result<()> {
    let ok = name.chars().next().is_some_and(|c| c.is_ascii_lowercase())
        && name
            .chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_');
    if ok {
        Ok(())
    } else {
        Err(Error::Config(format!(
            "--name {name:?}: an RLDS dataset name is lowercase letters, digits and _, starting with a letter (TFDS's rule)"
        )))
    }
}

/// What a writer wrote.
enum Written {
    LeRobot(lerobot::WrittenFiles, &'static str),
    Rlds(rlds::RldsFiles),
}

/// Runs an export (see the module doc).
pub fn export(opts: &ExportOptions, progress: &dyn Progress) -> Result<ExportSummary> {
    crate::fsio::check_new_dir(&opts.out)?;
    if opts.format == ExportFormat::Rlds {
        check_rlds_name(&opts.rlds_name)?;
        if !(opts.shard_mb > 0.0 && opts.shard_mb.is_finite()) {
            return Err(Error::Config(format!(
                "--shard-mb {}: expected a positive size in MiB",
                opts.shard_mb
            )));
        }
    }
    let index = crate::bank::read_index(&opts.bank)?;
    let encoder = match opts.format {
        ExportFormat::Lerobot => Some(ffmpeg::pick_encoder(opts.vcodec)?),
        ExportFormat::Rlds => None,
    };
    let plan = plan::plan(opts, &index)?;
    let tmp = crate::fsio::temp_dir_next_to(&opts.out, "export");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| Error::io("removing", &tmp, e))?;
    }
    std::fs::create_dir_all(&tmp).map_err(|e| Error::io("creating", &tmp, e))?;
    progress.start((plan.rows() * (plan.views + 1)) as u64);
    let written = match encoder {
        Some(enc) => {
            lerobot::LeRobotWriter::new(&tmp, &opts.bank, &plan, enc, opts.masks, progress)
                .write()
                .map(|f| Written::LeRobot(f, enc))
        }
        None => rlds::RldsWriter::new(
            &tmp,
            &opts.bank,
            &plan,
            &opts.rlds_name,
            opts.masks,
            (opts.shard_mb * 1048576.0).ceil() as u64,
            progress,
        )
        .write()
        .map(Written::Rlds),
    };
    let finished = written.and_then(|files| {
        if opts.out.is_dir() {
            std::fs::remove_dir(&opts.out).map_err(|e| Error::io("replacing", &opts.out, e))?;
        }
        std::fs::rename(&tmp, &opts.out).map_err(|e| Error::io("renaming into", &opts.out, e))?;
        Ok(files)
    });
    progress.finish();
    let files = match finished {
        Ok(f) => f,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(e);
        }
    };
    let rows = plan.rows();
    let lerobot = opts.format == ExportFormat::Lerobot;
    let (lerobot_files, encoder, shards) = match files {
        Written::LeRobot(f, enc) => (Some(f), Some(enc), None),
        Written::Rlds(f) => (None, None, Some(f)),
    };
    Ok(ExportSummary {
        out: opts.out.clone(),
        format: opts.format,
        codebase_version: lerobot.then_some("v3.0"),
        repo_id: lerobot.then(|| opts.repo_id.clone()),
        name: (!lerobot).then(|| opts.rlds_name.clone()),
        fps: lerobot.then_some(plan.fps),
        cameras: plan
            .cameras
            .iter()
            .map(|(_, c)| {
                if lerobot {
                    plan.lerobot_key(c)
                } else {
                    format!("steps/observation/{}", plan.rlds_key(c))
                }
            })
            .collect(),
        views: plan.views,
        source_episodes: plan.episodes.len(),
        episodes: plan.episodes.len() * (plan.views + 1),
        frames: rows * (plan.views + 1),
        encoder,
        files: lerobot_files,
        shards,
        dropped_episodes: plan
            .dropped
            .iter()
            .map(|e| DroppedEpisode {
                episode: e.name.clone(),
                reason: e.incomplete.clone().unwrap_or_default(),
            })
            .collect(),
    })
}

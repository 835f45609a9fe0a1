//! `viewbank export`.

use super::{EXIT_OK, print_json};
use anyhow::Context;
use clap::Args;
use std::path::PathBuf;
use viewbank::export::{ExportFormat, ExportOptions, VideoCodec, export};

/// Write a bank back out as a dataset users train from, holding the original episodes and, for
/// each view slot k, one augmented copy of every episode in which the camera's frames are
/// view k (episode k · E + e). State, action (the first step of each frame's chunk) and tasks
/// are copied; the robot-frame actions are unchanged.
///
/// `--to lerobot`: a LeRobot v3.0 dataset, videos encoded by the ffmpeg CLI, with extra
/// columns outside `observation.*`, which no policy takes as input: `viewbank.view`
/// (0 = original), `viewbank.source_episode_index`, `viewbank.<camera>.cam_from_robot` (4×4,
/// the view's extrinsics) and `viewbank.<camera>.intrinsics` (3×3).
///
/// `--to rlds`: an RLDS dataset as TFDS writes it (TFRecord shards of one tf.train.Example
/// per episode, features.json, dataset_info.json; PNG images, so frames are exact), which
/// `tfds.builder_from_directory(OUT).as_dataset(split="train")` loads: per step
/// `observation/<camera>`, `observation/state`, `action`, `language_instruction`,
/// `is_first`/`is_last`/`is_terminal`, `reward`/`discount`, `viewbank/view` and
/// `viewbank/<camera>/cam_from_robot` / `intrinsics`; per episode `file_path` and
/// `viewbank/{view,source_episode,source_episode_index}`.
///
/// The dataset is built in a temporary directory and renamed to --out when complete
/// (docs/EXPORT.md).
///
/// Example: viewbank export bank --to lerobot --out exported --repo-id local/tabletop-aug
#[derive(Args, Debug)]
pub struct ExportArgs {
    /// Bank directory (with index.json).
    pub bank: PathBuf,
    /// The format to write.
    #[arg(long, value_enum, default_value = "lerobot")]
    pub to: ExportFormat,
    /// The dataset directory to create; it must not exist or be empty.
    #[arg(long)]
    pub out: PathBuf,
    /// View slots to export: `all`, or N (the first N; 0 = the originals only).
    #[arg(long, default_value = "all", value_parser = parse_views)]
    pub views: ViewCount,
    /// The dataset's repo id (load it with LeRobotDataset(repo_id, root=OUT)).
    #[arg(long, value_name = "NAME", default_value = "local/viewbank-export")]
    pub repo_id: String,
    /// Frames per second (LeRobot): required for a bank made from viewbank's directory format
    /// or an RLDS dataset (LeRobot banks record theirs; a different value is an error).
    #[arg(long)]
    pub fps: Option<u32>,
    /// Video codec: AV1 (libsvtav1 or libaom-av1, as lerobot writes) or H.264 (libx264).
    #[arg(long, value_enum, default_value = "av1")]
    pub vcodec: VideoCodec,
    /// A camera to export (repeatable; default every camera of the bank). A directory-format
    /// bank's one camera is `observation.image`.
    #[arg(long = "camera", value_name = "KEY")]
    pub cameras: Vec<String>,
    /// Leave out episodes the bank does not hold whole (a frame failed at generation, or
    /// frames not selected) instead of refusing; the summary lists them.
    #[arg(long)]
    pub drop_incomplete: bool,
    /// Add each camera's validity mask (white = a point reached the pixel; all white for the
    /// originals) as its own video feature `viewbank.<camera>.mask`. lerobot classifies every
    /// video feature as a camera, so a policy trained with lerobot-train would take the masks
    /// as inputs: leave this off for lerobot-train, use it for your own loaders.
    #[arg(long)]
    pub masks: bool,
    /// The RLDS dataset's name: lowercase letters, digits and _ (the shard files are
    /// NAME-train.tfrecord-XXXXX-of-YYYYY).
    #[arg(long, default_value = "viewbank_export")]
    pub name: String,
    /// RLDS: start a new shard file once one holds this many MiB (fractions allowed).
    #[arg(long, value_name = "MIB", default_value_t = viewbank::export::rlds::DEFAULT_SHARD_MB)]
    pub shard_mb: f64,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// No progress and no summary line.
    #[arg(long, short)]
    pub quiet: bool,
}

/// `--views`: all, or a count.
#[derive(Clone, Copy, Debug)]
pub struct ViewCount(Option<u32>);

fn parse_views(s: &str) -> Result<ViewCount, String> {
    if s == "all" {
        return Ok(ViewCount(None));
    }
    s.parse::<u32>()
        .map(|n| ViewCount(Some(n)))
        .map_err(|_| format!("expected `all` or a number of view slots, found `{s}`"))
}

impl ExportArgs {
    /// Runs the subcommand.
    pub fn run(self) -> anyhow::Result<u8> {
        let opts = ExportOptions {
            bank: self.bank.clone(),
            out: self.out.clone(),
            format: self.to,
            views: self.views.0,
            repo_id: self.repo_id.clone(),
            fps: self.fps,
            vcodec: self.vcodec,
            cameras: self.cameras.clone(),
            drop_incomplete: self.drop_incomplete,
            masks: self.masks,
            rlds_name: self.name.clone(),
            shard_mb: self.shard_mb,
        };
        let progress = super::progress::reporter(self.quiet || self.json);
        let summary = export(&opts, progress.as_ref())
            .with_context(|| format!("exporting {}", self.bank.display()))?;
        if self.json {
            print_json(&summary)?;
        } else if !self.quiet {
            let what = match (&summary.encoder, &summary.shards) {
                (Some(enc), _) => format!("LeRobot v3.0, {enc}"),
                (None, Some(s)) => format!("RLDS, {} shard(s)", s.shards),
                (None, None) => String::new(),
            };
            eprintln!(
                "viewbank: wrote {} ({what}: {} episodes = {} original × (1 + {} views), {} frames; dropped {})",
                summary.out.display(),
                summary.episodes,
                summary.source_episodes,
                summary.views,
                summary.frames,
                summary.dropped_episodes.len()
            );
        }
        Ok(EXIT_OK)
    }
}

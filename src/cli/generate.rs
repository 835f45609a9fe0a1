//! `viewbank generate`.

use super::model_args::{GeometryKind, ModelArgs};
use super::{EXIT_FRAMES_FAILED, EXIT_OK, print_json};
use anyhow::Context;
use clap::Args;
use std::path::PathBuf;
use viewbank::geometry::{DepthFiles, GeometrySource, SensorDepth};
use viewbank::mesh::MeshParams;
use viewbank::perturb::{PerturbPer, PerturbationBounds};
use viewbank::pipeline::{self, GenerateOptions, GeometryRequest, Partition, generate};
use viewbank::render::Renderer;

/// `--fill-holes`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum FillHolesArg {
    /// Push-pull interpolation from the seen pixels.
    PushPull,
}

/// `--render`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum RenderKind {
    /// The mesh renderer (default).
    Mesh,
    /// The point splat.
    Points,
}

/// Build a view bank from a dataset directory.
///
/// For every frame: unproject its metric depth with the calibrated K, sample camera
/// perturbations cam_k_from_cam (‖t‖ ≤ --max-translation metres, rotation angle ≤
/// --max-rotation degrees, uniform over that set), z-buffer-splat the points into each
/// perturbed camera (nearest point wins; empty pixels black and invalid), keep views whose
/// coverage reaches --min-coverage, and write sharded safetensors with
/// cam_k_from_robot = cam_k_from_cam · cam_from_robot.
///
/// Running the same command again resumes: complete shards are kept.
///
/// Geometry comes from each frame's depth file, or from a MoGe-2 ONNX model (--model) run on
/// the image with the calibrated K.
///
/// Example: viewbank generate fixtures/tabletop --out bank --views 10 --resize 64x48
///
/// A LeRobot dataset (v2.1 or v3.0) is read directly: parquet in Rust, video through the
/// ffmpeg tool; give its calibration (--calibration, or --intrinsics-column with
/// --pose-column) and --model, or its sensor depth with --depth-key (lerobot 0.6 depth
/// features). Example: viewbank generate fixtures/lerobot/v30 --out bank --calibration
/// fixtures/lerobot/cameras.json --model fixtures/models/plane.onnx
///
/// An RLDS dataset (a TFDS directory: dataset_info.json, features.json, TFRecord shards) is
/// read without TensorFlow; give its cameras' calibration the same ways and --model.
/// Example: viewbank generate fixtures/rlds/tabletop_sim/1.0.0 --out bank --calibration
/// fixtures/rlds/cameras.json --model fixtures/models/plane.onnx
///
/// Exit codes: 0 success, 1 error, 2 usage error, 3 finished but some frames failed.
#[derive(Args, Debug)]
pub struct GenerateArgs {
    /// Dataset directory: viewbank's format (cameras.json and frames.jsonl), a LeRobot
    /// dataset (meta/info.json, v2.1 or v3.0; see the LeRobot flags below) or an RLDS
    /// dataset's version directory (dataset_info.json and features.json; see RLDS below).
    pub dataset: PathBuf,
    /// Output bank directory (created if needed).
    #[arg(long)]
    pub out: PathBuf,
    /// Views to keep per frame.
    #[arg(long, default_value_t = pipeline::DEFAULT_VIEWS)]
    pub views: u32,
    /// Minimum coverage (valid pixels / all pixels, in [0, 1]) for a view to be kept.
    #[arg(long, default_value_t = pipeline::DEFAULT_MIN_COVERAGE, allow_negative_numbers = true)]
    pub min_coverage: f64,
    /// Candidate draws per frame before it fails with reason "coverage" (with --perturb-per
    /// episode: per view slot of an episode, before its best is kept).
    #[arg(long, default_value_t = pipeline::DEFAULT_MAX_ATTEMPTS)]
    pub max_attempts: u32,
    /// What one sampled camera perturbation is shared by: `frame` (each frame draws its own
    /// views) or `episode` (view slot k of every frame of an episode uses one ΔT, a camera
    /// moved for the whole recording: the first draw that reaches --min-coverage on every
    /// frame of the episode, else the episode's best; every frame needs an episode).
    #[arg(long, value_enum, default_value_t = PerturbPer::Frame)]
    pub perturb_per: PerturbPer,
    /// Maximum camera translation, metres (the norm of cam_k_from_cam's t).
    #[arg(long, default_value_t = pipeline::DEFAULT_MAX_TRANSLATION_M, allow_negative_numbers = true)]
    pub max_translation: f64,
    /// Minimum camera translation, metres.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub min_translation: f64,
    /// Maximum camera rotation angle, degrees.
    #[arg(long, default_value_t = pipeline::DEFAULT_MAX_ROTATION_DEG, allow_negative_numbers = true)]
    pub max_rotation: f64,
    /// Minimum camera rotation angle, degrees.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub min_rotation: f64,
    /// Global seed; each frame's randomness comes from (seed, frame id) only.
    #[arg(long, default_value_t = pipeline::DEFAULT_SEED)]
    pub seed: u64,
    /// Frames per shard: shard s covers manifest frames [s·F, (s+1)·F).
    #[arg(long, default_value_t = pipeline::DEFAULT_FRAMES_PER_SHARD)]
    pub frames_per_shard: u32,
    /// Render views (and store the source image) at WxH pixels, e.g. 128x128; K is scaled.
    #[arg(long, value_name = "WxH", value_parser = super::values::parse_resize)]
    pub resize: Option<(u32, u32)>,
    /// Make only the I-th of N contiguous shard ranges ("I/N"); "slurm" reads I from
    /// SLURM_ARRAY_TASK_ID (minus SLURM_ARRAY_TASK_MIN) and N from SLURM_ARRAY_TASK_COUNT;
    /// "slurm/N" takes I = SLURM_ARRAY_TASK_ID as is (safe when one task is resubmitted alone).
    #[arg(long, value_name = "I/N|slurm|slurm/N", allow_hyphen_values = true)]
    pub partition: Option<String>,
    /// Worker threads for rendering (0 = one per core, less one for the writer thread when the
    /// bank keeps at least half the frames' pixels; inside a Slurm job the cores are
    /// SLURM_CPUS_PER_TASK). Output does not depend on it.
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// How views are drawn: `mesh` (triangles over the source pixels, cut at depth
    /// discontinuities; no cracks when the view magnifies the surface, area-averaged colour
    /// when it shrinks it) or `points` (one z-buffered point per source pixel, the renderer of
    /// banks made before the mesh).
    #[arg(long, value_enum, default_value_t = RenderKind::Mesh)]
    pub render: RenderKind,
    /// Mesh: a triangle is cut when its source depths differ by more than this fraction of the
    /// nearest (τ; see also --mesh-footprint-k, the larger applies).
    #[arg(long, value_name = "FRACTION", default_value_t = viewbank::mesh::DEFAULT_DEPTH_RTOL)]
    pub mesh_depth_rtol: f32,
    /// Mesh: the same cut in source pixel footprints: depths may differ by k·z/f (f the source
    /// focal length in pixels).
    #[arg(long, value_name = "K", default_value_t = viewbank::mesh::DEFAULT_FOOTPRINT_K)]
    pub mesh_footprint_k: f32,
    /// Fill the pixels no surface reached (disocclusions, unseen borders) instead of leaving
    /// them black: `push-pull` interpolates them from the seen pixels around them (a smooth
    /// pyramid blend; seen pixels keep their colour). The masks still mark them 0, so they say
    /// which pixels were filled (docs/FORMAT.md, "Filled holes").
    #[arg(long, value_name = "METHOD")]
    pub fill_holes: Option<FillHolesArg>,
    /// Replace the bank in --out (of this or another config). The new bank is built beside
    /// the old one (BANK/.viewbank-overwrite) and swapped in only when complete, so a failed
    /// run keeps the old bank.
    #[arg(long)]
    pub overwrite: bool,
    /// Abort on the first failed frame (exit 1) instead of recording it and going on.
    #[arg(long)]
    pub fail_fast: bool,
    /// Treat unknown keys in cameras.json and frames.jsonl as errors.
    #[arg(long)]
    pub strict_manifest: bool,
    /// Geometry source: `depth` (the frames' depth files) or `moge` (needs --model). Default:
    /// moge when --model is given, else depth.
    #[arg(long, value_enum)]
    pub geometry: Option<GeometryKind>,
    #[command(flatten)]
    pub model: ModelArgs,
    #[command(flatten)]
    pub lerobot: super::lerobot_args::LeRobotArgs,
    #[command(flatten)]
    pub rlds: super::rlds_args::RldsArgs,
    /// No progress output and no summary line.
    #[arg(long, short)]
    pub quiet: bool,
    /// Print the run summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

impl GenerateArgs {
    /// The renderer the flags select; mesh parameters with `--render points` are refused.
    fn renderer(&self) -> anyhow::Result<Renderer> {
        let mesh = MeshParams {
            depth_rtol: self.mesh_depth_rtol,
            footprint_k: self.mesh_footprint_k,
        };
        match self.render {
            RenderKind::Mesh => Ok(Renderer::Mesh(mesh)),
            RenderKind::Points if mesh != MeshParams::default() => Err(viewbank::Error::Config(
                "--mesh-depth-rtol and --mesh-footprint-k apply to --render mesh, not points"
                    .into(),
            )
            .into()),
            RenderKind::Points => Ok(Renderer::Points),
        }
    }

    /// Runs the subcommand.
    pub fn run(self) -> anyhow::Result<u8> {
        let partition = match self.partition.as_deref() {
            None => Partition::ALL,
            Some(p) => p.parse().map_err(viewbank::Error::Config)?,
        };
        let opts = GenerateOptions {
            bounds: PerturbationBounds {
                min_translation_m: self.min_translation,
                max_translation_m: self.max_translation,
                min_rotation_deg: self.min_rotation,
                max_rotation_deg: self.max_rotation,
            },
            views: self.views,
            min_coverage: self.min_coverage,
            max_attempts: self.max_attempts,
            perturb_per: self.perturb_per,
            seed: self.seed,
            frames_per_shard: self.frames_per_shard,
            resize: self.resize,
            partition,
            threads: self.threads,
            overwrite: self.overwrite,
            fail_fast: self.fail_fast,
            strict_manifest: self.strict_manifest,
            lerobot: self.lerobot.options(),
            rlds: self.rlds.options(),
            render: self.renderer()?,
            fill_holes: self
                .fill_holes
                .map(|FillHolesArg::PushPull| viewbank::fill::FillHoles::PushPull),
            geometry: Some(GeometryRequest {
                kind: self.geometry,
                model: self.model.model.is_some(),
                model_flags: self.model.model_only_flags(),
            }),
            ..GenerateOptions::new(&self.dataset, &self.out)
        }
        .checked()?;
        let kind = opts.geometry_kind().unwrap_or(GeometryKind::Depth);
        let moge;
        let sensor = SensorDepth::default();
        let geometry: &dyn GeometrySource = match kind {
            GeometryKind::Depth if !opts.lerobot.depth_keys.is_empty() => &sensor,
            GeometryKind::Depth => &DepthFiles,
            GeometryKind::Moge => {
                moge = self
                    .model
                    .load(self.model.model.clone().unwrap_or_default())?;
                &moge
            }
        };
        let progress = super::progress::reporter(self.quiet);
        let summary = generate(&opts, geometry, progress.as_ref())
            .with_context(|| format!("generating a bank from {}", self.dataset.display()))?;
        if !self.quiet {
            eprintln!(
                "viewbank: {} frames written ({} views), {} failed, {} shards written, {} kept, {:.1} MB in {:.2} s ({:.0} views/s){}",
                summary.frames_written,
                summary.views_written,
                summary.frames_failed,
                summary.shards_written,
                summary.shards_kept,
                summary.bytes_written as f64 / 1e6,
                summary.elapsed_s,
                summary.views_per_s,
                if summary.index_written {
                    ""
                } else {
                    "; run `viewbank index` once all partitions are done"
                }
            );
        }
        if self.json {
            print_json(&summary)?;
        }
        Ok(if summary.failed.is_empty() {
            EXIT_OK
        } else {
            EXIT_FRAMES_FAILED
        })
    }
}

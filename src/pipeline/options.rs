//! The settings of a `generate` run, their defaults (one place: clap's `default_value_t` uses
//! these constants too), and their one validation into [`CheckedOptions`].

use super::partition::Partition;
use crate::error::{Error, Result};
use crate::geometry::GeometryKind;
use crate::input::{
    InputFormat, InputOptions, dir::LoadOptions, lerobot::LeRobotOptions, rlds::RldsOptions,
};
use crate::perturb::{PerturbPer, PerturbationBounds};
use crate::render::Renderer;
use std::path::PathBuf;

/// Default views kept per frame (the paper's K = 10).
pub const DEFAULT_VIEWS: u32 = 10;
/// Default minimum coverage of a kept view (valid pixels / all pixels).
pub const DEFAULT_MIN_COVERAGE: f64 = 0.6;
/// Default candidate draws per frame before it fails with reason `coverage`.
pub const DEFAULT_MAX_ATTEMPTS: u32 = 100;
/// Default global seed.
pub const DEFAULT_SEED: u64 = 0;
/// Default frames per shard.
pub const DEFAULT_FRAMES_PER_SHARD: u32 = 16;
pub use crate::perturb::{DEFAULT_MAX_ROTATION_DEG, DEFAULT_MAX_TRANSLATION_M};
/// Most `--threads` a run may ask for (far beyond any machine's cores; a typo such as 100000
/// would otherwise spend seconds spawning threads).
pub const MAX_THREADS: usize = 1024;
/// Largest `--resize` side, pixels.
pub const MAX_RESIZE_SIDE: u32 = 16384;

/// Settings of a `generate` run, as given. [`GenerateOptions::checked`] validates them once.
#[derive(Clone, Debug)]
pub struct GenerateOptions {
    /// Dataset directory: viewbank's format (`cameras.json` and `frames.jsonl`) or a LeRobot
    /// dataset (`meta/info.json`).
    pub dataset: PathBuf,
    /// Bank directory to write (created if needed).
    pub out: PathBuf,
    /// Bounds of the sampled perturbations `cam_k_from_cam` (metres, degrees).
    pub bounds: PerturbationBounds,
    /// Views kept per frame (K).
    pub views: u32,
    /// Minimum coverage (fraction of pixels in [0, 1]) of a kept view.
    pub min_coverage: f64,
    /// Candidate draws per frame before the frame fails with reason `coverage`.
    pub max_attempts: u32,
    /// Global seed; a frame's randomness is seeded from (seed, frame id) only (with
    /// `--perturb-per episode`, a slot's from (seed, episode id, slot)).
    pub seed: u64,
    /// What one sampled ΔT is shared by: each frame (default) or every frame of an episode.
    pub perturb_per: PerturbPer,
    /// Frames per shard F: shard s covers manifest frames `[s·F, (s+1)·F)`.
    pub frames_per_shard: u32,
    /// `(W, H)` in pixels to render at (K is scaled); `None` = the frames' own size.
    pub resize: Option<(u32, u32)>,
    /// Which shards this process makes.
    pub partition: Partition,
    /// Worker threads for rendering; 0 = chosen from the cores (see
    /// [`super::plan::worker_threads`]).
    pub threads: usize,
    /// Replace a bank of another config in `out` instead of refusing it.
    pub overwrite: bool,
    /// Abort on the first failed frame instead of recording it.
    pub fail_fast: bool,
    /// Unknown keys in `cameras.json` / `frames.jsonl` are errors.
    pub strict_manifest: bool,
    /// How to read a LeRobot dataset (cameras, calibration, frames, chunk).
    pub lerobot: LeRobotOptions,
    /// How to read an RLDS dataset beyond the camera, calibration and chunk settings it
    /// shares with LeRobot (`--action-key`, `--state-key`).
    pub rlds: RldsOptions,
    /// The renderer of the views (`--render`; the CLI's default is the mesh, this struct's
    /// [`GenerateOptions::new`] keeps the point splat for library callers).
    pub render: Renderer,
    /// `--fill-holes`: how the pixels no surface reached are filled (`None`: black).
    pub fill_holes: Option<crate::fill::FillHoles>,
    /// The geometry flags as given (the CLI's); [`GenerateOptions::checked`] settles them into
    /// [`CheckedOptions::geometry_kind`], from which the caller builds the source. `None`: the
    /// caller picks the source itself (library use).
    pub geometry: Option<GeometryRequest>,
}

/// The geometry flags as given.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GeometryRequest {
    /// `--geometry`, when given.
    pub kind: Option<GeometryKind>,
    /// Whether a model was given (`--model`).
    pub model: bool,
    /// The model-only flags that were given (`--edge-rtol`, `--model-max-side`, ...).
    pub model_flags: Vec<&'static str>,
}

impl GenerateOptions {
    /// The defaults (the CLI's) for a dataset and output directory.
    pub fn new(dataset: impl Into<PathBuf>, out: impl Into<PathBuf>) -> Self {
        GenerateOptions {
            dataset: dataset.into(),
            out: out.into(),
            bounds: PerturbationBounds::default(),
            views: DEFAULT_VIEWS,
            min_coverage: DEFAULT_MIN_COVERAGE,
            max_attempts: DEFAULT_MAX_ATTEMPTS,
            seed: DEFAULT_SEED,
            perturb_per: PerturbPer::Frame,
            frames_per_shard: DEFAULT_FRAMES_PER_SHARD,
            resize: None,
            partition: Partition::ALL,
            threads: 0,
            overwrite: false,
            fail_fast: false,
            strict_manifest: false,
            lerobot: LeRobotOptions::default(),
            rlds: RldsOptions::default(),
            geometry: None,
            render: Renderer::Points,
            fill_holes: None,
        }
    }

    /// Checks every setting (usage errors, [`Error::Config`]) and returns the checked options
    /// that [`super::generate`] takes, so validation runs exactly once.
    pub fn checked(self) -> Result<CheckedOptions> {
        self.bounds.validate().map_err(Error::Config)?;
        self.render.validate().map_err(Error::Config)?;
        if self.views == 0 {
            return Err(Error::Config("--views must be at least 1".into()));
        }
        if !(0.0..=1.0).contains(&self.min_coverage) {
            return Err(Error::Config(format!(
                "--min-coverage must be in [0, 1], got {}",
                self.min_coverage
            )));
        }
        if self.max_attempts < self.views {
            return Err(Error::Config(format!(
                "--max-attempts ({}) must be at least --views ({})",
                self.max_attempts, self.views
            )));
        }
        if self.threads > MAX_THREADS {
            return Err(Error::Config(format!(
                "--threads {} is more than {MAX_THREADS}; use 0 for one per core",
                self.threads
            )));
        }
        if self.frames_per_shard == 0 {
            return Err(Error::Config(
                "--frames-per-shard must be at least 1".into(),
            ));
        }
        if let Some((w, h)) = self.resize
            && (w == 0 || h == 0)
        {
            return Err(Error::Config(format!(
                "--resize must be WxH with W, H ≥ 1, got {w}x{h}"
            )));
        }
        let format = InputFormat::detect(&self.dataset);
        self.check_input_flags(format)?;
        let geometry_kind = self.check_geometry(format)?;
        Ok(CheckedOptions {
            opts: self,
            format,
            geometry_kind,
        })
    }

    /// The input format's own flags: only for that format, and in range.
    fn check_input_flags(&self, format: InputFormat) -> Result<()> {
        let flags = self.lerobot.given_flags();
        // RLDS shares the camera, calibration, selection and chunk flags; the rest are
        // LeRobot's own.
        let lerobot_only: Vec<&str> = flags
            .iter()
            .copied()
            .filter(|f| {
                !matches!(
                    *f,
                    "--camera"
                        | "--calibration"
                        | "--intrinsics-column"
                        | "--pose-column"
                        | "--pose-convention"
                        | "--chunk"
                        | "--episodes"
                        | "--every"
                )
            })
            .collect();
        if format == InputFormat::Rlds && !lerobot_only.is_empty() {
            return Err(Error::Config(format!(
                "{} only apply to LeRobot datasets, not to the RLDS dataset {} (docs/RLDS.md)",
                lerobot_only.join(", "),
                self.dataset.display()
            )));
        }
        let rlds_flags = self.rlds.given_flags();
        if !rlds_flags.is_empty() && format != InputFormat::Rlds {
            return Err(Error::Config(format!(
                "{} only apply to RLDS datasets (a directory with dataset_info.json and features.json); {} is not one",
                rlds_flags.join(", "),
                self.dataset.display()
            )));
        }
        if !flags.is_empty() && format == InputFormat::Directory {
            return Err(Error::Config(format!(
                "{} only apply to LeRobot datasets (a directory with meta/info.json); {} is not one",
                flags.join(", "),
                self.dataset.display()
            )));
        }
        let cams = &self.lerobot.cameras;
        if let Some((i, k)) = cams
            .iter()
            .enumerate()
            .find(|(i, k)| cams[..*i].contains(k))
        {
            return Err(Error::Config(format!(
                "--camera {k} is given more than once (as camera {} and {}); name each camera once",
                cams.iter().position(|c| c == k).unwrap_or(0) + 1,
                i + 1
            )));
        }
        if self.lerobot.every == 0 {
            return Err(Error::Config("--every must be at least 1".into()));
        }
        if self.lerobot.chunk == 0 {
            return Err(Error::Config("--chunk must be at least 1".into()));
        }
        Ok(())
    }

    /// The geometry source the flags select, refusing flags that would be ignored.
    fn check_geometry(&self, format: InputFormat) -> Result<Option<GeometryKind>> {
        let Some(g) = &self.geometry else {
            return Ok(None);
        };
        let sensor = !self.lerobot.depth_keys.is_empty();
        if sensor && (g.model || g.kind == Some(GeometryKind::Moge)) {
            return Err(Error::Config(
                "--depth-key (the dataset's sensor depth) replaces --model and --geometry moge: give one or the other".into(),
            ));
        }
        let kind = match (g.kind, g.model) {
            (Some(GeometryKind::Depth), true) => {
                return Err(Error::Config(
                    "--geometry depth conflicts with --model (which selects MoGe geometry)".into(),
                ));
            }
            (Some(GeometryKind::Moge), false) => {
                return Err(Error::Config(
                    "--geometry moge needs --model PATH.onnx".into(),
                ));
            }
            (_, true) => GeometryKind::Moge,
            (_, false) if format == InputFormat::Rlds => {
                return Err(Error::Config(format!(
                    "{} is an RLDS dataset, which has no depth: give a geometry model with --model MODEL.onnx (MoGe-2; docs/GEOMETRY.md)",
                    self.dataset.display()
                )));
            }
            (_, false) if format == InputFormat::LeRobot && !sensor => {
                return Err(Error::Config(format!(
                    "{} is a LeRobot dataset: give its sensor depth with --depth-key [CAMERA=]DEPTH_KEY (a depth feature, lerobot >= 0.6; docs/LEROBOT.md) or a geometry model with --model MODEL.onnx (MoGe-2; docs/GEOMETRY.md)",
                    self.dataset.display()
                )));
            }
            (_, false) => GeometryKind::Depth,
        };
        if kind == GeometryKind::Depth
            && let Some(flag) = g.model_flags.first()
        {
            return Err(Error::Config(format!(
                "{flag} applies to MoGe geometry (--model), not to depth files"
            )));
        }
        Ok(Some(kind))
    }
}

/// [`GenerateOptions`] that passed [`GenerateOptions::checked`], with what the check settled
/// (the input format, the geometry source); read the options through `Deref`.
#[derive(Clone, Debug)]
pub struct CheckedOptions {
    opts: GenerateOptions,
    format: InputFormat,
    geometry_kind: Option<GeometryKind>,
}

impl CheckedOptions {
    /// The dataset's format.
    pub fn format(&self) -> InputFormat {
        self.format
    }

    /// The geometry source the flags select (`None` when no flags were given).
    pub fn geometry_kind(&self) -> Option<GeometryKind> {
        self.geometry_kind
    }

    /// The settings of the input formats.
    pub fn input_options(&self) -> InputOptions {
        InputOptions {
            dir: LoadOptions {
                strict: self.opts.strict_manifest,
            },
            lerobot: self.opts.lerobot.clone(),
            // The bank keeps an RLDS dataset's step table (src/input/rlds/table.rs).
            rlds: RldsOptions {
                steps_table_dir: Some(self.opts.out.clone()),
                ..self.opts.rlds.clone()
            },
        }
    }
}

impl std::ops::Deref for CheckedOptions {
    type Target = GenerateOptions;
    fn deref(&self) -> &GenerateOptions {
        &self.opts
    }
}
#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_pass_and_each_bad_setting_is_a_usage_error() {
        let base = GenerateOptions::new("d", "o");
        assert!(base.clone().checked().is_ok());
        let bad = [
            GenerateOptions {
                views: 0,
                ..base.clone()
            },
            GenerateOptions {
                min_coverage: 1.5,
                ..base.clone()
            },
            GenerateOptions {
                max_attempts: 3,
                ..base.clone()
            },
            GenerateOptions {
                frames_per_shard: 0,
                ..base.clone()
            },
            GenerateOptions {
                resize: Some((0, 4)),
                ..base.clone()
            },
            GenerateOptions {
                threads: MAX_THREADS + 1,
                ..base.clone()
            },
        ];
        for o in bad {
            assert!(o.checked().is_err_and(|e| e.is_usage()));
        }
    }
}

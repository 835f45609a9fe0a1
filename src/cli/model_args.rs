//! MoGe-2 model flags shared by `generate` and `geometry`.

use clap::Args;
use std::path::PathBuf;
use viewbank::moge::{Device, MogeOptions, MogeSource, tokens_for_level};

pub use viewbank::geometry::GeometryKind;

/// MoGe-2 geometry options.
#[derive(Args, Debug, Clone)]
pub struct ModelArgs {
    /// MoGe-2 ONNX model (e.g. moge-2-vitl-normal's model.onnx); selects MoGe geometry.
    #[arg(long, value_name = "PATH.onnx")]
    pub model: Option<PathBuf>,
    /// ONNX Runtime shared library (default: $ORT_DYLIB_PATH, then .venv, then python3's
    /// onnxruntime package).
    #[arg(long, value_name = "PATH")]
    pub ort_lib: Option<PathBuf>,
    /// Inference device: cpu, cuda or cuda:N (CUDA needs the onnxruntime-gpu wheel; never
    /// falls back to CPU silently).
    #[arg(long, default_value = "cpu", value_parser = Device::parse)]
    pub device: Device,
    /// Tokens of MoGe's ViT (cost grows with it); overrides --resolution-level. Ignored by an
    /// export without a `num_tokens` input (its token count is fixed; `doctor --model` says).
    #[arg(long, value_name = "N")]
    pub num_tokens: Option<i64>,
    /// MoGe resolution level 0..9: tokens = 1200 + level/9 · 2400.
    #[arg(long, default_value_t = 9, value_parser = clap::value_parser!(u32).range(0..=9))]
    pub resolution_level: u32,
    /// Run the model with the long side at most N pixels (aspect kept, K scaled; never
    /// enlarged) instead of at each frame's source size, to bound memory. Its cost is set by
    /// the token count, not by the image size. Not with a fixed-shape export, which runs at its
    /// own size.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(1..=16384))]
    pub model_max_side: Option<u32>,
    /// Frames of one inference size per run (a fixed-batch export runs one at a time).
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    /// ONNX Runtime intra-op threads (0 = its default: all cores).
    #[arg(long, default_value_t = 0)]
    pub intra_threads: usize,
    /// Drop flying pixels at depth discontinuities: a pixel whose 3×3 neighbourhood max/min
    /// depth ratio exceeds 1 + R. Off by default.
    #[arg(long, value_name = "R", allow_negative_numbers = true)]
    pub edge_rtol: Option<f64>,
    /// Also print ONNX Runtime's own warnings and errors on stderr, one line each (hidden by
    /// default: a failure is reported once, as viewbank's error).
    #[arg(long)]
    pub verbose: bool,
}

impl ModelArgs {
    /// The model-only flags given (refused with depth-file geometry).
    pub fn model_only_flags(&self) -> Vec<&'static str> {
        [
            (self.edge_rtol.is_some(), "--edge-rtol"),
            (self.model_max_side.is_some(), "--model-max-side"),
            (self.num_tokens.is_some(), "--num-tokens"),
        ]
        .into_iter()
        .filter_map(|(given, flag)| given.then_some(flag))
        .collect()
    }

    /// The MoGe options when a model is selected.
    pub fn options(&self, model: PathBuf) -> MogeOptions {
        MogeOptions {
            model,
            ort_lib: self.ort_lib.clone(),
            device: self.device,
            num_tokens: self
                .num_tokens
                .unwrap_or_else(|| tokens_for_level(self.resolution_level)),
            batch: self.batch,
            intra_threads: self.intra_threads,
            max_side: self.model_max_side,
            edge_rtol: self.edge_rtol,
        }
    }

    /// Loads the model source.
    pub fn load(&self, model: PathBuf) -> anyhow::Result<MogeSource> {
        use anyhow::Context;
        viewbank::moge::show_ort_log(self.verbose);
        MogeSource::load(self.options(model.clone()))
            .with_context(|| format!("loading the MoGe-2 model {}", model.display()))
    }
}

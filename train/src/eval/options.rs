//! What `eval` is asked to do: the frames, the seed, the success radius, the weights and the
//! sampler overrides.

use crate::checkpoint::Weights;
use crate::recipe::{DdimSpacing, SamplingConfig};
use serde::{Deserialize, Serialize};

/// Which frames to evaluate.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EvalSplit {
    /// The frames held out from training (the default).
    Heldout,
    Train,
    All,
}

crate::named_by_serde!(EvalSplit => "split");

/// The default success radius of `eval`, cm.
pub const SUCCESS_RADIUS_CM: f64 = 2.0;

/// Sampler settings `eval` may override (`None`: the checkpoint's).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SamplingOverrides {
    /// `--clip-sample`.
    pub clip_sample: Option<bool>,
    /// `--ddim-spacing`.
    pub ddim_spacing: Option<DdimSpacing>,
    /// `--inference-steps`.
    pub inference_steps: Option<usize>,
}

impl SamplingOverrides {
    /// The checkpoint's settings with these overrides applied.
    pub fn apply(&self, base: SamplingConfig) -> SamplingConfig {
        SamplingConfig {
            clip_sample: self.clip_sample.unwrap_or(base.clip_sample),
            ddim_spacing: self.ddim_spacing.unwrap_or(base.ddim_spacing),
            inference_steps: self.inference_steps.unwrap_or(base.inference_steps),
            ..base
        }
    }
}

/// What to evaluate and how.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EvalOptions {
    /// Which frames.
    pub split: EvalSplit,
    /// Seed of the sampling noise.
    pub seed: u64,
    /// A final target within this radius of the expert's (and the right gripper side) is a
    /// success, cm.
    pub success_radius_cm: f64,
    /// The EMA (default, when the run kept one) or the raw weights.
    pub weights: Weights,
    /// Sampler overrides.
    pub sampling: SamplingOverrides,
    /// Also compute the diagnosis (`--diagnose`).
    pub diagnose: bool,
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions {
            split: EvalSplit::Heldout,
            seed: 0,
            success_radius_cm: SUCCESS_RADIUS_CM,
            weights: Weights::Default,
            sampling: SamplingOverrides::default(),
            diagnose: false,
        }
    }
}

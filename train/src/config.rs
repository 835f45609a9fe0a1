//! Training settings: the variant (which targets, which objectives), the generator, and every
//! weight of the OC-VLA++ loss `L = L_gen^c + λ_syn·L_gen^{c′} + λ_eq·L_eq`.

use crate::actions::ActionRepr;
use crate::data::{TargetFrame, TargetSpec};
use crate::error::{Result, TrainError};
use crate::model::Pool;
use crate::objectives::EquivarianceConfig;
use crate::optim::AdamWConfig;
use crate::recipe::{EmaConfig, EqWeighting, FlowTime, Normalization, SamplingConfig};
use crate::schedule::{BetaSchedule, Ddpm};
use serde::{Deserialize, Serialize};

/// The method variants of the paper's comparisons.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Variant {
    /// Robot-frame targets, original view only (the base-frame baseline).
    #[serde(rename = "robot-frame")]
    RobotFrame,
    /// Camera-frame targets, original view only.
    #[serde(rename = "oc-vla")]
    OcVla,
    /// Camera-frame targets, both views' generative losses (λ_eq = 0).
    #[serde(rename = "oc-vla+synth")]
    OcVlaSynth,
    /// Camera-frame targets, original view's generative loss and equivariance (λ_syn = 0).
    #[serde(rename = "oc-vla+equiv")]
    OcVlaEquiv,
    /// Both (the method).
    #[serde(rename = "oc-vla++")]
    OcVlaPlusPlus,
}

impl Variant {
    /// The frame the targets are in.
    pub fn frame(self) -> TargetFrame {
        match self {
            Variant::RobotFrame => TargetFrame::Robot,
            _ => TargetFrame::Camera,
        }
    }

    /// Default `(λ_syn, λ_eq)`.
    pub fn lambdas(self) -> (f64, f64) {
        match self {
            Variant::RobotFrame | Variant::OcVla => (0.0, 0.0),
            Variant::OcVlaSynth => (0.5, 0.0),
            Variant::OcVlaEquiv => (0.0, 0.5),
            Variant::OcVlaPlusPlus => (0.5, 0.5),
        }
    }
}

crate::named_by_serde!(Variant => "variant");

/// The generative model family.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Generator {
    /// DDPM (Dita-style): the model predicts ε.
    Ddpm,
    /// Flow matching (π0-style): the model predicts the velocity U = A − Z.
    Flow,
}

crate::named_by_serde!(Generator => "generator");

/// Everything that determines a training run's numbers (saved in every checkpoint; a resumed
/// run must have the same).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// The method variant (targets' frame and which losses).
    pub variant: Variant,
    /// DDPM or flow matching.
    pub generator: Generator,
    /// DDPM ᾱ schedule (ignored by flow matching).
    pub beta_schedule: BetaSchedule,
    /// DDPM training timesteps.
    pub ddpm_steps: usize,
    /// Absolute or delta action targets.
    pub actions: ActionRepr,
    /// Optimizer steps in total.
    pub steps: u64,
    /// Pairs per batch.
    pub batch: usize,
    /// Peak learning rate.
    pub lr: f64,
    /// Seed of every random draw (weights, sampler, views, noise).
    pub seed: u64,
    /// Fraction of episodes held out for eval.
    pub holdout: f64,
    /// Weight λ_syn of the synthesized view's generative loss.
    pub lambda_syn: f64,
    /// Weight λ_eq of the equivariance loss.
    pub lambda_eq: f64,
    /// Weights, widths and caps inside the equivariance loss.
    pub equivariance: EquivarianceConfig,
    /// AdamW settings.
    pub adamw: AdamWConfig,
    /// The frame of the state's end-effector pose (position + quaternion; the gripper is
    /// unchanged): the observing camera's (`cam_from_robot` for the original view,
    /// `cam_k_from_robot` for a synthesized one) or the robot's. Default: the variant's target
    /// frame. Checkpoints written before this setting existed used the robot frame.
    #[serde(default = "robot_frame")]
    pub state_frame: TargetFrame,
    /// How the image encoder pools its last feature map.
    #[serde(default)]
    pub pool: Pool,
    /// Normalization of the targets and the state (checkpoints without it: z-score).
    #[serde(default = "zscore")]
    pub normalization: Normalization,
    /// How `eval` samples (checkpoints without it: [`SamplingConfig::legacy`]).
    #[serde(default = "SamplingConfig::legacy")]
    pub sampling: SamplingConfig,
    /// EMA of the weights (checkpoints without it: none).
    #[serde(default = "EmaConfig::off")]
    pub ema: EmaConfig,
    /// Linear warm-up, steps (at most 10 % of the run is used); `None`: one epoch (checkpoints
    /// without it).
    #[serde(default)]
    pub warmup_steps: Option<u64>,
    /// Per-sample weighting of L_eq on DDPM recoveries (checkpoints without it: none).
    #[serde(default = "eq_none")]
    pub eq_weighting: EqWeighting,
    /// Cap κ_g on the per-position gripper term of L_eq (`None`: uncapped, the paper).
    #[serde(default)]
    pub eq_gripper_cap: Option<f64>,
    /// Flow-matching time distribution.
    #[serde(default)]
    pub flow_time: FlowTime,
    /// FiLM conditioning of the visual features by (time, state) (checkpoints without it: off).
    #[serde(default)]
    pub film: bool,
    /// Coordinate channels on the input image (checkpoints without it: off).
    #[serde(default)]
    pub coord_channels: bool,
    /// The view's validity mask as a 4th input channel (checkpoints without it: off).
    #[serde(default)]
    pub mask_channel: bool,
    /// `--hole-augment P`: probability that an original view gets a synthesized view's holes
    /// (checkpoints without it: 0).
    #[serde(default)]
    pub hole_augment: f64,
}

fn robot_frame() -> TargetFrame {
    TargetFrame::Robot
}

fn zscore() -> Normalization {
    Normalization::Zscore
}

fn eq_none() -> EqWeighting {
    EqWeighting::None
}

/// Warm-up steps requested by default (Diffusion Policy's and LeRobot's 500).
pub const DEFAULT_WARMUP_STEPS: u64 = 500;

impl TrainConfig {
    /// The defaults of a variant and generator (the paper's weights).
    pub fn new(variant: Variant, generator: Generator) -> TrainConfig {
        let (lambda_syn, lambda_eq) = variant.lambdas();
        TrainConfig {
            variant,
            generator,
            beta_schedule: BetaSchedule::Cosine,
            ddpm_steps: crate::schedule::DDPM_STEPS,
            actions: ActionRepr::Absolute,
            steps: 1000,
            batch: 32,
            lr: 1e-4,
            seed: 0,
            holdout: 0.2,
            lambda_syn,
            lambda_eq,
            equivariance: EquivarianceConfig::default(),
            adamw: AdamWConfig::default(),
            state_frame: variant.frame(),
            pool: Pool::Avg,
            normalization: Normalization::Minmax,
            sampling: SamplingConfig::default(),
            ema: EmaConfig::default(),
            warmup_steps: Some(DEFAULT_WARMUP_STEPS),
            eq_weighting: Self::default_eq_weighting(generator),
            eq_gripper_cap: None,
            flow_time: FlowTime::Paper,
            // Both off by default: in the 1000-step pilot on the evidence bank (docs/EVIDENCE.md)
            // either one raised oc-vla's final error from 13.0 to 18.4–19.0 cm.
            film: false,
            coord_channels: false,
            mask_channel: false,
            hole_augment: 0.0,
        }
    }

    /// `alpha-bar` for DDPM (its recoveries are ill-conditioned at high noise), `none` for flow
    /// (a flow recovery Â = x_τ + (1 − τ)·Û scales the velocity error by 1 − τ ≤ 1).
    pub fn default_eq_weighting(generator: Generator) -> EqWeighting {
        match generator {
            Generator::Ddpm => EqWeighting::AlphaBar,
            Generator::Flow => EqWeighting::None,
        }
    }

    /// The DDPM schedule (also built for flow runs, which do not use it).
    pub fn ddpm(&self) -> Ddpm {
        Ddpm::new(self.beta_schedule, self.ddpm_steps)
    }

    /// Whether L_eq's statistics and the normalization include the synthesized views: the
    /// views this variant trains on.
    pub fn trains_on_synth_views(&self) -> bool {
        self.uses_synth()
    }

    /// How targets and the state are made from a bank frame.
    pub fn target_spec(&self) -> TargetSpec {
        TargetSpec {
            frame: self.variant.frame(),
            repr: self.actions,
            state_frame: self.state_frame,
        }
    }

    /// Whether the synthesized-view branch runs at all.
    pub fn uses_synth(&self) -> bool {
        self.lambda_syn != 0.0 || self.lambda_eq != 0.0
    }

    /// Checks ranges (usage errors).
    pub fn validate(&self) -> Result<()> {
        let e = &self.equivariance;
        let bad = |m: String| Err(TrainError::Config(m));
        if self.steps == 0 || self.batch == 0 {
            return bad("--steps and --batch must be at least 1".into());
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return bad(format!("--lr must be a positive number, got {}", self.lr));
        }
        if self.ddpm_steps < 2 {
            return bad("--ddpm-steps must be at least 2".into());
        }
        for (name, v) in [
            ("lambda-syn", self.lambda_syn),
            ("lambda-eq", self.lambda_eq),
            ("lambda-p", e.lambda_p),
            ("lambda-r", e.lambda_r),
            ("lambda-g", e.lambda_g),
            ("kappa-p", e.kappa_p),
            ("kappa-r", e.kappa_r),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(format!("--{name} must be ≥ 0, got {v}"));
            }
        }
        let ddpm = self.ddpm();
        self.sampling.validate(match self.generator {
            Generator::Ddpm => Some(&ddpm),
            Generator::Flow => None,
        })?;
        if self.generator == Generator::Flow && self.eq_weighting != EqWeighting::None {
            return bad(
                "--eq-weighting applies to DDPM recoveries; flow recoveries are well conditioned and take none (docs/TRAINING.md)".into(),
            );
        }
        if let Some(c) = self.eq_gripper_cap
            && !(c > 0.0 && c.is_finite())
        {
            return bad(format!("--eq-gripper-cap must be > 0, got {c}"));
        }
        for (name, v) in [
            ("beta-p", e.beta_p),
            ("beta-r", e.beta_r),
            ("beta-g", e.beta_g),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return bad(format!("--{name} must be > 0, got {v}"));
            }
        }
        if !(0.0..=1.0).contains(&self.hole_augment) {
            return bad(format!(
                "--hole-augment must be a probability in [0, 1], got {}",
                self.hole_augment
            ));
        }
        Ok(())
    }
}

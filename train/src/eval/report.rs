//! What `eval` reports: the errors of each kind of view, the checkpoint and settings they came
//! from, and `--diagnose`'s answer; as JSON (`--json`) or a plain-text table.

use super::options::EvalSplit;
use crate::config::{Generator, Variant};
use crate::recipe::SamplingConfig;
use serde::Serialize;

/// Mean errors over valid positions, and the final position's errors and success rate.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ErrorStats {
    /// Mean translation error ‖p̂ − p‖ in the robot frame, cm.
    pub translation_cm: f64,
    /// Mean rotation error 2·acos(|⟨q̂, q⟩|), degrees.
    pub rotation_deg: f64,
    /// Mean gripper error |ĝ − g|.
    pub gripper: f64,
    /// Chunk positions averaged over.
    pub positions: usize,
    /// Mean translation error of the final chunk target, cm.
    pub final_translation_cm: f64,
    /// Median translation error of the final chunk target, cm.
    pub final_translation_cm_median: f64,
    /// 90th percentile (nearest rank) of the final chunk target's translation error, cm.
    pub final_translation_cm_p90: f64,
    /// Mean rotation error of the final chunk target, degrees.
    pub final_rotation_deg: f64,
    /// Fraction of chunks whose final target is within the success radius of the expert's and
    /// whose gripper command is on the expert's side of 0.5, in [0, 1].
    pub success_rate: f64,
    /// Chunks scored (one per view and frame).
    pub chunks: usize,
}

/// The evaluation of one checkpoint.
#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    /// The checkpoint directory evaluated.
    pub checkpoint: String,
    /// Its training step.
    pub step: u64,
    /// The variant it was trained as.
    pub variant: Variant,
    /// Its generator (DDPM or flow).
    pub generator: Generator,
    /// Which frames were evaluated.
    pub split: EvalSplit,
    /// Frames evaluated.
    pub frames: usize,
    /// The success radius, cm.
    pub success_radius_cm: f64,
    /// The weights evaluated: `ema` or `raw`.
    pub weights: &'static str,
    /// The sampler settings used.
    pub sampling: SamplingConfig,
    /// Errors on the original views.
    pub original: ErrorStats,
    /// Errors on the synthesized views.
    pub synthesized: ErrorStats,
    /// `--diagnose`: is the policy using the image?
    #[serde(skip_serializing_if = "Option::is_none")]
    pub diagnose: Option<Diagnosis>,
}

impl EvalReport {
    /// A plain-text table (and the diagnosis, when computed).
    pub fn table(&self) -> String {
        let row = |name: &str, s: &ErrorStats| {
            format!(
                "{name:<12} {:>14.3} {:>14.3} {:>9.4} {:>10} {:>8.3} {:>9.3} {:>8.3} {:>9.3} {:>8.3} {:>7}\n",
                s.translation_cm,
                s.rotation_deg,
                s.gripper,
                s.positions,
                s.final_translation_cm,
                s.final_translation_cm_median,
                s.final_translation_cm_p90,
                s.final_rotation_deg,
                s.success_rate,
                s.chunks
            )
        };
        let sc = &self.sampling;
        let mut out = format!(
            "checkpoint {} (step {}, {}, {:?}, {} weights), {} {:?} frames, success radius {} cm\nsampler: {} steps, {} spacing, clip {}\n{:<12} {:>14} {:>14} {:>9} {:>10} {:>8} {:>9} {:>8} {:>9} {:>8} {:>7}\n{}{}",
            self.checkpoint,
            self.step,
            serde_json::to_string(&self.variant)
                .unwrap_or_default()
                .trim_matches('"'),
            self.generator,
            self.weights,
            self.frames,
            self.split,
            self.success_radius_cm,
            sc.inference_steps,
            sc.ddim_spacing.name(),
            if sc.clip_sample {
                format!("±{}", sc.clip_range)
            } else {
                "off".into()
            },
            "views",
            "translation_cm",
            "rotation_deg",
            "gripper",
            "positions",
            "final_cm",
            "final_med",
            "final_p90",
            "final_deg",
            "success",
            "chunks",
            row("original", &self.original),
            row("synthesized", &self.synthesized),
        );
        if let Some(d) = &self.diagnose {
            out.push_str(&d.table());
        }
        out
    }
}

/// One probe of `--diagnose`: the policy's clean estimate from pure noise at one time.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct NoiseProbe {
    /// The time probed: `t = 50` (DDPM timestep) or `tau = 0.5` (flow).
    pub time: String,
    /// Mean final-target error of the clean estimate, cm (robot frame, original views).
    pub estimate_cm: f64,
}

/// `eval --diagnose`: is the policy using the image? On the original views of the evaluated
/// frames, at their final chunk position, in the robot frame:
/// - `probes`: the clean estimate Â from pure noise (x ~ N(0, I), unclipped) at t = T/2, 0.7T
///   and T − 1 (flow: τ = 0.5, 0.3, 0), against the expert's final target. A policy that reads
///   the image beats `mean_predictor_cm` there; one that lost its conditioning does not.
/// - `mean_predictor_cm`: the error of always predicting the evaluated frames' mean target.
/// - `sample_spread_cm` vs `target_spread_cm`: RMS distance of the sampled (resp. expert)
///   final positions from their mean; samples far more spread than the targets are noise.
/// - `correlation`: Pearson r between sampled and expert final x, y, z and gripper.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Diagnosis {
    /// Clean estimates from pure noise.
    pub probes: Vec<NoiseProbe>,
    /// Error of the constant mean prediction, cm.
    pub mean_predictor_cm: f64,
    /// Spread of the sampled final positions, cm.
    pub sample_spread_cm: f64,
    /// Spread of the expert's final positions, cm.
    pub target_spread_cm: f64,
    /// Pearson r of sampled vs expert final x, y, z, gripper.
    pub correlation: [f64; 4],
}

impl Diagnosis {
    /// A plain-text table.
    pub fn table(&self) -> String {
        let mut out = String::from("diagnose (original views, final target, robot frame):\n");
        for p in &self.probes {
            out.push_str(&format!(
                "  clean estimate from pure noise at {:<10} {:>8.3} cm\n",
                p.time, p.estimate_cm
            ));
        }
        out.push_str(&format!(
            "  mean predictor                              {:>8.3} cm\n  sample spread {:.3} cm vs target spread {:.3} cm\n  correlation x {:.3}  y {:.3}  z {:.3}  gripper {:.3}\n",
            self.mean_predictor_cm,
            self.sample_spread_cm,
            self.target_spread_cm,
            self.correlation[0],
            self.correlation[1],
            self.correlation[2],
            self.correlation[3]
        ));
        out
    }
}

//! The training recipe around the paper's formulas, where the paper is silent and practice is
//! not: action normalization, the DDIM sampler's clipping and timestep spacing, an EMA of the
//! weights, learning-rate warm-up, the conditioning of L_eq on DDPM recoveries, and the flow
//! time convention. Every default is stated in docs/TRAINING.md with the source it follows;
//! each setting is saved in the checkpoint (checkpoints written before it existed read as the
//! behaviour they were trained with).

use crate::error::{Result, TrainError};
use crate::schedule::Ddpm;
use serde::{Deserialize, Serialize};

/// How action targets (and the state) are normalized before the generative model sees them.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Normalization {
    /// Min-max to [−1, 1] per dimension (Diffusion Policy's `limits`, LeRobot's MIN_MAX): the
    /// training targets span exactly [−1, 1], which is what `--clip-sample` clips to.
    #[default]
    Minmax,
    /// `(x − mean) / std` per dimension (checkpoints written before this setting used it).
    Zscore,
}

crate::named_by_serde!(Normalization => "normalization");

/// DDIM timestep spacing, as diffusers' `timestep_spacing`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DdimSpacing {
    /// `(0..n)·⌊T/n⌋`, descending (T = 100, n = 10: 90, 80, …, 0). Never visits T − 1 unless
    /// n = T.
    #[default]
    Leading,
    /// `round(T − k·T/n) − 1` for k = 0..n (T = 100, n = 10: 99, 89, …, 9): starts at T − 1.
    Trailing,
    /// `round(linspace(0, T − 1, n))`, descending (99, 88, …, 0): starts at T − 1.
    Linspace,
}

crate::named_by_serde!(DdimSpacing => "DDIM spacing");

impl DdimSpacing {
    /// The flag's name (`leading`, `trailing`, `linspace`).
    pub fn name(self) -> &'static str {
        crate::names::name(&self)
    }

    /// The `n` DDIM timesteps of a `steps`-step DDPM, descending (n is clamped to 1..=T).
    pub fn timesteps(self, steps: usize, n: usize) -> Vec<usize> {
        let t = steps.max(1);
        let n = n.clamp(1, t);
        match self {
            DdimSpacing::Leading => {
                let ratio = t / n;
                (0..n).rev().map(|i| i * ratio).collect()
            }
            DdimSpacing::Trailing => {
                let ratio = t as f64 / n as f64;
                (0..n)
                    .map(|k| ((t as f64 - k as f64 * ratio).round() as usize).saturating_sub(1))
                    .collect()
            }
            DdimSpacing::Linspace => (0..n)
                .rev()
                .map(|k| {
                    if n == 1 {
                        0
                    } else {
                        (k as f64 * (t - 1) as f64 / (n - 1) as f64).round() as usize
                    }
                })
                .collect(),
        }
    }
}

/// How actions are sampled at inference (and in `eval`): DDIM settings for DDPM, the Euler
/// step count for flow matching.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SamplingConfig {
    /// Clip the DDIM clean estimate Â to ±`clip_range` (normalized units) at every step
    /// (diffusers' `clip_sample`, on in Diffusion Policy, Dita and LeRobot).
    pub clip_sample: bool,
    /// The clipping range (diffusers' `clip_sample_range`): 1, the min-max range.
    pub clip_range: f64,
    /// DDIM timestep spacing.
    pub ddim_spacing: DdimSpacing,
    /// DDIM steps (DDPM) or Euler steps (flow), 1..=T for DDPM.
    pub inference_steps: usize,
}

impl Default for SamplingConfig {
    fn default() -> Self {
        SamplingConfig {
            clip_sample: true,
            clip_range: 1.0,
            ddim_spacing: DdimSpacing::Leading,
            inference_steps: crate::schedule::INFERENCE_STEPS,
        }
    }
}

impl SamplingConfig {
    /// What checkpoints written before these settings existed sampled with: no clipping,
    /// leading spacing, 10 steps.
    pub fn legacy() -> SamplingConfig {
        SamplingConfig {
            clip_sample: false,
            ..SamplingConfig::default()
        }
    }

    /// Checks the settings against a DDPM of `ddpm.steps()` timesteps (`None`: flow).
    pub fn validate(&self, ddpm: Option<&Ddpm>) -> Result<()> {
        let bad = |m: String| Err(TrainError::Config(m));
        if !(self.clip_range > 0.0 && self.clip_range.is_finite()) {
            return bad(format!(
                "the clip range must be a positive number, got {}",
                self.clip_range
            ));
        }
        let Some(ddpm) = ddpm else {
            if self.inference_steps == 0 {
                return bad("--inference-steps must be at least 1".into());
            }
            return Ok(());
        };
        let t = ddpm.steps();
        if self.inference_steps == 0 || self.inference_steps > t {
            return bad(format!(
                "--inference-steps must be in 1..={t} (the DDPM's timesteps), got {}",
                self.inference_steps
            ));
        }
        let first = self.ddim_spacing.timesteps(t, self.inference_steps)[0];
        if !self.clip_sample && first == t - 1 {
            let (a, s) = ddpm.alpha_sigma(t - 1);
            return bad(format!(
                "an unclipped DDIM sampler that starts at t = {} (--ddim-spacing {} with --inference-steps {}) divides by α = {a:.2e} (σ/α = {:.0}): its first clean estimate explodes; keep --clip-sample or use --ddim-spacing leading",
                t - 1,
                self.ddim_spacing.name(),
                self.inference_steps,
                s / a
            ));
        }
        Ok(())
    }
}

/// The exponential moving average of the weights, Diffusion Policy's `EMAModel`: after
/// optimizer step n (1-based), `decay = 1 − (1 + k/γ)^(−power)` with `k = n − after − 1`,
/// clamped to [min, max] (0 when k ≤ 0), and `ema ← decay·ema + (1 − decay)·θ`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EmaConfig {
    /// Keep and evaluate an EMA of the weights.
    pub enabled: bool,
    /// `power` (DP: 0.75).
    pub power: f64,
    /// `inv_gamma` γ (DP: 1).
    pub inv_gamma: f64,
    /// `update_after_step` (DP: 0).
    pub update_after_step: u64,
    /// `min_value` (DP: 0).
    pub min_decay: f64,
    /// `max_value` (DP: 0.9999).
    pub max_decay: f64,
}

impl Default for EmaConfig {
    fn default() -> Self {
        EmaConfig {
            enabled: true,
            power: 0.75,
            inv_gamma: 1.0,
            update_after_step: 0,
            min_decay: 0.0,
            max_decay: 0.9999,
        }
    }
}

impl EmaConfig {
    /// Off (checkpoints written before the EMA existed).
    pub fn off() -> EmaConfig {
        EmaConfig {
            enabled: false,
            ..EmaConfig::default()
        }
    }

    /// The decay used after optimizer step `n` (1-based).
    pub fn decay(&self, n: u64) -> f64 {
        let k = n.saturating_sub(self.update_after_step).saturating_sub(1);
        if k == 0 {
            return 0.0;
        }
        let v = 1.0 - (1.0 + k as f64 / self.inv_gamma).powf(-self.power);
        v.clamp(self.min_decay, self.max_decay)
    }
}

/// Per-sample weights of L_eq on DDPM recoveries. Â = (x_t − σ_t ε̂)/α_t amplifies the noise
/// prediction's error by σ_t/α_t = 1/√SNR_t (up to ~2000 at t = T − 1 of the cosine schedule),
/// so unweighted L_eq at high noise is mostly noise.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EqWeighting {
    /// The paper's text: every sample weighs 1.
    None,
    /// `w_t = ᾱ_t` (= SNR/(1 + SNR)): the squared recovery error ∝ 1/SNR is scaled to
    /// ∝ 1/(1 + SNR) ≤ 1.
    #[default]
    AlphaBar,
    /// `w_t = min(SNR_t, γ)/γ` with γ = [`SNR_CAP_GAMMA`] (Min-SNR-γ, Hang et al. 2023): 1 at low
    /// noise, ∝ SNR at high noise.
    SnrCap,
}

/// γ of [`EqWeighting::SnrCap`] (Min-SNR's default).
pub const SNR_CAP_GAMMA: f64 = 5.0;

crate::named_by_serde!(EqWeighting => "L_eq weighting");

impl EqWeighting {
    /// The weight of a sample at DDPM timestep `t`.
    pub fn weight(self, ddpm: &Ddpm, t: usize) -> f64 {
        let ab = ddpm.alphas_cumprod[t.min(ddpm.steps() - 1)];
        match self {
            EqWeighting::None => 1.0,
            EqWeighting::AlphaBar => ab,
            EqWeighting::SnrCap => {
                let snr = ab / (1.0 - ab).max(f64::MIN_POSITIVE);
                snr.min(SNR_CAP_GAMMA) / SNR_CAP_GAMMA
            }
        }
    }
}

/// Which end of the flow path the training times emphasize.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FlowTime {
    /// The paper's: τ ~ Beta(1.5, 1) with τ = 1 the data, so most weight near the clean end.
    #[default]
    Paper,
    /// π0's (LeRobot `pi0`): s ~ Beta(1.5, 1)·0.999 + 0.001 on the *noise-side* time (s = 1
    /// noise), τ = 1 − s: most weight near the noisy end.
    Pi0,
}

crate::named_by_serde!(FlowTime => "flow time");

impl FlowTime {
    /// τ (our convention: 0 noise, 1 data) from u ~ U[0, 1).
    pub fn tau_from_uniform(self, u: f64) -> f64 {
        let beta = u.powf(1.0 / crate::schedule::flow::BETA_A); // Beta(1.5, 1) by inversion
        match self {
            FlowTime::Paper => beta,
            FlowTime::Pi0 => 1.0 - (beta * 0.999 + 0.001),
        }
    }
}

/// The warm-up actually used: `requested` steps, at most 10 % of a `total`-step run.
pub fn warmup_steps(requested: u64, total: u64) -> u64 {
    requested.min(total / 10)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::schedule::BetaSchedule;

    #[test]
    fn ddim_grids_match_diffusers() {
        let t = 100;
        assert_eq!(
            DdimSpacing::Leading.timesteps(t, 10),
            vec![90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
        );
        assert_eq!(
            DdimSpacing::Trailing.timesteps(t, 10),
            vec![99, 89, 79, 69, 59, 49, 39, 29, 19, 9]
        );
        assert_eq!(
            DdimSpacing::Linspace.timesteps(t, 10),
            vec![99, 88, 77, 66, 55, 44, 33, 22, 11, 0]
        );
        assert_eq!(
            DdimSpacing::Trailing.timesteps(t, 100),
            (0..100).rev().collect::<Vec<_>>()
        );
        assert_eq!(DdimSpacing::Leading.timesteps(t, 100)[0], 99);
        for sp in [
            DdimSpacing::Leading,
            DdimSpacing::Trailing,
            DdimSpacing::Linspace,
        ] {
            assert_eq!(serde_json::to_value(sp).ok(), Some(sp.name().into()));
            assert_eq!(sp.name().parse::<DdimSpacing>(), Ok(sp));
        }
    }

    #[test]
    fn an_unclipped_sampler_at_t_minus_one_is_refused() {
        let ddpm = Ddpm::new(BetaSchedule::Cosine, 100);
        let mut s = SamplingConfig {
            clip_sample: false,
            ddim_spacing: DdimSpacing::Trailing,
            ..SamplingConfig::default()
        };
        let e = s.validate(Some(&ddpm)).unwrap_err().to_string();
        assert!(
            e.contains("starts at t = 99") && e.contains("--clip-sample"),
            "{e}"
        );
        s.clip_sample = true;
        assert!(s.validate(Some(&ddpm)).is_ok());
        s.inference_steps = 101;
        assert!(s.validate(Some(&ddpm)).is_err());
        let legacy = SamplingConfig::legacy();
        assert!(
            legacy.validate(Some(&ddpm)).is_ok(),
            "leading/10 never visits 99"
        );
    }

    #[test]
    fn ema_decay_is_diffusion_policys_closed_form() {
        let e = EmaConfig::default();
        assert_eq!((e.decay(0), e.decay(1)), (0.0, 0.0));
        // n = 2 → k = 1: 1 − 2^(−0.75).
        assert!((e.decay(2) - (1.0 - 2f64.powf(-0.75))).abs() < 1e-15);
        assert!((e.decay(11) - (1.0 - 11f64.powf(-0.75))).abs() < 1e-15);
        assert_eq!(e.decay(1_000_000_000), 0.9999);
    }

    #[test]
    fn eq_weights_follow_their_formulas() {
        let d = Ddpm::new(BetaSchedule::Cosine, 100);
        for t in [0, 30, 60, 99] {
            let ab = d.alphas_cumprod[t];
            assert_eq!(EqWeighting::None.weight(&d, t), 1.0);
            assert!((EqWeighting::AlphaBar.weight(&d, t) - ab).abs() < 1e-15);
            let snr = ab / (1.0 - ab);
            let want = snr.min(5.0) / 5.0;
            assert!((EqWeighting::SnrCap.weight(&d, t) - want).abs() < 1e-12);
        }
        assert!(EqWeighting::AlphaBar.weight(&d, 99) < 1e-3);
    }

    #[test]
    fn pi0_time_puts_the_weight_at_the_noisy_end() {
        let n = 100_000;
        let mean = |ft: FlowTime| {
            (0..n)
                .map(|i| ft.tau_from_uniform((i as f64 + 0.5) / n as f64))
                .sum::<f64>()
                / n as f64
        };
        // E[Beta(1.5, 1)] = 0.6: paper τ has mean 0.6; π0's τ = 1 − (0.999·s + 0.001), mean 0.4006.
        assert!((mean(FlowTime::Paper) - 0.6).abs() < 1e-5);
        assert!((mean(FlowTime::Pi0) - (1.0 - (0.999 * 0.6 + 0.001))).abs() < 1e-5);
        // Mirror images: u ↦ τ_pi0 = 1 − 0.999·τ_paper − 0.001.
        for u in [0.0, 0.3, 0.9] {
            let p = FlowTime::Paper.tau_from_uniform(u);
            let q = FlowTime::Pi0.tau_from_uniform(u);
            assert!((q - (1.0 - 0.999 * p - 0.001)).abs() < 1e-15);
        }
        assert!(FlowTime::Pi0.tau_from_uniform(0.999_999) < 0.01);
    }

    #[test]
    fn warmup_is_capped_at_a_tenth_of_the_run() {
        assert_eq!(warmup_steps(500, 20_000), 500);
        assert_eq!(warmup_steps(500, 1500), 150);
        assert_eq!(warmup_steps(0, 1500), 0);
    }
}

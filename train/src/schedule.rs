//! Noise schedules and samplers: DDPM (100 steps, cosine ᾱ by default, linear β as an option)
//! with 10-step DDIM inference, and flow matching with τ ~ Beta(1.5, 1.0) and 10 Euler steps.

use serde::{Deserialize, Serialize};

/// Which ᾱ schedule a DDPM uses.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BetaSchedule {
    /// Nichol & Dhariwal's cosine: ᾱ(s) = cos²((s + 0.008)/1.008 · π/2),
    /// β_i = min(1 − ᾱ((i+1)/T)/ᾱ(i/T), 0.999) (diffusers' `squaredcos_cap_v2`).
    #[default]
    Cosine,
    /// β_i = linspace(1e-4, 0.02, T) (DDPM's, diffusers' `linear`).
    Linear,
}

crate::named_by_serde!(BetaSchedule => "beta schedule");

/// A discrete DDPM: timesteps `t = 0..T−1`, `x_t = α_t A + σ_t ε` with `α_t = √ᾱ_t`,
/// `σ_t = √(1 − ᾱ_t)`, `ᾱ_t = Π_{i≤t} (1 − β_i)`.
#[derive(Clone, Debug, PartialEq)]
pub struct Ddpm {
    /// ᾱ_t for t = 0..T−1.
    pub alphas_cumprod: Vec<f64>,
}

/// DDPM training steps (the paper's 100).
pub const DDPM_STEPS: usize = 100;
/// DDIM / Euler inference steps (the paper's 10).
pub const INFERENCE_STEPS: usize = 10;

impl Ddpm {
    /// The schedule with `steps` timesteps.
    pub fn new(schedule: BetaSchedule, steps: usize) -> Ddpm {
        let n = steps.max(1);
        let betas: Vec<f64> = match schedule {
            BetaSchedule::Cosine => {
                let f = |s: f64| {
                    ((s + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2)
                        .cos()
                        .powi(2)
                };
                (0..n)
                    .map(|i| {
                        (1.0 - f((i + 1) as f64 / n as f64) / f(i as f64 / n as f64)).min(0.999)
                    })
                    .collect()
            }
            BetaSchedule::Linear => (0..n)
                .map(|i| {
                    let u = if n > 1 {
                        i as f64 / (n - 1) as f64
                    } else {
                        0.0
                    };
                    1e-4 + u * (0.02 - 1e-4)
                })
                .collect(),
        };
        let mut acc = 1.0;
        let alphas_cumprod = betas
            .iter()
            .map(|b| {
                acc *= 1.0 - b;
                acc
            })
            .collect();
        Ddpm { alphas_cumprod }
    }

    /// Number of timesteps T.
    pub fn steps(&self) -> usize {
        self.alphas_cumprod.len()
    }

    /// `(α_t, σ_t)`.
    pub fn alpha_sigma(&self, t: usize) -> (f64, f64) {
        let ab = self.alphas_cumprod[t.min(self.steps() - 1)];
        (ab.sqrt(), (1.0 - ab).sqrt())
    }

    /// DDIM timesteps, "leading" spacing as diffusers: `n` steps of `T/n`, descending
    /// (T = 100, n = 10: 90, 80, …, 0).
    pub fn ddim_timesteps(&self, n: usize) -> Vec<usize> {
        let n = n.clamp(1, self.steps());
        let ratio = self.steps() / n;
        (0..n).rev().map(|i| i * ratio).collect()
    }

    /// ᾱ of the step after `t` in a DDIM sequence (1 past the end: `set_alpha_to_one`).
    pub fn alpha_cumprod_prev(&self, prev: Option<usize>) -> f64 {
        prev.map_or(1.0, |p| self.alphas_cumprod[p])
    }
}

/// Flow matching: the path `x_τ = (1 − τ) Z + τ A` from noise (τ = 0) to data (τ = 1).
pub mod flow {
    /// Shape parameters of the τ distribution, Beta(1.5, 1.0).
    pub const BETA_A: f64 = 1.5;
    /// Second shape parameter b of Beta(a, b); sampling by inversion assumes 1.
    pub const BETA_B: f64 = 1.0;

    /// τ ~ Beta(a, 1) by inversion from u ~ U[0, 1): the CDF is τ^a, so τ = u^(1/a).
    pub fn tau_from_uniform(u: f64) -> f64 {
        u.powf(1.0 / BETA_A)
    }

    /// The Euler grid from 0 to 1 in `n` steps: τ_k = k/n, k = 0..n−1 (step size 1/n).
    pub fn euler_taus(n: usize) -> Vec<f64> {
        let n = n.max(1);
        (0..n).map(|k| k as f64 / n as f64).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cosine_schedule_matches_closed_form() {
        let d = Ddpm::new(BetaSchedule::Cosine, 100);
        // Without the 0.999 cap ᾱ_t = f((t+1)/T)/f(0) exactly; the cap only binds at t = 99.
        let f = |s: f64| {
            ((s + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2)
                .cos()
                .powi(2)
        };
        for t in [0, 10, 50, 98] {
            let want = f((t + 1) as f64 / 100.0) / f(0.0);
            assert!((d.alphas_cumprod[t] - want).abs() < 1e-12, "t={t}");
        }
        // ᾱ_98 = f(0.99)/f(0) and β_99 = 0.999.
        assert!((d.alphas_cumprod[99] / d.alphas_cumprod[98] - 0.001).abs() < 1e-12);
        let (a, s) = d.alpha_sigma(40);
        assert!((a * a + s * s - 1.0).abs() < 1e-15);
    }

    #[test]
    fn linear_schedule_endpoints_and_ddim_grid() {
        let d = Ddpm::new(BetaSchedule::Linear, 100);
        assert!((d.alphas_cumprod[0] - (1.0 - 1e-4)).abs() < 1e-15);
        let b99 = 1.0 - d.alphas_cumprod[99] / d.alphas_cumprod[98];
        assert!((b99 - 0.02).abs() < 1e-12);
        assert_eq!(
            d.ddim_timesteps(10),
            vec![90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
        );
        assert_eq!(d.alpha_cumprod_prev(None), 1.0);
    }

    #[test]
    fn beta_tau_has_the_right_mean_and_grid() {
        // E[Beta(1.5, 1)] = 1.5 / 2.5 = 0.6; midpoint-rule quadrature of u^(2/3) over [0, 1].
        let n = 100_000;
        let mean: f64 = (0..n)
            .map(|i| flow::tau_from_uniform((i as f64 + 0.5) / n as f64))
            .sum::<f64>()
            / n as f64;
        assert!((mean - 0.6).abs() < 1e-6, "{mean}");
        assert_eq!(flow::euler_taus(4), vec![0.0, 0.25, 0.5, 0.75]);
    }
}

//! Inference: drawing normalized action chunks from a trained policy — DDIM (η = 0) over the
//! DDPM schedule of [`crate::schedule`], or Euler steps of the flow — as `eval` (and any other
//! consumer of a checkpoint) samples them.

use crate::actions::ACTION_DIM;
use crate::config::Generator;
use crate::error::Result;
use crate::model::{Params, PolicyConfig, forward};
use crate::recipe::SamplingConfig;
use crate::rng::normals;
use crate::schedule::{Ddpm, flow};
use candle_core::{Device, Tensor};

/// Draws normalized chunks from the policy.
pub struct ChunkSampler<'a> {
    /// The policy's weights.
    pub params: &'a Params,
    /// The policy's shape.
    pub policy: &'a PolicyConfig,
    /// DDPM or flow sampling.
    pub generator: Generator,
    /// The DDPM schedule (used by DDPM sampling).
    pub ddpm: &'a Ddpm,
    /// Clipping, spacing and step count.
    pub sampling: SamplingConfig,
    /// Where the tensors live.
    pub device: &'a Device,
}

impl ChunkSampler<'_> {
    /// One chunk `[B, T, 8]` per image, from seeded noise.
    pub fn sample(
        &self,
        images: &Tensor,
        state: Option<&Tensor>,
        r: &mut impl rand::Rng,
    ) -> Result<Tensor> {
        let b = images.dim(0)?;
        let shape = (b, self.policy.horizon, ACTION_DIM);
        let mut x = Tensor::from_vec(normals(r, shape.0 * shape.1 * shape.2), shape, self.device)?;
        let time = |v: f64| Tensor::from_vec(vec![v as f32; b], b, self.device);
        match self.generator {
            Generator::Ddpm => {
                // DDIM (η = 0): x ← √ᾱ_prev·Â + √(1 − ᾱ_prev)·ε̂, ᾱ_prev = 1 after the last step;
                // with clip_sample Â is clipped to ±range first and ε̂ kept (diffusers' DDIM with
                // `use_clipped_model_output=False`).
                let sc = &self.sampling;
                let ts = sc
                    .ddim_spacing
                    .timesteps(self.ddpm.steps(), sc.inference_steps);
                for (j, &t) in ts.iter().enumerate() {
                    let eps = forward(
                        self.params,
                        self.policy,
                        images,
                        state,
                        &time(t as f64 / self.ddpm.steps() as f64)?,
                        &x,
                    )?;
                    let clean = self.clean_estimate(&x, &eps, t)?;
                    let ab_prev = self.ddpm.alpha_cumprod_prev(ts.get(j + 1).copied());
                    x = ((clean * ab_prev.sqrt())? + (eps * (1.0 - ab_prev).sqrt())?)?;
                }
            }
            Generator::Flow => {
                let taus = flow::euler_taus(self.sampling.inference_steps);
                let dt = 1.0 / taus.len() as f64;
                for tau in taus {
                    let u = forward(self.params, self.policy, images, state, &time(tau)?, &x)?;
                    x = (x + (u * dt)?)?;
                }
            }
        }
        Ok(x)
    }

    /// The DDIM clean estimate Â = (x − σ_t ε̂)/α_t, clipped to ±range when `clip_sample`.
    pub fn clean_estimate(&self, x: &Tensor, eps: &Tensor, t: usize) -> Result<Tensor> {
        let (a, s) = self.ddpm.alpha_sigma(t);
        let clean = ((x - (eps * s)?)? / a)?;
        Ok(match self.sampling.clip_sample {
            true => clean.clamp(-self.sampling.clip_range, self.sampling.clip_range)?,
            false => clean,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::Params;
    use crate::recipe::DdimSpacing;
    use crate::rng::{self, rng_for};
    use crate::schedule::BetaSchedule;

    fn sampler_parts() -> Result<(PolicyConfig, Params, Ddpm)> {
        let policy = PolicyConfig::new(8, 8, 0, 2);
        let params = Params::init(&policy, 3, &Device::Cpu)?;
        Ok((policy, params, Ddpm::new(BetaSchedule::Cosine, 100)))
    }

    #[test]
    fn clipping_bounds_the_clean_estimate() -> Result<()> {
        let (policy, params, ddpm) = sampler_parts()?;
        let mut s = ChunkSampler {
            params: &params,
            policy: &policy,
            generator: Generator::Ddpm,
            ddpm: &ddpm,
            sampling: SamplingConfig::default(),
            device: &Device::Cpu,
        };
        let x = Tensor::from_vec(vec![0.5f32; 16], (1, 2, 8), &Device::Cpu)?;
        let eps = Tensor::from_vec(vec![-3.0f32; 16], (1, 2, 8), &Device::Cpu)?;
        let clipped = s.clean_estimate(&x, &eps, 99)?.abs()?.max_all()?;
        assert!(clipped.to_scalar::<f32>()? <= 1.0);
        s.sampling.clip_sample = false;
        let raw = s.clean_estimate(&x, &eps, 99)?.abs()?.max_all()?;
        assert!(raw.to_scalar::<f32>()? > 100.0, "σ/α at t = 99 is ~2000");
        Ok(())
    }

    #[test]
    fn a_100_step_trailing_ddim_run_stays_finite_and_in_range() -> Result<()> {
        let (policy, params, ddpm) = sampler_parts()?;
        let sampling = SamplingConfig {
            ddim_spacing: DdimSpacing::Trailing,
            inference_steps: 100,
            ..SamplingConfig::default()
        };
        sampling.validate(Some(&ddpm))?;
        let s = ChunkSampler {
            params: &params,
            policy: &policy,
            generator: Generator::Ddpm,
            ddpm: &ddpm,
            sampling,
            device: &Device::Cpu,
        };
        let images = Tensor::from_vec(
            (0..4 * 3 * 64).map(|i| (i % 7) as f32 / 7.0).collect(),
            (4, 3, 8, 8),
            &Device::Cpu,
        )?;
        let mut r = rng_for(0, rng::EVAL, 0);
        let out = s
            .sample(&images, None, &mut r)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        assert!(
            out.iter().all(|v| v.is_finite() && v.abs() <= 1.0 + 1e-6),
            "{out:?}"
        );
        Ok(())
    }
}

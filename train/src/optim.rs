//! AdamW with saved moments (candle_nn's keeps them private, so it cannot resume exactly) and
//! the learning-rate schedule: linear warm-up for one epoch, then a half-cycle cosine decay to
//! 1% of the peak.

use crate::error::{Result, TrainError};
use crate::model::Params;
use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// AdamW settings; defaults are the paper's β₁ 0.9, β₂ 0.95, weight decay 0.05 (ε 1e-8).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdamWConfig {
    /// Decay rate β₁ of the first-moment estimate (default 0.9).
    pub beta1: f64,
    /// Decay rate β₂ of the second-moment estimate (default 0.95).
    pub beta2: f64,
    /// ε added to the denominator √v̂ (default 1e-8).
    pub eps: f64,
    /// Decoupled weight decay per unit learning rate (default 0.05).
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        AdamWConfig {
            beta1: 0.9,
            beta2: 0.95,
            eps: 1e-8,
            weight_decay: 0.05,
        }
    }
}

/// AdamW as PyTorch's `torch.optim.AdamW` (decoupled decay on every parameter, bias-corrected
/// moments): `p ← p(1 − lr·wd)`, `m ← β₁m + (1−β₁)g`, `v ← β₂v + (1−β₂)g²`,
/// `p ← p − lr · (m/(1−β₁ᵗ)) / (√(v/(1−β₂ᵗ)) + ε)`.
pub struct AdamW {
    /// The optimizer's settings.
    pub cfg: AdamWConfig,
    /// Updates taken so far (t of the bias correction).
    pub updates: u64,
    /// The first moments m, by parameter name.
    first_moments: BTreeMap<String, Tensor>,
    /// The second moments v, by parameter name.
    second_moments: BTreeMap<String, Tensor>,
}

impl AdamW {
    /// Zero moments for `params`.
    pub fn new(cfg: AdamWConfig, params: &Params) -> Result<AdamW> {
        let mut m = BTreeMap::new();
        for (k, var) in &params.vars {
            m.insert(k.clone(), var.as_tensor().zeros_like()?);
        }
        Ok(AdamW {
            cfg,
            updates: 0,
            second_moments: m.clone(),
            first_moments: m,
        })
    }

    /// One update with learning rate `lr`; parameters without a gradient are left alone.
    pub fn step(&mut self, params: &Params, grads: &GradStore, lr: f64) -> Result<()> {
        self.updates += 1;
        let c = self.cfg;
        let bc1 = 1.0 - c.beta1.powi(self.updates as i32);
        let bc2 = 1.0 - c.beta2.powi(self.updates as i32);
        for (name, var) in &params.vars {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let (Some(m), Some(v)) = (
                self.first_moments.get_mut(name),
                self.second_moments.get_mut(name),
            ) else {
                continue;
            };
            // Gradients computed by `backward` carry their own op graph (which holds the step's
            // activations), and m, v would chain every step's graph to the next: detach them.
            let g = g.detach();
            *m = ((&*m * c.beta1)? + (&g * (1.0 - c.beta1))?)?.detach();
            *v = ((&*v * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?.detach();
            let update = (&*m / bc1)?.div(&((&*v / bc2)?.sqrt()? + c.eps)?)?;
            let p = var.as_tensor();
            let next = ((p * (1.0 - lr * c.weight_decay))? - (update * lr)?)?;
            var.set(&next)?;
        }
        Ok(())
    }

    /// Writes the moments (`m.NAME`, `v.NAME`) to `path`.
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut map = HashMap::new();
        for (k, t) in &self.first_moments {
            map.insert(format!("m.{k}"), t.clone());
        }
        for (k, t) in &self.second_moments {
            map.insert(format!("v.{k}"), t.clone());
        }
        candle_core::safetensors::save(&map, path)?;
        Ok(())
    }

    /// Reads moments written by [`AdamW::save`]; every parameter must have both, with its shape.
    pub fn load(
        path: &Path,
        cfg: AdamWConfig,
        updates: u64,
        params: &Params,
        device: &Device,
    ) -> Result<AdamW> {
        let mut map =
            candle_core::safetensors::load(path, device).map_err(|e| TrainError::Checkpoint {
                msg: format!("reading optimizer state ({e})"),
                path: path.into(),
            })?;
        let mut opt = AdamW {
            cfg,
            updates,
            first_moments: BTreeMap::new(),
            second_moments: BTreeMap::new(),
        };
        for (k, var) in &params.vars {
            for (prefix, dst) in [
                ("m", &mut opt.first_moments),
                ("v", &mut opt.second_moments),
            ] {
                let key = format!("{prefix}.{k}");
                let t = map
                    .remove(&key)
                    .filter(|t| t.dims() == var.dims())
                    .ok_or_else(|| TrainError::Checkpoint {
                        msg: format!("optimizer state lacks `{key}` of shape {:?}", var.dims()),
                        path: path.into(),
                    })?;
                dst.insert(k.clone(), t);
            }
        }
        Ok(opt)
    }
}

/// The learning rate of step `s` (0-based) of `total`: `peak·(s+1)/warmup` during the warm-up,
/// then `floor + (peak − floor)·½(1 + cos(π·p))` with p going 0 → 1 over the remaining steps and
/// `floor = 0.01·peak`.
pub fn learning_rate(s: u64, total: u64, warmup: u64, peak: f64) -> f64 {
    let floor = 0.01 * peak;
    if s < warmup {
        return peak * (s + 1) as f64 / warmup as f64;
    }
    let span = total.saturating_sub(warmup).saturating_sub(1).max(1);
    let p = ((s - warmup) as f64 / span as f64).min(1.0);
    floor + (peak - floor) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::PolicyConfig;
    use candle_core::Var;

    #[test]
    fn schedule_warms_up_then_decays_to_one_percent() {
        let lr = |s| learning_rate(s, 12, 2, 1e-3);
        assert_eq!((lr(0), lr(1)), (5e-4, 1e-3));
        assert!((lr(2) - 1e-3).abs() < 1e-15);
        assert!((lr(11) - 1e-5).abs() < 1e-15);
        // Half way through the cosine (p = 0.5): the mean of peak and floor.
        let mid = learning_rate(7, 13, 2, 1.0);
        assert!((mid - 0.505).abs() < 1e-12, "{mid}");
    }

    #[test]
    fn one_step_matches_hand_computed_adamw() -> Result<()> {
        // One scalar, p = 1, g = 2 (loss 2p), lr 0.1: decay 1·(1 − 0.1·0.05) = 0.995;
        // m̂ = 2, v̂ = 4, update 2/(2 + 1e-8); p = 0.995 − 0.1·0.999999995 = 0.8950000005.
        let x = Var::new(&[1.0f32], &Device::Cpu)?;
        let mut vars = BTreeMap::new();
        vars.insert("x".to_string(), x.clone());
        let params = Params { vars };
        let mut opt = AdamW::new(AdamWConfig::default(), &params)?;
        let loss = (x.as_tensor() * 2.0)?.sum_all()?;
        opt.step(&params, &loss.backward()?, 0.1)?;
        let p = x.as_tensor().to_vec1::<f32>()?[0];
        assert!((f64::from(p) - 0.895_000_000_5).abs() < 1e-7, "{p}");
        let _ = PolicyConfig::new(8, 8, 0, 1);
        Ok(())
    }
}

//! The reference policy: a small CNN image encoder, the robot state, a sinusoidal timestep
//! embedding and the noisy chunk, concatenated into an MLP that predicts ε (DDPM) or the velocity
//! U (flow matching) for every chunk position. The same network serves both views.
//!
//! Weights are initialised from the seeded ChaCha stream (PyTorch's default ranges:
//! U(±1/√fan_in) for weights and biases) and saved in PyTorch layout (conv `[out, in, kh, kw]`,
//! linear `[out, in]`) under PyTorch-style names, so `torch.load`-free safetensors readers and
//! PyTorch modules of the same shape can use them directly.

use crate::actions::ACTION_DIM;
use crate::conv::{Act, bias_act, conv2d};
use crate::error::{Result, TrainError};
use crate::rng::{self, rng_for};
use candle_core::{D, DType, Device, Tensor, Var};
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// Shapes of the reference policy.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct PolicyConfig {
    /// Input image size (the bank's).
    pub height: usize,
    /// Input image width, pixels (the bank's).
    pub width: usize,
    /// State size (0 when the bank has none).
    pub state_dim: usize,
    /// Chunk length T.
    pub horizon: usize,
    /// Channels of the three stride-2 convolutions (kernels 5, 3, 3).
    pub channels: [usize; 3],
    /// Width of the timestep embedding.
    pub time_dim: usize,
    /// Width of the MLP's two hidden layers.
    pub hidden: usize,
    /// How the last feature map becomes the image feature (checkpoints without it: average).
    #[serde(default)]
    pub pool: Pool,
    /// FiLM (Perez et al. 2018): each convolution's output is modulated, per channel, by
    /// `(1 + γ)·h + β` with `[γ, β]` a linear map of the (timestep embedding, state), so the
    /// visual features are conditioned on where in the denoising and where the robot is.
    /// Checkpoints without it: off.
    #[serde(default)]
    pub film: bool,
    /// Two coordinate channels (x, y in [−1, 1], pixel centres) appended to the input image
    /// (CoordConv, Liu et al. 2018). Checkpoints without it: off.
    #[serde(default)]
    pub coord_channels: bool,
    /// The view's validity mask as a fourth input channel (1 where the pixel holds a
    /// reprojected point; all 1 for an original view). Checkpoints without it: off.
    #[serde(default)]
    pub mask_channel: bool,
}

/// Pooling of the encoder's last feature map `[B, C, h, w]`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Pool {
    /// Global average pool → `[B, C]` (translation-invariant: where things are is mostly lost).
    #[default]
    Avg,
    /// Spatial softmax (Levine et al. 2016): per channel, a softmax over the h·w positions and
    /// the expected position `(x, y)` in [−1, 1] (x right, y down, pixel centres) → `[B, 2C]`,
    /// ordered `x_0, y_0, x_1, y_1, …`. Keeps where a feature fires.
    SpatialSoftmax,
}

crate::named_by_serde!(Pool => "pool");

impl Pool {
    /// Image features per channel.
    pub fn features_per_channel(self) -> usize {
        match self {
            Pool::Avg => 1,
            Pool::SpatialSoftmax => 2,
        }
    }
}

impl PolicyConfig {
    /// The defaults for a bank's sizes.
    pub fn new(height: usize, width: usize, state_dim: usize, horizon: usize) -> PolicyConfig {
        PolicyConfig {
            height,
            width,
            state_dim,
            horizon,
            channels: [16, 32, 64],
            time_dim: 64,
            hidden: 256,
            pool: Pool::Avg,
            film: false,
            coord_channels: false,
            mask_channel: false,
        }
    }

    /// Channels of the image the caller passes: RGB, plus the mask with `mask_channel`.
    pub fn image_channels(&self) -> usize {
        3 + usize::from(self.mask_channel)
    }

    /// Channels of the first convolution's input (the image plus the coordinate channels).
    pub fn input_channels(&self) -> usize {
        self.image_channels() + 2 * usize::from(self.coord_channels)
    }

    /// Every parameter: name and shape, in a fixed order.
    pub fn param_shapes(&self) -> Vec<(String, Vec<usize>)> {
        let [c1, c2, c3] = self.channels;
        let chunk = self.horizon * ACTION_DIM;
        let mlp_in = c3 * self.pool.features_per_channel() + self.time_dim + self.state_dim + chunk;
        let mut v = Vec::new();
        let mut add = |name: &str, w: Vec<usize>| {
            let out = w[0];
            v.push((format!("{name}.weight"), w));
            v.push((format!("{name}.bias"), vec![out]));
        };
        add("encoder.conv1", vec![c1, self.input_channels(), 5, 5]);
        add("encoder.conv2", vec![c2, c1, 3, 3]);
        add("encoder.conv3", vec![c3, c2, 3, 3]);
        add("time.fc", vec![self.time_dim, self.time_dim]);
        if self.film {
            let cond = self.time_dim + self.state_dim;
            for (k, c) in [c1, c2, c3].into_iter().enumerate() {
                add(&format!("film.conv{}", k + 1), vec![2 * c, cond]);
            }
        }
        add("head.fc1", vec![self.hidden, mlp_in]);
        add("head.fc2", vec![self.hidden, self.hidden]);
        add("head.fc3", vec![chunk, self.hidden]);
        v
    }
}

/// The trainable parameters, by name.
pub struct Params {
    /// Each parameter's variable, keyed by its PyTorch-style name.
    pub vars: BTreeMap<String, Var>,
}

impl Params {
    /// Seeded initialisation: U(±1/√fan_in), fan_in = in · kh · kw; FiLM layers start at zero.
    pub fn init(cfg: &PolicyConfig, seed: u64, device: &Device) -> Result<Params> {
        let mut vars = BTreeMap::new();
        for (idx, (name, shape)) in cfg.param_shapes().into_iter().enumerate() {
            let weight_shape = if name.ends_with(".bias") {
                None
            } else {
                Some(shape.clone())
            };
            let fan_in: usize = match &weight_shape {
                Some(w) => w[1..].iter().product(),
                None => cfg.param_shapes()[idx - 1].1[1..].iter().product(),
            };
            let bound = 1.0 / (fan_in as f64).sqrt();
            let mut r = rng_for(seed, rng::INIT, idx as u64);
            let n: usize = shape.iter().product();
            // FiLM starts as the identity (γ = β = 0: the plain network), as conditioning
            // layers usually are; its gradient is not zero, so it learns from the first step.
            let data: Vec<f32> = match name.starts_with("film.") {
                true => vec![0.0; n],
                false => (0..n)
                    .map(|_| r.random_range(-bound..bound) as f32)
                    .collect(),
            };
            vars.insert(
                name,
                Var::from_tensor(&Tensor::from_vec(data, shape, device)?)?,
            );
        }
        Ok(Params { vars })
    }

    fn get(&self, name: &str) -> Result<&Tensor> {
        self.vars
            .get(name)
            .map(Var::as_tensor)
            .ok_or_else(|| TrainError::Config(format!("model has no parameter `{name}`")))
    }

    /// Writes `model.safetensors`.
    pub fn save(&self, path: &Path) -> Result<()> {
        let map: HashMap<String, Tensor> = self
            .vars
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect();
        candle_core::safetensors::save(&map, path)?;
        Ok(())
    }

    /// Reads `model.safetensors`, checking every name and shape against `cfg`.
    pub fn load(path: &Path, cfg: &PolicyConfig, device: &Device) -> Result<Params> {
        let mut map =
            candle_core::safetensors::load(path, device).map_err(|e| TrainError::Checkpoint {
                msg: format!("reading weights ({e})"),
                path: path.into(),
            })?;
        let mut vars = BTreeMap::new();
        for (name, shape) in cfg.param_shapes() {
            let t = map.remove(&name).ok_or_else(|| TrainError::Checkpoint {
                msg: format!("weights lack `{name}`"),
                path: path.into(),
            })?;
            if t.dims() != shape.as_slice() || t.dtype() != DType::F32 {
                return Err(TrainError::Checkpoint {
                    msg: format!(
                        "`{name}` is {:?} {:?}, the model needs F32 {shape:?}",
                        t.dtype(),
                        t.dims()
                    ),
                    path: path.into(),
                });
            }
            vars.insert(name, Var::from_tensor(&t)?);
        }
        if let Some(extra) = map.keys().next() {
            return Err(TrainError::Checkpoint {
                msg: format!("unexpected tensor `{extra}`"),
                path: path.into(),
            });
        }
        Ok(Params { vars })
    }

    /// An independent copy (new variables holding the same values).
    pub fn deep_copy(&self) -> Result<Params> {
        let mut vars = BTreeMap::new();
        for (k, v) in &self.vars {
            vars.insert(
                k.clone(),
                Var::from_tensor(&v.as_tensor().detach().copy()?)?,
            );
        }
        Ok(Params { vars })
    }

    /// `self ← decay·self + (1 − decay)·other`, parameter by parameter (an EMA update).
    pub fn ema_update(&self, other: &Params, decay: f64) -> Result<()> {
        for (k, v) in &self.vars {
            let o = other.get(k)?.detach();
            let next =
                (v.as_tensor().detach().affine(decay, 0.0)? + o.affine(1.0 - decay, 0.0)?)?;
            v.set(&next)?;
        }
        Ok(())
    }

    /// Number of scalars.
    pub fn count(&self) -> usize {
        self.vars.values().map(|v| v.elem_count()).sum()
    }
}

/// The policy's forward pass: `image` `[B, C, H, W]` in [0, 1] (C = RGB, plus the validity
/// mask with `mask_channel`), `state` `[B, S]` (normalized; `None` when S = 0), `time` `[B]` in
/// [0, 1] (t/T for DDPM, τ for flow), `noisy` `[B, T, 8]` → `[B, T, 8]`.
pub fn forward(
    p: &Params,
    cfg: &PolicyConfig,
    image: &Tensor,
    state: Option<&Tensor>,
    time: &Tensor,
    noisy: &Tensor,
) -> Result<Tensor> {
    let b = noisy.dim(0)?;
    // `act(x·Wᵀ + b)`, the bias and activation fused (crate::conv::bias_act).
    let linear = |x: &Tensor, name: &str, act: Act| -> Result<Tensor> {
        let w = p.get(&format!("{name}.weight"))?;
        let bias = p.get(&format!("{name}.bias"))?;
        Ok(bias_act(&x.matmul(&w.t()?)?, bias, act)?)
    };
    let temb = linear(
        &timestep_embedding(time, cfg.time_dim)?,
        "time.fc",
        Act::Silu,
    )?;
    let cond = match state {
        Some(s) if cfg.film => Some(Tensor::cat(&[&temb, s], 1)?),
        _ if cfg.film => Some(temb.clone()),
        _ => None,
    };
    let conv = |x: &Tensor, k: usize, stride: usize, pad: usize| -> Result<Tensor> {
        let name = format!("encoder.conv{k}");
        let w = p.get(&format!("{name}.weight"))?;
        let bias = p.get(&format!("{name}.bias"))?;
        let h = conv2d(x, w, pad, stride)?;
        Ok(match &cond {
            Some(c) => {
                let h = bias_act(&h, bias, Act::Identity)?;
                let gb = linear(c, &format!("film.conv{k}"), Act::Identity)?;
                let ch = h.dim(1)?;
                let gamma = gb.narrow(1, 0, ch)?.reshape((b, ch, 1, 1))?;
                let beta = gb.narrow(1, ch, ch)?.reshape((b, ch, 1, 1))?;
                (h.broadcast_mul(&(gamma + 1.0)?)?)
                    .broadcast_add(&beta)?
                    .silu()?
            }
            None => bias_act(&h, bias, Act::Silu)?,
        })
    };
    let mut x = image.affine(2.0, -1.0)?;
    if cfg.coord_channels {
        let (_, _, h, w) = x.dims4()?;
        x = Tensor::cat(&[&x, &coord_planes(b, h, w, x.device())?], 1)?;
    }
    let x = conv(&x, 1, 2, 2)?;
    let x = conv(&x, 2, 2, 1)?;
    let x = conv(&x, 3, 2, 1)?;
    let img = match cfg.pool {
        Pool::Avg => x.mean(D::Minus1)?.mean(D::Minus1)?, // global average pool → [B, C]
        Pool::SpatialSoftmax => spatial_softmax(&x)?,
    };
    let mut parts = vec![img, temb];
    if let Some(s) = state {
        parts.push(s.clone());
    }
    parts.push(noisy.reshape((b, ()))?);
    let h = Tensor::cat(&parts, 1)?;
    let h = linear(&h, "head.fc1", Act::Silu)?;
    let h = linear(&h, "head.fc2", Act::Silu)?;
    Ok(linear(&h, "head.fc3", Act::Identity)?.reshape((b, cfg.horizon, ACTION_DIM))?)
}

/// The coordinate channels `[B, 2, h, w]`: x then y, each in [−1, 1] at pixel centres
/// (−1 and 1 at the first and last pixel), as [`spatial_softmax`]'s grid.
pub fn coord_planes(b: usize, h: usize, w: usize, dev: &Device) -> Result<Tensor> {
    let coord = |i: usize, n: usize| {
        if n > 1 {
            (2.0 * i as f64 / (n - 1) as f64 - 1.0) as f32
        } else {
            0.0
        }
    };
    let mut v = Vec::with_capacity(2 * h * w);
    v.extend((0..h * w).map(|p| coord(p % w, w)));
    v.extend((0..h * w).map(|p| coord(p / w, h)));
    let one = Tensor::from_vec(v, (1, 2, h, w), dev)?;
    Ok(one.broadcast_as((b, 2, h, w))?.contiguous()?)
}

/// Spatial softmax of `x` `[B, C, h, w]` → `[B, 2C]` (see [`Pool::SpatialSoftmax`]).
pub fn spatial_softmax(x: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let coord = |i: usize, n: usize| {
        if n > 1 {
            (2.0 * i as f64 / (n - 1) as f64 - 1.0) as f32
        } else {
            0.0
        }
    };
    let grid: Vec<f32> = (0..h * w)
        .flat_map(|p| [coord(p % w, w), coord(p / w, h)])
        .collect();
    let grid = Tensor::from_vec(grid, (h * w, 2), x.device())?;
    // `softmax` is built from differentiable ops (`softmax_last_dim` has no backward).
    let attn = candle_nn::ops::softmax(&x.reshape((b, c, h * w))?, D::Minus1)?;
    Ok(attn.broadcast_matmul(&grid)?.reshape((b, 2 * c))?)
}

/// Sinusoidal embedding of `1000 · time`: `[sin(s·f_k), cos(s·f_k)]`, f_k = 10000^(−k/(dim/2)).
pub fn timestep_embedding(time: &Tensor, dim: usize) -> Result<Tensor> {
    let half = dim / 2;
    let freqs: Vec<f32> = (0..half)
        .map(|k| (-(k as f64) / half as f64 * 10000f64.ln()).exp() as f32)
        .collect();
    let freqs = Tensor::from_vec(freqs, (1, half), time.device())?;
    let s = time
        .to_dtype(DType::F32)?
        .affine(1000.0, 0.0)?
        .unsqueeze(1)?
        .broadcast_mul(&freqs)?;
    Ok(Tensor::cat(&[s.sin()?, s.cos()?], 1)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ema_update_equals_its_closed_form_on_a_toy() -> Result<()> {
        // θ_n = n (a parameter that counts steps); with DP's schedule the EMA after N updates is
        // Σ_n θ_n (1 − d_n) Π_{m>n} d_m, computed here in f64 and compared.
        let cfg = PolicyConfig::new(8, 8, 0, 1);
        let dev = Device::Cpu;
        let params = Params::init(&cfg, 0, &dev)?;
        let ema = params.deep_copy()?;
        let ecfg = crate::recipe::EmaConfig::default();
        let name = "time.fc.bias";
        let start = f64::from(params.get(name)?.to_vec1::<f32>()?[0]);
        let mut want = start;
        for n in 1..=20u64 {
            let v = params.vars[name]
                .as_tensor()
                .ones_like()?
                .affine(n as f64, 0.0)?;
            params.vars[name].set(&v)?;
            let d = ecfg.decay(n);
            ema.ema_update(&params, d)?;
            want = d * want + (1.0 - d) * n as f64;
        }
        let got = f64::from(ema.get(name)?.to_vec1::<f32>()?[0]);
        assert!((got - want).abs() < 1e-4, "{got} vs {want}");
        // The first update copies (decay 0), so the start value is forgotten.
        assert!((want - start).abs() > 1.0);
        Ok(())
    }

    #[test]
    fn spatial_softmax_finds_a_peak() -> Result<()> {
        // One channel, 3 rows x 5 columns, a sharp peak at column 3, row 2 → x = 0.5, y = 1.
        let mut v = vec![0f32; 15];
        v[2 * 5 + 3] = 50.0;
        let x = Tensor::from_vec(v, (1, 1, 3, 5), &Device::Cpu)?;
        let out = spatial_softmax(&x)?.flatten_all()?.to_vec1::<f32>()?;
        assert!(
            (out[0] - 0.5).abs() < 1e-4 && (out[1] - 1.0).abs() < 1e-4,
            "{out:?}"
        );
        Ok(())
    }

    #[test]
    fn film_coords_and_mask_change_the_shapes_and_the_output() -> Result<()> {
        let dev = Device::Cpu;
        let base = PolicyConfig::new(8, 12, 3, 2);
        let full = PolicyConfig {
            film: true,
            coord_channels: true,
            mask_channel: true,
            ..base.clone()
        };
        let shape = |c: &PolicyConfig, n: &str| {
            c.param_shapes()
                .into_iter()
                .find(|(k, _)| k == n)
                .map(|(_, s)| s)
        };
        assert_eq!(
            shape(&full, "encoder.conv1.weight"),
            Some(vec![16, 6, 5, 5])
        );
        assert_eq!(shape(&full, "film.conv3.weight"), Some(vec![128, 64 + 3]));
        assert_eq!(shape(&base, "film.conv1.weight"), None);
        let params = Params::init(&full, 1, &dev)?;
        // FiLM starts as the identity.
        for (name, v) in &params.vars {
            let max = v.as_tensor().abs()?.max_all()?.to_scalar::<f32>()?;
            let film = name.starts_with("film.");
            assert!(if film { max == 0.0 } else { max > 0.0 }, "{name}: {max}");
        }
        let image = Tensor::rand(0f32, 1f32, (2, 4, 8, 12), &dev)?;
        let state = Tensor::rand(-1f32, 1f32, (2, 3), &dev)?;
        let noisy = Tensor::rand(-1f32, 1f32, (2, 2, 8), &dev)?;
        let t = |v: f32| Tensor::from_vec(vec![v; 2], 2, &dev);
        let a = forward(&params, &full, &image, Some(&state), &t(0.1)?, &noisy)?;
        assert_eq!(a.dims(), &[2, 2, 8]);
        let b = forward(&params, &full, &image, Some(&state), &t(0.9)?, &noisy)?;
        let diff = (a - b)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(diff > 0.0);
        // The mask channel matters.
        let masked = image.narrow(1, 0, 3)?;
        let zeros = Tensor::zeros((2, 1, 8, 12), DType::F32, &dev)?;
        let no_mask = Tensor::cat(&[&masked, &zeros], 1)?;
        let c = forward(&params, &full, &no_mask, Some(&state), &t(0.1)?, &noisy)?;
        let d = forward(&params, &full, &image, Some(&state), &t(0.1)?, &noisy)?;
        assert!((c - d)?.abs()?.max_all()?.to_scalar::<f32>()? > 0.0);
        let planes = coord_planes(1, 2, 3, &dev)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        assert_eq!(
            planes,
            vec![
                -1.0, 0.0, 1.0, -1.0, 0.0, 1.0, -1.0, -1.0, -1.0, 1.0, 1.0, 1.0
            ]
        );
        Ok(())
    }

    #[test]
    fn spatial_softmax_policy_has_twice_the_image_features() {
        let cfg = PolicyConfig {
            pool: Pool::SpatialSoftmax,
            ..PolicyConfig::new(24, 32, 8, 4)
        };
        let avg = PolicyConfig::new(24, 32, 8, 4);
        let fc1 = |c: &PolicyConfig| {
            c.param_shapes()
                .into_iter()
                .find(|(n, _)| n == "head.fc1.weight")
                .map(|(_, s)| s[1])
        };
        assert_eq!(fc1(&cfg), fc1(&avg).map(|n| n + 64));
    }
}

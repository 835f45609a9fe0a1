//! The OC-VLA++ training objectives: clean-action recovery for diffusion and flow matching,
//! the smooth-L1 ρ_β, the cross-view action-equivariance loss and the masked generative MSE.

use crate::acos::acos;
use candle_core::{D, DType, Result, Tensor};
use serde::{Deserialize, Serialize};

/// |⟨q, q′⟩| is clipped to [0, 1 − DOT_CLIP_EPS] before acos: d acos/dx = −1/√(1−x²) is infinite
/// at 1, and identical or nearly identical f32 quaternions round to |dot| = 1 (or above). In f32
/// the bound is 1 − 2⁻²³ = 0.99999988, a floor of θ = 2·acos(0.99999988) ≈ 9.77e-4 rad (0.056°)
/// whose clipped gradient is zero.
pub const DOT_CLIP_EPS: f64 = 1e-7;

/// Weights (λ), smooth-L1 widths (β) and caps (κ) of the equivariance loss; the defaults are
/// the paper's: λ_p 1.0, λ_R 0.2, λ_g 0.1, β_p 0.01 m, β_R 0.05 rad, β_g 1.0, κ_p 0.5, κ_R 0.5.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EquivarianceConfig {
    /// Weight λ_p of the translation term.
    pub lambda_p: f64,
    /// Weight λ_R of the rotation term.
    pub lambda_r: f64,
    /// Weight λ_g of the gripper term.
    pub lambda_g: f64,
    /// Smooth-L1 width β_p of the translation term, metres.
    pub beta_p: f64,
    /// Smooth-L1 width β_R of the rotation term, radians.
    pub beta_r: f64,
    /// Smooth-L1 width β_g of the gripper term (gripper units).
    pub beta_g: f64,
    /// Cap κ_p on the per-position translation term d_p.
    pub kappa_p: f64,
    /// Cap κ_R on the per-position rotation term d_R.
    pub kappa_r: f64,
}

impl Default for EquivarianceConfig {
    fn default() -> Self {
        EquivarianceConfig {
            lambda_p: 1.0,
            lambda_r: 0.2,
            lambda_g: 0.1,
            beta_p: 0.01,
            beta_r: 0.05,
            beta_g: 1.0,
            kappa_p: 0.5,
            kappa_r: 0.5,
        }
    }
}

/// The three averaged components of the equivariance loss (each already weighted by its λ) and
/// their sum, all scalars: `total = p + r + g`.
#[derive(Clone, Debug)]
pub struct EquivarianceTerms {
    /// `p + r + g`.
    pub total: Tensor,
    /// Translation term, λ_p-weighted.
    pub p: Tensor,
    /// Rotation term, λ_R-weighted.
    pub r: Tensor,
    /// Gripper term, λ_g-weighted.
    pub g: Tensor,
}

/// Element-wise smooth-L1 with width β, as PyTorch's `smooth_l1_loss(beta=β, reduction='none')`:
/// `0.5·x²/β` where |x| < β, else `|x| − 0.5·β`. β must be > 0.
pub fn smooth_l1(x: &Tensor, beta: f64) -> Result<Tensor> {
    let ax = x.abs()?;
    let quad = x.sqr()?.affine(0.5 / beta, 0.0)?;
    let lin = ax.affine(1.0, -0.5 * beta)?;
    ax.lt(beta)?.where_cond(&quad, &lin)
}

/// L_eq over robot-frame, un-normalized chunks `[B, T, 8]` (f32; quaternions may be non-unit and
/// are normalized here) with `valid` `[B, T]` of 0/1. Gradients reach only `a_robot_synth`: the
/// stop-gradient on `a_robot_orig` happens inside. Returns a scalar (0 when nothing is valid).
pub fn equivariance_loss(
    a_robot_orig: &Tensor,
    a_robot_synth: &Tensor,
    valid: &Tensor,
    cfg: &EquivarianceConfig,
) -> Result<Tensor> {
    Ok(equivariance_terms(a_robot_orig, a_robot_synth, valid, cfg)?.total)
}

/// [`equivariance_loss`] with its components, for logging.
pub fn equivariance_terms(
    a_robot_orig: &Tensor,
    a_robot_synth: &Tensor,
    valid: &Tensor,
    cfg: &EquivarianceConfig,
) -> Result<EquivarianceTerms> {
    equivariance_terms_weighted(a_robot_orig, a_robot_synth, valid, cfg, None, None)
}

/// [`equivariance_terms`] with a per-sample weight `w` `[B]` on every position of sample b
/// (the average still divides by the number of valid positions, so weights below 1 shrink the
/// loss rather than being renormalized away) and an optional cap κ_g on the per-position
/// gripper term, as κ_p and κ_R cap theirs. `None`, `None` is the paper's loss.
pub fn equivariance_terms_weighted(
    a_robot_orig: &Tensor,
    a_robot_synth: &Tensor,
    valid: &Tensor,
    cfg: &EquivarianceConfig,
    sample_weights: Option<&Tensor>,
    gripper_cap: Option<f64>,
) -> Result<EquivarianceTerms> {
    let orig = a_robot_orig.detach();
    let synth = a_robot_synth;
    let (b, t, d) = synth.dims3()?;
    if orig.dims() != synth.dims() || d != crate::actions::ACTION_DIM || valid.dims() != [b, t] {
        return Err(candle_core::Error::Msg(format!(
            "equivariance_loss: chunks {:?} and {:?} must be [B, T, 8] and valid {:?} [B, T]",
            orig.dims(),
            synth.dims(),
            valid.dims()
        )));
    }
    let valid = valid.to_dtype(synth.dtype())?;
    // Translation: mean over x, y, z of ρ_βp, capped at κ_p.
    let dp = (orig.narrow(2, 0, 3)? - synth.narrow(2, 0, 3)?)?;
    let dp = smooth_l1(&dp, cfg.beta_p)?
        .mean(D::Minus1)?
        .minimum(cfg.kappa_p)?;
    // Rotation: geodesic angle of the normalized quaternions, ρ_βR, capped at κ_R.
    let qo = unit_quat(&orig.narrow(2, 3, 4)?)?;
    let qs = unit_quat(&synth.narrow(2, 3, 4)?)?;
    let dot = qo.mul(&qs)?.sum(D::Minus1)?.abs()?;
    let dot = dot.clamp(0.0, 1.0 - DOT_CLIP_EPS)?;
    let theta = acos(&dot)?.affine(2.0, 0.0)?;
    let dr = smooth_l1(&theta, cfg.beta_r)?.minimum(cfg.kappa_r)?;
    // Gripper.
    let dg = (orig.narrow(2, 7, 1)? - synth.narrow(2, 7, 1)?)?.squeeze(2)?;
    let dg = smooth_l1(&dg, cfg.beta_g)?;
    let dg = match gripper_cap {
        Some(cap) => dg.minimum(cap)?,
        None => dg,
    };
    let count = valid.sum_all()?.maximum(1.0)?;
    let weighted = match sample_weights {
        Some(w) => valid.broadcast_mul(&w.to_dtype(valid.dtype())?.reshape((b, 1))?)?,
        None => valid.clone(),
    };
    let avg = |x: &Tensor, w: f64| -> Result<Tensor> {
        x.mul(&weighted)?.sum_all()?.div(&count)?.affine(w, 0.0)
    };
    let p = avg(&dp, cfg.lambda_p)?;
    let r = avg(&dr, cfg.lambda_r)?;
    let g = avg(&dg, cfg.lambda_g)?;
    let total = ((&p + &r)? + &g)?;
    Ok(EquivarianceTerms { total, p, r, g })
}

/// `q / max(‖q‖, 1e-12)` along the last axis (the floor keeps a zero quaternion finite).
pub fn unit_quat(q: &Tensor) -> Result<Tensor> {
    let n = q.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?.maximum(1e-12)?;
    q.broadcast_div(&n)
}

/// Reshapes per-sample coefficients `[B]` to broadcast against `[B, ...]`.
fn per_sample(c: &Tensor, x: &Tensor) -> Result<Tensor> {
    let mut shape = vec![1usize; x.rank()];
    shape[0] = c.elem_count();
    c.to_dtype(x.dtype())?.reshape(shape)
}

/// Diffusion recovery `Â = (x_τ − σ_τ ε̂) / α_τ` with per-sample `alpha`, `sigma` `[B]`.
pub fn recover_clean_ddpm(
    x_t: &Tensor,
    eps_hat: &Tensor,
    alpha: &Tensor,
    sigma: &Tensor,
) -> Result<Tensor> {
    let a = per_sample(alpha, x_t)?;
    let s = per_sample(sigma, x_t)?;
    x_t.sub(&eps_hat.broadcast_mul(&s)?)?.broadcast_div(&a)
}

/// Flow-matching recovery `Â = x_τ + (1 − τ) Û` with per-sample `tau` `[B]`.
pub fn recover_clean_flow(x_t: &Tensor, u_hat: &Tensor, tau: &Tensor) -> Result<Tensor> {
    let one_minus = per_sample(tau, x_t)?.neg()?.affine(1.0, 1.0)?;
    x_t.add(&u_hat.broadcast_mul(&one_minus)?)
}

/// Diffusion forward process `x_τ = α_τ A + σ_τ ε`.
pub fn noise_ddpm(a: &Tensor, eps: &Tensor, alpha: &Tensor, sigma: &Tensor) -> Result<Tensor> {
    a.broadcast_mul(&per_sample(alpha, a)?)?
        .add(&eps.broadcast_mul(&per_sample(sigma, a)?)?)
}

/// Flow-matching path `x_τ = (1 − τ) Z + τ A`; the target velocity is `U = A − Z`.
pub fn noise_flow(a: &Tensor, z: &Tensor, tau: &Tensor) -> Result<Tensor> {
    let t = per_sample(tau, a)?;
    let one_minus = t.neg()?.affine(1.0, 1.0)?;
    z.broadcast_mul(&one_minus)?.add(&a.broadcast_mul(&t)?)
}

/// Masked MSE: mean over the last axis of `(pred − target)²`, averaged over valid positions
/// (`valid` `[B, T]` of 0/1; 0 when nothing is valid).
pub fn masked_mse(pred: &Tensor, target: &Tensor, valid: &Tensor) -> Result<Tensor> {
    let valid = valid.to_dtype(pred.dtype())?;
    let per_pos = (pred - target)?.sqr()?.mean(D::Minus1)?;
    let count = valid.sum_all()?.maximum(1.0)?;
    per_pos.mul(&valid)?.sum_all()?.div(&count)
}

/// A tensor's scalar value as f64 (for logs and tests).
pub fn scalar(x: &Tensor) -> Result<f64> {
    x.to_dtype(DType::F64)?.to_scalar::<f64>()
}

#[cfg(test)]
#[path = "objectives_tests.rs"]
mod tests;

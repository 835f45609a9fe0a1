//! `acos` for candle 0.11, which has none: a [`CustomOp1`] on the CPU with its backward
//! `d acos(x)/dx = −1/√(1 − x²)`, and on other devices a polynomial built from ops that
//! candle differentiates itself (Abramowitz & Stegun 4.4.46, |error| ≤ 2e-8 on [0, 1]).
//!
//! Inputs must lie in [−1, 1]; the equivariance loss clips to [0, 1 − 1e-7] first, which keeps
//! both the value and the gradient finite (the gradient is infinite at |x| = 1).

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};

struct Acos;

impl CustomOp1 for Acos {
    fn name(&self) -> &'static str {
        "acos"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        use candle_core::backend::BackendStorage;
        use candle_core::cpu_backend::unary_map;
        let out = match storage {
            CpuStorage::F32(v) => CpuStorage::F32(unary_map(v, layout, f32::acos)),
            CpuStorage::F64(v) => CpuStorage::F64(unary_map(v, layout, f64::acos)),
            other => {
                return Err(candle_core::Error::UnsupportedDTypeForOp(
                    other.dtype(),
                    "acos",
                ));
            }
        };
        Ok((out, layout.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        // −g / √(1 − x²)
        let denom = arg.sqr()?.neg()?.affine(1.0, 1.0)?.sqrt()?;
        Ok(Some(grad_res.neg()?.div(&denom)?))
    }
}

/// Element-wise arc cosine (radians) of values in [−1, 1], differentiable.
pub fn acos(x: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() {
        x.apply_op1(Acos)
    } else {
        acos_poly(x)
    }
}

/// A&S 4.4.46: `acos(x) = √(1 − x)·Σ a_k x^k` for x in [0, 1]; `acos(−x) = π − acos(x)`.
pub fn acos_poly(x: &Tensor) -> Result<Tensor> {
    const A: [f64; 8] = [
        1.570_796_305_0,
        -0.214_598_801_6,
        0.088_978_987_4,
        -0.050_174_304_6,
        0.030_891_881_0,
        -0.017_088_125_6,
        0.006_670_090_1,
        -0.001_262_491_1,
    ];
    let ax = x.abs()?;
    let mut poly = (ax.ones_like()? * A[7])?;
    for &a in A[..7].iter().rev() {
        poly = poly.mul(&ax)?.affine(1.0, a)?;
    }
    let pos = ax.neg()?.affine(1.0, 1.0)?.sqrt()?.mul(&poly)?;
    let neg = pos.neg()?.affine(1.0, std::f64::consts::PI)?;
    x.ge(0.0)?.where_cond(&pos, &neg)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    #[test]
    fn forward_matches_std() -> Result<()> {
        let xs: Vec<f64> = (0..=40).map(|i| -1.0 + i as f64 * 0.05).collect();
        let t = Tensor::new(xs.as_slice(), &Device::Cpu)?;
        let op = acos(&t)?.to_vec1::<f64>()?;
        let poly = acos_poly(&t)?.to_vec1::<f64>()?;
        for ((x, a), p) in xs.iter().zip(&op).zip(&poly) {
            assert_eq!(*a, x.acos());
            assert!(
                (p - x.acos()).abs() < 3e-8,
                "poly at {x}: {p} vs {}",
                x.acos()
            );
        }
        let t32 = t.to_dtype(DType::F32)?;
        assert_eq!(acos(&t32)?.dtype(), DType::F32);
        Ok(())
    }

    #[test]
    fn backward_matches_finite_differences() -> Result<()> {
        // Central differences of std's acos, h = 1e-6, against the op's gradient (f64), and
        // the closed form −1/√(1−x²) at x = 0.5: −1/√0.75 = −1.1547005383792515.
        let xs = [-0.9, -0.5, 0.0, 0.3, 0.5, 0.99, 1.0 - 1e-7];
        let v = Var::new(&xs[..], &Device::Cpu)?;
        for (f, tol) in [
            (acos as fn(&Tensor) -> Result<Tensor>, 1e-6),
            (acos_poly, 2e-5),
        ] {
            let y = f(v.as_tensor())?.sum_all()?;
            let g = y.backward()?;
            let grad = g
                .get(v.as_tensor())
                .map(|t| t.to_vec1::<f64>())
                .transpose()?;
            let grad = grad.unwrap_or_default();
            for (x, gx) in xs.iter().zip(&grad) {
                let h = 1e-6f64.min((1.0 - x) / 1000.0);
                let (xp, xm) = (x + h, x - h);
                let fd = (xp.acos() - xm.acos()) / (xp - xm);
                assert!(
                    (gx - fd).abs() <= tol * fd.abs().max(1.0),
                    "x={x}: {gx} vs {fd}"
                );
            }
            assert!((grad[4] + 1.154_700_538_379_251_5).abs() < tol);
        }
        Ok(())
    }
}

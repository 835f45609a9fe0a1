//! Convolution as im2col + one batched matmul, for the CPU: candle 0.11's CPU `conv2d` runs at
//! a few GFLOP/s at the reference policy's shapes and its backward (through
//! `conv_transpose2d`) costs ~5× its forward (`examples/step_profile.rs`, docs/PERFORMANCE.md).
//! Here [`Im2col`] is a [`CustomOp1`] that unfolds the padded input into columns
//! `[B·oh·ow, C·k·k]` in one pass, its backward [`Col2im`] folds column gradients back (a
//! scatter-add), and the arithmetic is candle's matmul (gemm), forward and backward. Both
//! unfold image by image on rayon's pool. Equal to
//! `conv2d` within f32 rounding (tested, values and gradients).

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Geometry of one convolution's unfolding.
#[derive(Clone, Copy, Debug)]
struct Geometry {
    c: usize,
    h: usize,
    w: usize,
    k: usize,
    pad: usize,
    stride: usize,
    oh: usize,
    ow: usize,
}

impl Geometry {
    /// Calls `f(input offset within a [C, H, W] image, column offset within [oh·ow, C·k·k])`
    /// for every tap that lands inside the (unpadded) image: output pixel by output pixel, its
    /// C·k·k taps contiguous (the rows of one matmul operand).
    #[inline]
    fn for_each_tap(&self, mut f: impl FnMut(usize, usize)) {
        let Geometry {
            c,
            h,
            w,
            k,
            pad,
            stride,
            oh,
            ow,
        } = *self;
        let taps = c * k * k;
        for oy in 0..oh {
            for ox in 0..ow {
                let base = (oy * ow + ox) * taps;
                for ky in 0..k {
                    let iy = (oy * stride + ky) as isize - pad as isize;
                    if iy < 0 || iy >= h as isize {
                        continue;
                    }
                    for kx in 0..k {
                        let ix = (ox * stride + kx) as isize - pad as isize;
                        if ix < 0 || ix >= w as isize {
                            continue;
                        }
                        let pix = iy as usize * w + ix as usize;
                        for ci in 0..c {
                            f(ci * h * w + pix, base + (ci * k + ky) * k + kx);
                        }
                    }
                }
            }
        }
    }
}

fn f32_contiguous<'a>(
    storage: &'a CpuStorage,
    layout: &Layout,
    op: &'static str,
) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = storage else {
        return Err(candle_core::Error::Msg(format!("{op}: f32 only")));
    };
    match layout.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => Err(candle_core::Error::Msg(format!(
            "{op}: contiguous input only"
        ))),
    }
}

/// `[B, C, H, W]` → columns `[B·oh·ow, C·k·k]` (zero where a tap falls in the padding).
struct Im2col(Geometry);

impl CustomOp1 for Im2col {
    fn name(&self) -> &'static str {
        "im2col"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = self.0;
        let x = f32_contiguous(storage, layout, "im2col")?;
        let b = layout.shape().dims()[0];
        let (img, col) = (g.c * g.h * g.w, g.c * g.k * g.k * g.oh * g.ow);
        let mut out = vec![0f32; b * col];
        x.par_chunks_exact(img)
            .zip(out.par_chunks_exact_mut(col))
            .for_each(|(xi, oi)| g.for_each_tap(|i, o| oi[o] = xi[i]));
        let shape = Shape::from((b * g.oh * g.ow, g.c * g.k * g.k));
        Ok((CpuStorage::F32(out), shape))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(
            grad_res.contiguous()?.apply_op1_no_bwd(&Col2im(self.0))?,
        ))
    }
}

/// The adjoint of [`Im2col`]: columns `[B·oh·ow, C·k·k]` → `[B, C, H, W]`, summing taps.
struct Col2im(Geometry);

impl CustomOp1 for Col2im {
    fn name(&self) -> &'static str {
        "col2im"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = self.0;
        let cols = f32_contiguous(storage, layout, "col2im")?;
        let (img, col) = (g.c * g.h * g.w, g.c * g.k * g.k * g.oh * g.ow);
        let b = layout.shape().elem_count() / col.max(1);
        let mut out = vec![0f32; b * img];
        cols.par_chunks_exact(col)
            .zip(out.par_chunks_exact_mut(img))
            .for_each(|(ci, oi)| g.for_each_tap(|i, o| oi[i] += ci[o]));
        Ok((CpuStorage::F32(out), Shape::from((b, g.c, g.h, g.w))))
    }
}

/// `x` `[B, C, H, W]` ⊛ `w` `[O, C, k, k]`, zero padding `pad`, stride `stride` (square
/// kernels, no dilation or groups), as im2col + batched matmul on the CPU (f32), `conv2d`
/// elsewhere. Differentiable in both arguments.
pub fn conv2d(x: &Tensor, w: &Tensor, pad: usize, stride: usize) -> Result<Tensor> {
    let (b, c, h, wd) = x.dims4()?;
    let (o, wc, k, k2) = w.dims4()?;
    if !x.device().is_cpu() || x.dtype() != candle_core::DType::F32 || wc != c || k != k2 {
        return x.conv2d(w, pad, stride, 1, 1);
    }
    let (oh, ow) = (
        (h + 2 * pad - k) / stride + 1,
        (wd + 2 * pad - k) / stride + 1,
    );
    let g = Geometry {
        c,
        h,
        w: wd,
        k,
        pad,
        stride,
        oh,
        ow,
    };
    // One matmul [B·oh·ow, C·k·k] × [C·k·k, O], then back to channels-first.
    let col = x.contiguous()?.apply_op1(Im2col(g))?;
    let w2 = w.reshape((o, c * k * k))?.t()?;
    col.matmul(&w2)?
        .reshape((b, oh * ow, o))?
        .transpose(1, 2)?
        .reshape((b, o, oh, ow))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn equals_candle_conv2d_with_its_gradients() -> Result<()> {
        let dev = Device::Cpu;
        for (c, o, k, pad, stride, h, w) in [
            (5, 16, 5, 2, 2, 12, 16),
            (16, 8, 3, 1, 2, 6, 8),
            (3, 4, 3, 1, 2, 7, 9),
            (2, 3, 3, 0, 1, 5, 6),
        ] {
            let x = Var::from_tensor(&Tensor::rand(-1f32, 1f32, (2, c, h, w), &dev)?)?;
            let wt = Var::from_tensor(&Tensor::rand(-0.5f32, 0.5f32, (o, c, k, k), &dev)?)?;
            let a = x.as_tensor().conv2d(wt.as_tensor(), pad, stride, 1, 1)?;
            let b = conv2d(x.as_tensor(), wt.as_tensor(), pad, stride)?;
            assert_eq!(a.dims(), b.dims());
            let close = |p: &Tensor, q: &Tensor| -> Result<f32> {
                (p - q)?.abs()?.max_all()?.to_scalar::<f32>()
            };
            assert!(close(&a, &b)? < 1e-4, "forward {c} {o} {k}");
            let r = Tensor::rand(-1f32, 1f32, a.dims(), &dev)?;
            let ga = (a * &r)?.sum_all()?.backward()?;
            let gb = (b * &r)?.sum_all()?.backward()?;
            for v in [&x, &wt] {
                let (p, q) = (ga.get(v).expect("grad"), gb.get(v).expect("grad"));
                assert!(close(p, q)? < 1e-3, "gradient {c} {o} {k}");
            }
        }
        Ok(())
    }
}

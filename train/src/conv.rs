//! Convolution and its bias + activation as CPU custom ops, for the reference policy's shapes:
//! candle 0.11's CPU `conv2d` runs at a few GFLOP/s there and its backward (through
//! `conv_transpose2d`) costs ~5× its forward; its broadcast bias add, SiLU and their backward
//! passes are several single-threaded element-wise passes each (`examples/step_profile.rs`,
//! docs/PERFORMANCE.md).
//!
//! - [`conv2d`]: [`Im2col`] unfolds the batch into columns `[C·k·k, B·oh·ow]` (row by row on
//!   rayon's pool), one matmul `[O, C·k·k] × [C·k·k, B·oh·ow]` (candle's gemm) gives the output,
//!   and [`Conv`], one node of the graph, returns it as `[B, O, oh, ow]` with a hand-written
//!   backward: one matmul for the weights and, only for an input that needs a gradient (never
//!   the image), one for the columns and [`Col2im`], the adjoint fold (a scatter-add).
//! - [`bias_act`]: `act(z + b)` with a per-channel bias, forward in one pass and backward in one
//!   pass ([`BiasActGrad`]) plus a sum for the bias.
//!
//! Both equal candle's own ops within f32 rounding (tested, values and gradients).

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Geometry of one convolution's unfolding.
#[derive(Clone, Copy, Debug)]
struct Geometry {
    /// Input channels C.
    channels: usize,
    /// Input height H.
    height: usize,
    /// Input width W.
    width: usize,
    /// Kernel side k (square kernels).
    kernel: usize,
    /// Zero padding on every side.
    pad: usize,
    stride: usize,
    /// Output height oh.
    oh: usize,
    /// Output width ow.
    ow: usize,
}

impl Geometry {
    /// Elements of one image `[C, H, W]`.
    fn image_len(&self) -> usize {
        self.channels * self.height * self.width
    }

    /// Rows of the columns: one per (channel, tap), `C·k·k`.
    fn rows(&self) -> usize {
        self.channels * self.kernel * self.kernel
    }

    /// Output pixels of one image, `oh·ow`.
    fn pixels(&self) -> usize {
        self.oh * self.ow
    }

    /// Row `r` as (channel, ky, kx).
    fn tap(&self, r: usize) -> (usize, usize, usize) {
        (
            r / (self.kernel * self.kernel),
            (r / self.kernel) % self.kernel,
            r % self.kernel,
        )
    }

    /// The output columns `ox` whose tap `kx` lands inside the image, as a range.
    fn valid_ox(&self, kx: usize) -> std::ops::Range<usize> {
        // ix = ox·stride + kx − pad ∈ [0, w)
        let lo = self.pad.saturating_sub(kx).div_ceil(self.stride);
        let hi = (self.width + self.pad)
            .checked_sub(kx)
            .map_or(0, |v| v.div_ceil(self.stride))
            .min(self.ow);
        lo.min(hi)..hi
    }

    /// Where output row `oy`'s tap row `ky` of channel `ci` starts in an image `[C, H, W]`, or
    /// `None` when it falls in the padding.
    fn input_row(&self, ci: usize, ky: usize, oy: usize) -> Option<usize> {
        let iy = (oy * self.stride + ky).checked_sub(self.pad)?;
        (iy < self.height).then(|| (ci * self.height + iy) * self.width)
    }

    /// Row `r` of the columns for every image: `out` `[B, oh·ow]` from the images `x`
    /// `[B, C, H, W]` (zero where a tap falls in the padding; `out` starts zeroed).
    fn unfold_row(&self, r: usize, x: &[f32], out: &mut [f32]) {
        let (ci, ky, kx) = self.tap(r);
        let (oxs, s, pad) = (self.valid_ox(kx), self.stride, self.pad);
        if oxs.is_empty() {
            return; // every tap of this row falls in the padding: `out` stays zero
        }
        for (xb, ob) in x
            .chunks_exact(self.image_len())
            .zip(out.chunks_exact_mut(self.pixels()))
        {
            for oy in 0..self.oh {
                if let Some(src) = self.input_row(ci, ky, oy) {
                    let dst = &mut ob[oy * self.ow..(oy + 1) * self.ow][oxs.clone()];
                    let from = xb[src + oxs.start * s + kx - pad..].iter().step_by(s);
                    dst.iter_mut().zip(from).for_each(|(d, v)| *d = *v);
                }
            }
        }
    }

    /// The adjoint of [`Geometry::unfold_row`] for image `b` of `batch`: the columns `col`
    /// `[C·k·k, B·oh·ow]` folded into `x` `[C, H, W]`, summing overlapping taps (`x` starts
    /// zeroed).
    fn fold_image(&self, b: usize, batch: usize, col: &[f32], x: &mut [f32]) {
        let (p, s, pad) = (self.pixels(), self.stride, self.pad);
        for r in 0..self.rows() {
            let (ci, ky, kx) = self.tap(r);
            let oxs = self.valid_ox(kx);
            if oxs.is_empty() {
                continue;
            }
            let row = &col[(r * batch + b) * p..][..p];
            for oy in 0..self.oh {
                if let Some(src) = self.input_row(ci, ky, oy) {
                    let from = &row[oy * self.ow..(oy + 1) * self.ow][oxs.clone()];
                    let to = x[src + oxs.start * s + kx - pad..].iter_mut().step_by(s);
                    to.zip(from).for_each(|(t, v)| *t += v);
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

/// `[B, C, H, W]` → columns `[C·k·k, B·oh·ow]` (row by row on rayon's pool).
struct Im2col(Geometry);

impl CustomOp1 for Im2col {
    fn name(&self) -> &'static str {
        "im2col"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = self.0;
        let x = f32_contiguous(storage, layout, "im2col")?;
        let b = layout.shape().dims()[0];
        let mut out = vec![0f32; g.rows() * b * g.pixels()];
        out.par_chunks_exact_mut(b * g.pixels())
            .enumerate()
            .for_each(|(r, row)| g.unfold_row(r, x, row));
        Ok((
            CpuStorage::F32(out),
            Shape::from((g.rows(), b * g.pixels())),
        ))
    }
}

/// The adjoint of [`Im2col`]: columns `[C·k·k, B·oh·ow]` → `[B, C, H, W]`, summing taps
/// (image by image on rayon's pool).
struct Col2im(Geometry);

impl CustomOp1 for Col2im {
    fn name(&self) -> &'static str {
        "col2im"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = self.0;
        let cols = f32_contiguous(storage, layout, "col2im")?;
        let b = layout.shape().elem_count() / (g.rows() * g.pixels()).max(1);
        let mut out = vec![0f32; b * g.image_len()];
        out.par_chunks_exact_mut(g.image_len())
            .enumerate()
            .for_each(|(i, xi)| g.fold_image(i, b, cols, xi));
        Ok((
            CpuStorage::F32(out),
            Shape::from((b, g.channels, g.height, g.width)),
        ))
    }
}

/// `x` `[B, C, H, W]` ⊛ `w` `[O, C, k, k]`, zero padding `pad`, stride `stride` (square
/// kernels, no dilation or groups), as im2col + batched matmul on the CPU (f32), `conv2d`
/// elsewhere. Differentiable in both arguments; no gradient work is done for an `x` that does
/// not track one (pass the image detached).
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
        channels: c,
        height: h,
        width: wd,
        kernel: k,
        pad,
        stride,
        oh,
        ow,
    };
    // Forward on detached tensors, one matmul for the batch: [O, C·k·k] × [C·k·k, B·oh·ow] →
    // [O, B·oh·ow]; [`Conv`] returns it as [B, O, oh, ow] and attaches the backward.
    let col = x.detach().contiguous()?.apply_op1_no_bwd(&Im2col(g))?;
    let y = w.detach().reshape((o, c * k * k))?.matmul(&col)?;
    x.apply_op2(
        w,
        Conv {
            geometry: g,
            batch: b,
            col,
            product: y,
        },
    )
}

/// The convolution as one node of the graph: its forward is [`conv2d`]'s product `y`
/// `[O, B·oh·ow]` permuted to `[B, O, oh, ow]`; its backward `∂w = ∂y · colᵀ` and, only when
/// `x` tracks a gradient, `∂x = fold(wᵀ · ∂y)` — one matmul each, where candle's generic
/// matmul backward would also compute (and accumulate) the columns' gradient for the image.
struct Conv {
    /// The unfolding.
    geometry: Geometry,
    /// Images in the batch, B.
    batch: usize,
    /// The columns `[C·k·k, B·oh·ow]` of the (detached) images.
    col: Tensor,
    /// The forward product `y` `[O, B·oh·ow]`.
    product: Tensor,
}

impl CustomOp2 for Conv {
    fn name(&self) -> &'static str {
        "conv2d-im2col"
    }

    fn cpu_fwd(
        &self,
        _xs: &CpuStorage,
        _xl: &Layout,
        _ws: &CpuStorage,
        _wl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (b, p) = (self.batch, self.geometry.pixels());
        let o = self.product.dim(0)?;
        let (storage, layout) = self.product.storage_and_layout();
        let candle_core::Storage::Cpu(storage) = &*storage else {
            return Err(candle_core::Error::Msg("conv2d-im2col: CPU only".into()));
        };
        let y = f32_contiguous(storage, layout, "conv2d-im2col")?;
        let mut out = vec![0f32; y.len()];
        // [O, B, P] → [B, O, P]
        out.par_chunks_exact_mut(o * p)
            .enumerate()
            .for_each(|(bi, ob)| {
                for (oi, dst) in ob.chunks_exact_mut(p).enumerate() {
                    dst.copy_from_slice(&y[(oi * b + bi) * p..][..p]);
                }
            });
        let shape = Shape::from((b, o, self.geometry.oh, self.geometry.ow));
        Ok((CpuStorage::F32(out), shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let o = grad.dim(1)?;
        // ∂y as [O, B·P], the layout of the forward product.
        let grad = grad
            .reshape((self.batch, o, ()))?
            .transpose(0, 1)?
            .contiguous()?
            .reshape((o, ()))?;
        let gw = grad.matmul(&self.col.t()?)?.reshape(w.shape())?;
        let gx = match x.track_op() {
            true => {
                let gcol = w.detach().reshape((o, ()))?.t()?.matmul(&grad)?;
                Some(gcol.apply_op1_no_bwd(&Col2im(self.geometry))?)
            }
            false => None,
        };
        Ok((gx, Some(gw)))
    }
}

/// The activation after a bias.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Act {
    /// None: `z + b`.
    Identity,
    /// SiLU: `u·σ(u)`, `u = z + b`.
    Silu,
}

/// `σ(u) = 1 / (1 + e^(−u))` with [`exp_f32`], so that the loops over a tensor vectorize (a
/// call to libm's `expf` keeps them scalar: it was most of the step's bias + SiLU time).
#[inline]
fn sigmoid(u: f32) -> f32 {
    1.0 / (1.0 + exp_f32(-u))
}

/// `e^x` for f32 without a libm call or a branch, so that LLVM vectorizes the loops that use
/// it: `e^x = 2^k · e^r` with `k = round(x / ln 2)`, `r = x − k·ln 2` (ln 2 split in two for
/// exactness), and `e^r` on `|r| ≤ ln 2 / 2` by the degree-6 Taylor-like minimax polynomial of
/// Cephes' `expf` (measured relative error ≤ 8e-8 against `f64::exp`, about 1 ulp; the unit
/// test allows 4e-7 over the whole range). `x` is clamped to `[−87.3, 88]`, where `2^k` stays a normal f32
/// (so `e^x` saturates at ~1.2e-38 and ~1.7e38 instead of 0 and ∞); NaN stays NaN.
#[inline]
fn exp_f32(x: f32) -> f32 {
    const LOG2_E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5 · 2^23: adding and subtracting it rounds to the nearest integer (no SSE4.1 `round`).
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.3, 88.0);
    let k = (x * LOG2_E + ROUND) - ROUND;
    let r = x - k * LN2_HI - k * LN2_LO;
    let mut p = 1.987_569_1e-4_f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5; // Cephes: 5.0000001201e-1, which rounds to 0.5 in f32
    let er = p * r * r + r + 1.0;
    // 2^k from the exponent bits (k ∈ [−126, 127] after the clamp).
    let two_k = f32::from_bits(((k as i32 + 127) as u32) << 23);
    er * two_k
}

/// `act(z + b[c])` for `z` `[B, C, …]` and a per-channel `b` `[C]` (a linear layer's output
/// `[B, C]` is the case of no trailing dimensions).
struct BiasAct(Act);

/// The split of a `[B, C, …]` tensor into images and channel runs: (B, C, elements a channel).
fn channel_runs(layout: &Layout) -> Result<(usize, usize, usize)> {
    let dims = layout.shape().dims();
    if dims.len() < 2 {
        return Err(candle_core::Error::Msg(format!(
            "bias_act: [B, C, ...] expected, got {dims:?}"
        )));
    }
    Ok((dims[0], dims[1], dims[2..].iter().product()))
}

/// A new `[B, C, …]` tensor from `z` and `g` (same shape as `z`; pass `z` again when there is
/// no second input), one channel run at a time on rayon's pool: `f(out, z, g, bias[c])` over
/// each run of `z`'s dimension-1 channel `c`. The activation is chosen per run, not per
/// element, so `f`'s loop vectorizes.
fn per_channel_run(
    zl: &Layout,
    z: &[f32],
    g: &[f32],
    bias: &[f32],
    op: &'static str,
    f: impl Fn(&mut [f32], &[f32], &[f32], f32) + Sync,
) -> Result<Vec<f32>> {
    let (_, c, run) = channel_runs(zl)?;
    if bias.len() != c || g.len() != z.len() {
        return Err(candle_core::Error::Msg(format!(
            "{op}: bias of {} for {c} channels, {} gradient values for {}",
            bias.len(),
            g.len(),
            z.len()
        )));
    }
    let mut out = vec![0f32; z.len()];
    out.par_chunks_mut(c * run)
        .zip(z.par_chunks(c * run).zip(g.par_chunks(c * run)))
        .for_each(|(oi, (zi, gi))| {
            let runs = oi.chunks_mut(run).zip(zi.chunks(run).zip(gi.chunks(run)));
            for ((o, (z, g)), &b) in runs.zip(bias) {
                f(o, z, g, b);
            }
        });
    Ok(out)
}

impl CustomOp2 for BiasAct {
    fn name(&self) -> &'static str {
        "bias-act"
    }

    fn cpu_fwd(
        &self,
        zs: &CpuStorage,
        zl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let z = f32_contiguous(zs, zl, "bias_act")?;
        let bias = f32_contiguous(bs, bl, "bias_act")?;
        let out = per_channel_run(zl, z, z, bias, "bias_act", |o, z, _, b| match self.0 {
            Act::Identity => o.iter_mut().zip(z).for_each(|(o, z)| *o = z + b),
            Act::Silu => o.iter_mut().zip(z).for_each(|(o, z)| {
                let u = z + b;
                *o = u * sigmoid(u);
            }),
        })?;
        Ok((CpuStorage::F32(out), zl.shape().clone()))
    }

    fn bwd(
        &self,
        z: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let gz = match self.0 {
            Act::Identity => grad,
            Act::Silu => z
                .contiguous()?
                .apply_op3_no_bwd(bias, &grad, &BiasActGrad(self.0))?,
        };
        // Σ over the images and each channel's run.
        let (b, c) = (gz.dim(0)?, gz.dim(1)?);
        let gb = gz.reshape((b, c, ()))?.sum(2)?.sum(0)?;
        Ok((Some(gz), Some(gb)))
    }
}

/// `grad · act'(z + b)`, element by element (the backward of [`BiasAct`] for `z`).
struct BiasActGrad(Act);

impl CustomOp3 for BiasActGrad {
    fn name(&self) -> &'static str {
        "bias-act-grad"
    }

    fn cpu_fwd(
        &self,
        zs: &CpuStorage,
        zl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let z = f32_contiguous(zs, zl, "bias_act_grad")?;
        let bias = f32_contiguous(bs, bl, "bias_act_grad")?;
        let g = f32_contiguous(gs, gl, "bias_act_grad")?;
        let out = per_channel_run(zl, z, g, bias, "bias_act_grad", |o, z, g, b| match self.0 {
            Act::Identity => o.copy_from_slice(g),
            Act::Silu => o.iter_mut().zip(z).zip(g).for_each(|((o, z), g)| {
                let u = z + b;
                let s = sigmoid(u);
                *o = g * s * (1.0 + u * (1.0 - s));
            }),
        })?;
        Ok((CpuStorage::F32(out), zl.shape().clone()))
    }
}

/// `act(z + b)` with `b` `[C]` added along `z`'s dimension 1 (`z` `[B, C, …]`, f32 on the CPU;
/// candle's broadcast add and activation elsewhere). Differentiable in both.
pub fn bias_act(z: &Tensor, bias: &Tensor, act: Act) -> Result<Tensor> {
    if !z.device().is_cpu() || z.dtype() != candle_core::DType::F32 || z.rank() < 2 {
        let mut shape = vec![1; z.rank()];
        if let Some(c) = shape.get_mut(1) {
            *c = bias.elem_count();
        }
        let u = z.broadcast_add(&bias.reshape(shape)?)?;
        return match act {
            Act::Identity => Ok(u),
            Act::Silu => u.silu(),
        };
    }
    z.contiguous()?.apply_op2(&bias.contiguous()?, BiasAct(act))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn close(p: &Tensor, q: &Tensor) -> Result<f32> {
        (p - q)?.abs()?.max_all()?.to_scalar::<f32>()
    }

    #[test]
    fn equals_candle_conv2d_with_its_gradients() -> Result<()> {
        let dev = Device::Cpu;
        for (c, o, k, pad, stride, h, w) in [
            (5, 16, 5, 2, 2, 12, 16),
            (16, 8, 3, 1, 2, 6, 8),
            (3, 4, 3, 1, 2, 7, 9),
            (2, 3, 3, 0, 1, 5, 6),
            // Odd sizes and a stride of 3. (Sizes with (h + 2·pad − k) not a multiple of the
            // stride are left out: candle's own conv2d backward returns the wrong input shape
            // for them, so it cannot be the reference.)
            (3, 2, 5, 2, 2, 5, 5),
            (1, 2, 3, 2, 3, 5, 8),
            // Images narrower and shorter than the padding: whole tap rows fall in it.
            (2, 3, 5, 2, 1, 3, 1),
            (2, 3, 5, 2, 1, 1, 2),
        ] {
            let x = Var::from_tensor(&Tensor::rand(-1f32, 1f32, (2, c, h, w), &dev)?)?;
            let wt = Var::from_tensor(&Tensor::rand(-0.5f32, 0.5f32, (o, c, k, k), &dev)?)?;
            let a = x.as_tensor().conv2d(wt.as_tensor(), pad, stride, 1, 1)?;
            let b = conv2d(x.as_tensor(), wt.as_tensor(), pad, stride)?;
            assert_eq!(a.dims(), b.dims());
            assert!(close(&a, &b)? < 1e-4, "forward {c} {o} {k} {pad} {stride}");
            let r = Tensor::rand(-1f32, 1f32, a.dims(), &dev)?;
            let ga = (a * &r)?.sum_all()?.backward()?;
            let gb = (b * &r)?.sum_all()?.backward()?;
            for v in [&x, &wt] {
                let (p, q) = (ga.get(v).expect("grad"), gb.get(v).expect("grad"));
                assert!(close(p, q)? < 1e-3, "gradient {c} {o} {k} {pad} {stride}");
            }
        }
        Ok(())
    }

    #[test]
    fn sizes_the_stride_does_not_divide_have_exact_adjoints() -> Result<()> {
        // Forward against candle; gradients by linearity: Σ conv(x, w)·r = Σ x·∂x = Σ w·∂w.
        let dev = Device::Cpu;
        for (c, o, k, pad, stride, h, w) in [(3, 2, 5, 2, 2, 5, 4), (1, 2, 3, 2, 3, 4, 7)] {
            let x = Var::from_tensor(&Tensor::rand(-1f32, 1f32, (2, c, h, w), &dev)?)?;
            let wt = Var::from_tensor(&Tensor::rand(-0.5f32, 0.5f32, (o, c, k, k), &dev)?)?;
            let a = x.as_tensor().conv2d(wt.as_tensor(), pad, stride, 1, 1)?;
            let y = conv2d(x.as_tensor(), wt.as_tensor(), pad, stride)?;
            assert!(close(&a, &y)? < 1e-4, "forward {h}x{w} stride {stride}");
            let r = Tensor::rand(-1f32, 1f32, y.dims(), &dev)?;
            let value = (&y * &r)?.sum_all()?;
            let grads = value.backward()?;
            let value = value.to_scalar::<f32>()?;
            for v in [&x, &wt] {
                let g = grads.get(v).expect("grad");
                assert_eq!(g.dims(), v.dims());
                let dot = (v.as_tensor() * g)?.sum_all()?.to_scalar::<f32>()?;
                assert!((dot - value).abs() < 1e-3, "{dot} vs {value}");
            }
        }
        Ok(())
    }

    #[test]
    fn the_image_gets_no_gradient_work() -> Result<()> {
        // A plain tensor input (the image) is not a variable: no col2im runs for it and the
        // weights still get their gradient.
        let dev = Device::Cpu;
        let x = Tensor::rand(-1f32, 1f32, (2, 3, 8, 8), &dev)?;
        let wt = Var::from_tensor(&Tensor::rand(-0.5f32, 0.5f32, (4, 3, 5, 5), &dev)?)?;
        let grads = conv2d(&x, wt.as_tensor(), 2, 2)?.sum_all()?.backward()?;
        assert!(grads.get(&x).is_none());
        assert_eq!(
            grads.get(wt.as_tensor()).expect("grad").dims(),
            &[4, 3, 5, 5]
        );
        Ok(())
    }

    #[test]
    fn exp_f32_matches_std_exp_over_its_range() {
        let mut worst = 0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let (got, want) = (exp_f32(x) as f64, (x as f64).exp());
            worst = worst.max(((got - want) / want).abs());
            x += 0.000_731;
        }
        assert!(worst < 4e-7, "relative error {worst}");
        assert_eq!(exp_f32(0.0), 1.0);
        assert!(exp_f32(-1000.0) > 0.0 && exp_f32(-1000.0) < 2e-38);
        assert!(exp_f32(1000.0).is_finite() && exp_f32(1000.0) > 1e38);
        assert!(exp_f32(f32::NAN).is_nan());
        // The sigmoid it feeds stays in [0, 1] at the ends.
        assert_eq!(sigmoid(200.0), 1.0);
        assert!(sigmoid(-200.0) >= 0.0 && sigmoid(-200.0) < 1e-37);
    }

    #[test]
    fn bias_act_equals_candle_ops_with_gradients() -> Result<()> {
        let dev = Device::Cpu;
        for dims in [vec![3, 4, 5, 6], vec![5, 7], vec![2, 3, 4]] {
            let c = dims[1];
            let z = Var::from_tensor(&Tensor::rand(-4f32, 4f32, dims.as_slice(), &dev)?)?;
            let bias = Var::from_tensor(&Tensor::rand(-1f32, 1f32, c, &dev)?)?;
            let mut bshape = vec![1; dims.len()];
            bshape[1] = c;
            for act in [Act::Identity, Act::Silu] {
                let u = z
                    .as_tensor()
                    .broadcast_add(&bias.as_tensor().reshape(bshape.as_slice())?)?;
                let want = match act {
                    Act::Identity => u,
                    Act::Silu => u.silu()?,
                };
                let got = bias_act(z.as_tensor(), bias.as_tensor(), act)?;
                assert!(close(&want, &got)? < 1e-5, "{dims:?} {act:?}");
                let r = Tensor::rand(-1f32, 1f32, dims.as_slice(), &dev)?;
                let ga = (want * &r)?.sum_all()?.backward()?;
                let gb = (got * &r)?.sum_all()?.backward()?;
                for v in [&z, &bias] {
                    let (p, q) = (ga.get(v).expect("grad"), gb.get(v).expect("grad"));
                    assert!(close(p, q)? < 1e-4, "gradient {dims:?} {act:?}");
                }
            }
        }
        Ok(())
    }
}

//! MoGe-2 post-processing in Rust: from the raw affine point map to metric depth, using the
//! calibrated intrinsics.
//!
//! 1. valid = mask > 0.5 (strict).
//! 2. focal (relative to half the image diagonal) from the calibrated K: `focal = 2·fx/√(W²+H²)`;
//!    MoGe's view-plane uv of pixel (col, row): `u = (2·col + 1 − W)/√(W²+H²)`, likewise v.
//! 3. shift = argmin_s Σ ‖focal·(x, y)/(z + s) − (u, v)‖² over the valid pixels of the 64×64
//!    nearest-downsampled map (source index `floor(i · in / 64)`), solved by a 1-D
//!    Levenberg–Marquardt iteration in f64 that keeps `z + s > 0` for every sample, until the
//!    step is below 1e-12 relative (far better than the 1e-6 the contract asks). A shift that
//!    runs away (not finite, or more than [`MAX_SHIFT_RATIO`] times the samples' largest |z|:
//!    a map whose rays point away from its pixels, which no finite shift fits) is no geometry.
//! 4. depth = (z + shift)·metric_scale, as f32; valid &= depth > 0 and finite *after* the cast
//!    (a value finite in f64 can overflow f32 to +inf).
//! 5. Optionally (`edge_rtol = R`) drop flying pixels: a valid pixel whose 3×3 neighbourhood
//!    (valid pixels only) has max/min depth > 1 + R.
//!
//! Fewer than 2 valid downsampled pixels → no geometry (all-invalid depth).

use super::model::RawOutput;
use crate::camera::Intrinsics;
use crate::imageio::DepthMap;

/// Side of the downsampled map used for the shift solve.
pub const SOLVE_SIZE: usize = 64;

/// The largest |shift| accepted, relative to `1 + max |z|` of the samples: beyond it the
/// solve has run away (every depth would be the shift itself, a flat wall at any distance).
pub const MAX_SHIFT_RATIO: f64 = 1e6;

/// The outcome for one image.
#[derive(Clone, Debug)]
pub struct Recovered {
    /// Metric depth (metres; 0 = invalid) at the model's resolution.
    pub depth: DepthMap,
    /// The solved shift (in the model's affine units), `None` when there was no geometry.
    pub shift: Option<f64>,
    /// Valid samples of the 64×64 map.
    pub solve_samples: usize,
}

/// Recovers metric depth from a raw MoGe output with calibrated intrinsics `k` (at the
/// output's resolution).
pub fn recover_metric_depth(raw: &RawOutput, k: &Intrinsics, edge_rtol: Option<f64>) -> Recovered {
    let (w, h) = (raw.width as usize, raw.height as usize);
    let diag = ((w * w + h * h) as f64).sqrt();
    let focal = 2.0 * k.fx / diag;
    let mut samples = Vec::with_capacity(SOLVE_SIZE * SOLVE_SIZE);
    for j in 0..SOLVE_SIZE {
        let row = j * h / SOLVE_SIZE;
        for i in 0..SOLVE_SIZE {
            let col = i * w / SOLVE_SIZE;
            let p = row * w + col;
            if raw.mask[p] > 0.5 {
                let (x, y, z) = (
                    raw.points[3 * p],
                    raw.points[3 * p + 1],
                    raw.points[3 * p + 2],
                );
                if x.is_finite() && y.is_finite() && z.is_finite() {
                    let u = (2.0 * col as f64 + 1.0 - w as f64) / diag;
                    let v = (2.0 * row as f64 + 1.0 - h as f64) / diag;
                    samples.push([f64::from(x), f64::from(y), f64::from(z), u, v]);
                }
            }
        }
    }
    let mut depth = vec![0.0f32; w * h];
    let n_samples = samples.len();
    let shift = (n_samples >= 2)
        .then(|| solve_shift(&samples, focal))
        .filter(|s| {
            let max_abs_z = samples.iter().map(|p| p[2].abs()).fold(0.0, f64::max);
            s.is_finite() && s.abs() <= MAX_SHIFT_RATIO * (1.0 + max_abs_z)
        });
    if let Some(shift) = shift {
        let scale = f64::from(raw.metric_scale);
        for (p, d) in depth.iter_mut().enumerate() {
            if raw.mask[p] > 0.5 {
                let v = ((f64::from(raw.points[3 * p + 2]) + shift) * scale) as f32;
                if v.is_finite() && v > 0.0 {
                    *d = v;
                }
            }
        }
        if let Some(r) = edge_rtol {
            depth = drop_flying_pixels(&depth, w, h, r);
        }
    }
    Recovered {
        depth: DepthMap {
            width: raw.width,
            height: raw.height,
            depth_m: depth,
        },
        shift,
        solve_samples: n_samples,
    }
}

/// Minimizes `Σ ‖focal·(x, y)/(z + s) − (u, v)‖²` over s, keeping `z + s > 0` for all samples.
/// Samples are `[x, y, z, u, v]`.
pub fn solve_shift(samples: &[[f64; 5]], focal: f64) -> f64 {
    let min_z = samples.iter().map(|s| s[2]).fold(f64::INFINITY, f64::min);
    let max_abs_z = samples.iter().map(|s| s[2].abs()).fold(0.0, f64::max);
    let lower = -min_z; // s must stay > lower
    let margin = 1e-9 * (1.0 + max_abs_z);
    let cost_grad = |s: f64| {
        let (mut cost, mut g, mut hess) = (0.0, 0.0, 0.0);
        for p in samples {
            let zs = p[2] + s;
            let (rx, ry) = (focal * p[0] / zs - p[3], focal * p[1] / zs - p[4]);
            let (jx, jy) = (-focal * p[0] / (zs * zs), -focal * p[1] / (zs * zs));
            cost += rx * rx + ry * ry;
            g += jx * rx + jy * ry;
            hess += jx * jx + jy * jy;
        }
        (cost, g, hess)
    };
    let mut s = if lower < 0.0 {
        0.0
    } else {
        lower + 1e-3 * (1.0 + max_abs_z)
    };
    let (mut cost, mut g, mut hess) = cost_grad(s);
    let mut lambda = 1e-3;
    for _ in 0..1000 {
        if hess <= 0.0 || !cost.is_finite() {
            break;
        }
        let mut step = -g / (hess * (1.0 + lambda));
        if s + step <= lower + margin {
            // Go halfway to the boundary instead of crossing it.
            step = 0.5 * (lower + margin - s);
        }
        let trial = s + step;
        let (c2, g2, h2) = cost_grad(trial);
        if c2.is_finite() && c2 <= cost {
            let converged = step.abs() <= 1e-12 * (1.0 + s.abs());
            s = trial;
            (cost, g, hess) = (c2, g2, h2);
            lambda = (lambda * 0.3).max(1e-12);
            if converged {
                break;
            }
        } else {
            lambda *= 10.0;
            if lambda > 1e12 {
                break;
            }
        }
    }
    s
}

/// Invalidates valid pixels whose 3×3 valid neighbourhood has max/min depth > 1 + rtol.
pub fn drop_flying_pixels(depth: &[f32], w: usize, h: usize, rtol: f64) -> Vec<f32> {
    let mut out = depth.to_vec();
    for r in 0..h {
        for c in 0..w {
            let d = depth[r * w + c];
            if d <= 0.0 {
                continue;
            }
            let (mut lo, mut hi) = (f64::from(d), f64::from(d));
            for rr in r.saturating_sub(1)..(r + 2).min(h) {
                for cc in c.saturating_sub(1)..(c + 2).min(w) {
                    let n = f64::from(depth[rr * w + cc]);
                    if n > 0.0 {
                        lo = lo.min(n);
                        hi = hi.max(n);
                    }
                }
            }
            if hi / lo > 1.0 + rtol {
                out[r * w + c] = 0.0;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An exactly consistent affine map of the plane 0.1X + 0.3Y + Z = 2 seen with a centred
    /// K (fx = fy = 0.9·W): points = (X, Y, Z − shift0)/scale0. Mirrors fixtures/models/plane.onnx
    /// (scripts/onnx/make_test_models.py).
    fn plane(w: usize, h: usize, shift0: f64, scale0: f64) -> (RawOutput, Intrinsics, Vec<f64>) {
        let fx = 0.9 * w as f64;
        let k = Intrinsics {
            fx,
            fy: fx,
            cx: (w as f64 - 1.0) / 2.0,
            cy: (h as f64 - 1.0) / 2.0,
            skew: 0.0,
        };
        let (mut points, mut mask, mut truth) = (vec![], vec![], vec![]);
        for r in 0..h {
            for c in 0..w {
                let (xh, yh) = ((c as f64 - k.cx) / fx, (r as f64 - k.cy) / fx);
                let z = 2.0 / (1.0 + 0.3 * yh + 0.1 * xh);
                points.extend([
                    (xh * z / scale0) as f32,
                    (yh * z / scale0) as f32,
                    ((z - shift0) / scale0) as f32,
                ]);
                let border = r == 0 || c == 0 || r == h - 1 || c == w - 1;
                mask.push(if border { 0.25 } else { 0.75 });
                truth.push(if border { 0.0 } else { z });
            }
        }
        (
            RawOutput {
                width: w as u32,
                height: h as u32,
                points,
                mask,
                metric_scale: scale0 as f32,
            },
            k,
            truth,
        )
    }

    #[test]
    fn recovers_plane_depth_to_1e_4() {
        for (w, h, shift0, scale0) in [
            (96, 72, 0.8, 2.5),
            (40, 100, -0.3, 0.7),
            (200, 150, 1.5, 1.0),
        ] {
            let (raw, k, truth) = plane(w, h, shift0, scale0);
            let rec = recover_metric_depth(&raw, &k, None);
            let shift = rec.shift.unwrap();
            assert!(
                (shift - shift0 / scale0).abs() <= 1e-6 * (shift0 / scale0).abs().max(1.0),
                "shift {shift}"
            );
            for (d, t) in rec.depth.depth_m.iter().zip(&truth) {
                if *t == 0.0 {
                    assert_eq!(*d, 0.0, "border must be invalid (mask 0.25 ≤ 0.5)");
                } else {
                    assert!((f64::from(*d) - t).abs() / t <= 1e-4, "{d} vs {t}");
                }
            }
        }
    }

    #[test]
    fn a_shift_solve_that_runs_away_is_no_geometry() {
        // Mirrored rays: every point lies on the opposite side of the axis from its pixel, so
        // the cost falls as the shift grows, without bound.
        let (mut raw, k, _) = plane(64, 48, 0.5, 1.0);
        for p in raw.points.chunks_exact_mut(3) {
            p[0] = -p[0];
            p[1] = -p[1];
        }
        let samples: Vec<[f64; 5]> = (0..48)
            .flat_map(|r| (0..64).map(move |c| (r, c)))
            .filter(|&(r, c)| r > 0 && c > 0 && r < 47 && c < 63)
            .map(|(r, c)| {
                let p = r * 64 + c;
                let diag = (64.0f64 * 64.0 + 48.0 * 48.0).sqrt();
                [
                    f64::from(raw.points[3 * p]),
                    f64::from(raw.points[3 * p + 1]),
                    f64::from(raw.points[3 * p + 2]),
                    (2.0 * c as f64 + 1.0 - 64.0) / diag,
                    (2.0 * r as f64 + 1.0 - 48.0) / diag,
                ]
            })
            .collect();
        let runaway = solve_shift(&samples, 2.0 * k.fx / (64.0f64 * 64.0 + 48.0 * 48.0).sqrt());
        assert!(
            !runaway.is_finite() || runaway.abs() > MAX_SHIFT_RATIO * 10.0,
            "the solve should run away here, got {runaway}"
        );
        let rec = recover_metric_depth(&raw, &k, None);
        assert_eq!(rec.shift, None, "a runaway shift is no geometry");
        assert!(rec.depth.depth_m.iter().all(|&d| d == 0.0));
    }

    #[test]
    fn depth_that_overflows_f32_is_invalid() {
        // Finite in f64 (≈ 2 × f32::MAX), +inf as f32: must not count as valid depth.
        let (mut raw, k, _) = plane(32, 24, 0.0, 1.0);
        raw.metric_scale = f32::MAX;
        let rec = recover_metric_depth(&raw, &k, None);
        assert!(rec.shift.is_some());
        assert!(
            rec.depth.depth_m.iter().all(|d| d.is_finite()),
            "depth holds a non-finite value"
        );
        assert!(rec.depth.depth_m.iter().all(|&d| d == 0.0));
    }

    #[test]
    fn too_few_samples_is_no_geometry() {
        let (mut raw, k, _) = plane(64, 64, 0.5, 1.0);
        raw.mask.iter_mut().for_each(|m| *m = 0.0);
        raw.mask[65] = 1.0;
        let rec = recover_metric_depth(&raw, &k, None);
        assert!(rec.shift.is_none());
        assert!(rec.depth.depth_m.iter().all(|&d| d == 0.0));
    }

    #[test]
    fn flying_pixels_are_dropped_at_discontinuities_only() {
        let (w, h) = (6, 3);
        let mut depth = vec![1.0f32; w * h];
        for r in 0..h {
            for c in 3..w {
                depth[r * w + c] = 2.0;
            }
        }
        let out = drop_flying_pixels(&depth, w, h, 0.1);
        for r in 0..h {
            assert_eq!(&out[r * w..r * w + w], &[1.0, 1.0, 0.0, 0.0, 2.0, 2.0]);
        }
        assert_eq!(drop_flying_pixels(&depth, w, h, 1.5), depth);
    }
}

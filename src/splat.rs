//! Unprojection of a metric depth map into a point cloud, and z-buffer splatting of that cloud
//! into a perturbed camera.
//!
//! Splatting rule (CONVENTIONS.md): a point p (source camera frame) is mapped by
//! `cam_k_from_cam`, projected with the output K, and lands in pixel
//! `(floor(u + 0.5), floor(v + 0.5))` when that pixel is inside the image and `z > 0`. Per pixel
//! the smallest z wins (on an exact tie, the point that comes first in row-major source order).
//! Untouched pixels are (0, 0, 0) and invalid. Coverage = valid pixels / (W·H).
//!
//! The hot loop allocates nothing: the z-buffer and winner index live in a [`SplatScratch`] that
//! a worker reuses across views.

use crate::camera::Intrinsics;
use nalgebra::Matrix4;

/// Points of one frame in its source camera frame (metres), with their colours.
#[derive(Clone, Debug, Default)]
pub struct PointCloud {
    pub xyz: Vec<[f32; 3]>,
    pub rgb: Vec<[u8; 3]>,
}

impl PointCloud {
    /// Unprojects every valid pixel of `depth_m` (row-major `width×height`, valid = finite and
    /// `> 0`) with `p = d · K⁻¹ · [col, row, 1]ᵀ`, taking colours from `rgb` (row-major RGB u8).
    pub fn from_depth(
        depth_m: &[f32],
        rgb: &[u8],
        width: u32,
        height: u32,
        k: &Intrinsics,
    ) -> Self {
        let n = (width as usize) * (height as usize);
        debug_assert_eq!(depth_m.len(), n);
        debug_assert_eq!(rgb.len(), 3 * n);
        let valid = depth_m
            .iter()
            .filter(|d| d.is_finite() && **d > 0.0)
            .count();
        let mut cloud = PointCloud {
            xyz: Vec::with_capacity(valid),
            rgb: Vec::with_capacity(valid),
        };
        for row in 0..height as usize {
            let y = (row as f64 - k.cy) / k.fy;
            let x0 = (-k.cx - k.skew * y) / k.fx;
            for col in 0..width as usize {
                let i = row * width as usize + col;
                let d = depth_m[i];
                if !(d.is_finite() && d > 0.0) {
                    continue;
                }
                let d = f64::from(d);
                let x = x0 + col as f64 / k.fx;
                cloud.xyz.push([(x * d) as f32, (y * d) as f32, d as f32]);
                cloud.rgb.push([rgb[3 * i], rgb[3 * i + 1], rgb[3 * i + 2]]);
            }
        }
        cloud
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.xyz.len()
    }

    /// Whether the cloud has no points.
    pub fn is_empty(&self) -> bool {
        self.xyz.is_empty()
    }
}

/// Reusable per-worker z-buffer. Each pixel holds one `u64` key: the depth's f32 bits (which
/// order like the values for positive z) in the high half and the point index in the low half,
/// so one compare-and-store keeps the nearest point and, on an exact depth tie, the first one.
#[derive(Default)]
pub struct SplatScratch {
    keys: Vec<u64>,
}

const EMPTY: u64 = u64::MAX;

/// Renders `cloud` into the camera `cam_k_from_cam` (relative to the cloud's camera) with
/// intrinsics `k` at `width×height`, writing RGB (row-major, 3 bytes a pixel) into `rgb_out` and
/// the validity mask (1 = valid, 0 = empty) into `mask_out`. Returns the number of valid pixels.
#[allow(clippy::too_many_arguments)]
pub fn splat_view(
    cloud: &PointCloud,
    cam_k_from_cam: &Matrix4<f64>,
    k: &Intrinsics,
    width: u32,
    height: u32,
    scratch: &mut SplatScratch,
    rgb_out: &mut [u8],
    mask_out: &mut [u8],
) -> u64 {
    let n_pix = (width as usize) * (height as usize);
    assert_eq!(rgb_out.len(), 3 * n_pix, "rgb_out has the wrong size");
    assert_eq!(mask_out.len(), n_pix, "mask_out has the wrong size");
    scratch.keys.clear();
    scratch.keys.resize(n_pix, EMPTY);

    // P = K · [R | t]: one 3×4 product per point. Rows 0 and 1 are offset by +0.5 · row 2 so
    // that (P0·p)/z = u + 0.5, and the pixel index is the floor of that.
    let kk = k.matrix();
    let rt = cam_k_from_cam.fixed_view::<3, 4>(0, 0).into_owned();
    let mut p = kk * rt;
    for j in 0..4 {
        p[(0, j)] += 0.5 * p[(2, j)];
        p[(1, j)] += 0.5 * p[(2, j)];
    }
    let pf: [[f32; 4]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| p[(i, j)] as f32));
    let (wf, hf) = (width as f32, height as f32);
    let w = width as usize;
    debug_assert!(w * height as usize <= u32::MAX as usize);
    let keys = &mut scratch.keys[..];

    // Two passes per block of points: a branch-free projection the compiler can vectorize,
    // then the scatter into the z-buffer. Same arithmetic as a per-point loop, same result.
    const BLOCK: usize = 256;
    const OUTSIDE: u32 = u32::MAX;
    let mut pix_of = [OUTSIDE; BLOCK];
    let mut z_bits = [0u32; BLOCK];
    for (b, block) in cloud.xyz.chunks(BLOCK).enumerate() {
        for ((q, pix), zb) in block.iter().zip(pix_of.iter_mut()).zip(z_bits.iter_mut()) {
            let z = pf[2][0] * q[0] + pf[2][1] * q[1] + pf[2][2] * q[2] + pf[2][3];
            let inv_z = 1.0 / z;
            let uh = (pf[0][0] * q[0] + pf[0][1] * q[1] + pf[0][2] * q[2] + pf[0][3]) * inv_z;
            let vh = (pf[1][0] * q[0] + pf[1][1] * q[1] + pf[1][2] * q[2] + pf[1][3]) * inv_z;
            // z ≤ 0, NaN and +inf are rejected; uh = u + 0.5 ≥ 0 inside, so truncation is
            // floor (and avoids a libm call per point).
            let inside =
                z > 0.0 && z < f32::INFINITY && uh >= 0.0 && uh < wf && vh >= 0.0 && vh < hf;
            let p = (vh as u32).wrapping_mul(w as u32).wrapping_add(uh as u32);
            *pix = if inside { p } else { OUTSIDE };
            *zb = z.to_bits();
        }
        let base = b * BLOCK;
        for (j, (&pix, &zb)) in pix_of[..block.len()].iter().zip(&z_bits).enumerate() {
            if pix == OUTSIDE {
                continue;
            }
            let key = (u64::from(zb) << 32) | (base + j) as u64;
            let slot = &mut keys[pix as usize];
            if key < *slot {
                *slot = key;
            }
        }
    }

    let mut valid = 0u64;
    for ((&key, rgb), m) in keys
        .iter()
        .zip(rgb_out.chunks_exact_mut(3))
        .zip(mask_out.iter_mut())
    {
        if key == EMPTY {
            rgb.fill(0);
            *m = 0;
        } else {
            rgb.copy_from_slice(&cloud.rgb[(key & 0xffff_ffff) as usize]);
            *m = 1;
            valid += 1;
        }
    }
    valid
}

/// Coverage as stored in banks: `valid / (W·H)` computed in f64 and rounded to f32.
pub fn coverage(valid: u64, width: u32, height: u32) -> f32 {
    (valid as f64 / (f64::from(width) * f64::from(height))) as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn k(w: u32, h: u32) -> Intrinsics {
        Intrinsics {
            fx: 0.9 * w as f64,
            fy: 0.9 * w as f64,
            cx: (w as f64 - 1.0) / 2.0 + 0.3,
            cy: (h as f64 - 1.0) / 2.0 - 0.2,
            skew: 0.0,
        }
    }

    proptest! {
        #[test]
        fn identity_reproduces_source_at_valid_pixels(
            w in 4u32..40, h in 4u32..40, seed in any::<u64>(), skew in -0.5f64..0.5
        ) {
            let mut kk = k(w, h);
            kk.skew = skew;
            let n = (w * h) as usize;
            let mut state = seed | 1;
            let mut next = || { state ^= state << 13; state ^= state >> 7; state ^= state << 17; state };
            let depth: Vec<f32> = (0..n).map(|_| { let r = next() % 10; if r == 0 { 0.0 } else { 0.3 + (r as f32) * 0.37 } }).collect();
            let rgb: Vec<u8> = (0..3 * n).map(|_| (next() % 255) as u8 + 1).collect();
            let cloud = PointCloud::from_depth(&depth, &rgb, w, h, &kk);
            let mut out = vec![0u8; 3 * n];
            let mut mask = vec![0u8; n];
            let valid = splat_view(&cloud, &Matrix4::identity(), &kk, w, h, &mut SplatScratch::default(), &mut out, &mut mask);
            prop_assert_eq!(valid as usize, cloud.len());
            for i in 0..n {
                if depth[i] > 0.0 {
                    prop_assert_eq!(mask[i], 1);
                    prop_assert_eq!(&out[3 * i..3 * i + 3], &rgb[3 * i..3 * i + 3]);
                } else {
                    prop_assert_eq!(mask[i], 0);
                    prop_assert_eq!(&out[3 * i..3 * i + 3], &[0u8, 0, 0]);
                }
            }
        }

        #[test]
        fn nearest_point_wins(z_near in 0.2f32..5.0, dz in 0.001f32..3.0, near_first in any::<bool>(), col in 0u32..16, row in 0u32..12) {
            let kk = k(16, 12);
            let dir = kk.unproject(col as f64, row as f64, 1.0);
            let pt = |z: f32| [dir[0] as f32 * z, dir[1] as f32 * z, z];
            let (near, far) = (pt(z_near), pt(z_near + dz));
            let mut cloud = PointCloud::default();
            if near_first {
                cloud.xyz = vec![near, far];
                cloud.rgb = vec![[255, 0, 0], [0, 0, 255]];
            } else {
                cloud.xyz = vec![far, near];
                cloud.rgb = vec![[0, 0, 255], [255, 0, 0]];
            }
            let mut out = vec![0u8; 16 * 12 * 3];
            let mut mask = vec![0u8; 16 * 12];
            let valid = splat_view(&cloud, &Matrix4::identity(), &kk, 16, 12, &mut SplatScratch::default(), &mut out, &mut mask);
            prop_assert_eq!(valid, 1);
            let pix = (row * 16 + col) as usize;
            prop_assert_eq!(&out[3 * pix..3 * pix + 3], &[255u8, 0, 0]);
        }
    }

    #[test]
    fn points_behind_or_outside_are_dropped() {
        let kk = k(8, 8);
        let cloud = PointCloud {
            xyz: vec![[0.0, 0.0, -1.0], [100.0, 0.0, 1.0], [0.0, 0.0, 0.0]],
            rgb: vec![[1, 1, 1]; 3],
        };
        let mut out = vec![7u8; 8 * 8 * 3];
        let mut mask = vec![7u8; 64];
        let valid = splat_view(
            &cloud,
            &Matrix4::identity(),
            &kk,
            8,
            8,
            &mut SplatScratch::default(),
            &mut out,
            &mut mask,
        );
        assert_eq!(valid, 0);
        assert!(out.iter().all(|&x| x == 0) && mask.iter().all(|&m| m == 0));
    }

    #[test]
    fn translation_shifts_pixels_by_the_expected_amount() {
        // A fronto-parallel plane at 2 m; moving the camera +x by 0.2 m (so points move −x in the
        // new camera: cam_k_from_cam translation −0.2) shifts the image by fx·0.2/2 pixels left.
        let (w, h) = (40u32, 10u32);
        let kk = Intrinsics {
            fx: 20.0,
            fy: 20.0,
            cx: 19.5,
            cy: 4.5,
            skew: 0.0,
        };
        let depth = vec![2.0f32; (w * h) as usize];
        let rgb: Vec<u8> = (0..w * h).flat_map(|i| [(i % w) as u8, 0, 0]).collect();
        let cloud = PointCloud::from_depth(&depth, &rgb, w, h, &kk);
        let mut m = Matrix4::identity();
        m[(0, 3)] = -0.2;
        let mut out = vec![0u8; (3 * w * h) as usize];
        let mut mask = vec![0u8; (w * h) as usize];
        splat_view(
            &cloud,
            &m,
            &kk,
            w,
            h,
            &mut SplatScratch::default(),
            &mut out,
            &mut mask,
        );
        // Shift = 20 · 0.2 / 2 = 2 pixels: new pixel c shows source column c + 2.
        for c in 0..(w - 2) as usize {
            assert_eq!(out[3 * c], (c + 2) as u8);
        }
        assert_eq!(mask[(w - 1) as usize], 0);
    }
}

//! Unprojection of a metric depth map into a point cloud, and z-buffer splatting of that cloud
//! into a perturbed camera.
//!
//! Splatting rule (docs/FORMAT.md, "Conventions"): a point p (source camera frame) is mapped by
//! `cam_k_from_cam`, projected with the output K, and lands in pixel
//! `(floor(u + 0.5), floor(v + 0.5))` when that pixel is inside the image and `z > 0`. Per pixel
//! the smallest z wins (on an exact tie, the point that comes first in row-major source order).
//! Untouched pixels are (0, 0, 0) and invalid. Coverage = valid pixels / (W·H).
//!
//! The hot loop allocates nothing: the z-buffer (depth and colour of the nearest point per pixel)
//! lives in a [`SplatScratch`] that a worker reuses across views.

use crate::camera::Intrinsics;
use nalgebra::Matrix4;

/// Points of one frame in its source camera frame (metres), with their colours.
///
/// Stored as structure-of-arrays (`x`, `y`, `z` and packed colours) so the projection in
/// [`splat_view`] runs over contiguous lanes.
#[derive(Clone, Debug, Default)]
pub struct PointCloud {
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    /// `r | g << 8 | b << 16`.
    rgb: Vec<u32>,
}

fn pack_rgb(c: [u8; 3]) -> u32 {
    u32::from_le_bytes([c[0], c[1], c[2], 0])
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
        let mut cloud = PointCloud::default();
        cloud.fill_from_depth(depth_m, rgb, width, height, k);
        cloud
    }

    /// [`PointCloud::from_depth`] into this cloud, reusing its memory.
    pub fn fill_from_depth(
        &mut self,
        depth_m: &[f32],
        rgb: &[u8],
        width: u32,
        height: u32,
        k: &Intrinsics,
    ) {
        let n = (width as usize) * (height as usize);
        debug_assert_eq!(depth_m.len(), n);
        debug_assert_eq!(rgb.len(), 3 * n);
        let is_valid = |d: f32| d.is_finite() && d > 0.0;
        // Local vectors (not the struct's fields), so their lengths can stay in registers.
        let (mut xs, mut ys, mut zs, mut cols) = (
            std::mem::take(&mut self.x),
            std::mem::take(&mut self.y),
            std::mem::take(&mut self.z),
            std::mem::take(&mut self.rgb),
        );
        for v in [&mut xs, &mut ys, &mut zs] {
            v.clear();
            v.reserve(n);
        }
        cols.clear();
        cols.reserve(n);
        let w = width as usize;
        for (row, (depth_row, rgb_row)) in depth_m
            .chunks_exact(w.max(1))
            .zip(rgb.chunks_exact(3 * w.max(1)))
            .enumerate()
            .take(height as usize)
        {
            let y = (row as f64 - k.cy) / k.fy;
            let x0 = (-k.cx - k.skew * y) / k.fx;
            if depth_row.iter().all(|&d| is_valid(d)) {
                // The common case, without a branch per pixel (so it vectorizes); the same
                // arithmetic as below.
                xs.extend(depth_row.iter().enumerate().map(|(col, &d)| {
                    let x = x0 + col as f64 / k.fx;
                    (x * f64::from(d)) as f32
                }));
                ys.extend(depth_row.iter().map(|&d| (y * f64::from(d)) as f32));
                zs.extend_from_slice(depth_row);
                cols.extend(
                    rgb_row
                        .chunks_exact(3)
                        .map(|c| pack_rgb([c[0], c[1], c[2]])),
                );
                continue;
            }
            for (col, (&d, c)) in depth_row.iter().zip(rgb_row.chunks_exact(3)).enumerate() {
                if !is_valid(d) {
                    continue;
                }
                let d = f64::from(d);
                let x = x0 + col as f64 / k.fx;
                xs.push((x * d) as f32);
                ys.push((y * d) as f32);
                zs.push(d as f32);
                cols.push(pack_rgb([c[0], c[1], c[2]]));
            }
        }
        *self = PointCloud {
            x: xs,
            y: ys,
            z: zs,
            rgb: cols,
        };
    }

    /// A cloud from explicit points (source camera frame, metres) and colours, in that order
    /// (the order decides exact depth ties). Panics if the lengths differ.
    pub fn from_points(xyz: &[[f32; 3]], rgb: &[[u8; 3]]) -> Self {
        assert_eq!(xyz.len(), rgb.len(), "one colour per point");
        let mut cloud = PointCloud::with_capacity(xyz.len());
        for (p, c) in xyz.iter().zip(rgb) {
            cloud.x.push(p[0]);
            cloud.y.push(p[1]);
            cloud.z.push(p[2]);
            cloud.rgb.push(pack_rgb(*c));
        }
        cloud
    }

    fn with_capacity(n: usize) -> Self {
        PointCloud {
            x: Vec::with_capacity(n),
            y: Vec::with_capacity(n),
            z: Vec::with_capacity(n),
            rgb: Vec::with_capacity(n),
        }
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.z.len()
    }

    /// Whether the cloud has no points.
    pub fn is_empty(&self) -> bool {
        self.z.is_empty()
    }

    /// Point `i` (metres) and its colour.
    pub fn point(&self, i: usize) -> ([f32; 3], [u8; 3]) {
        let c = self.rgb[i].to_le_bytes();
        ([self.x[i], self.y[i], self.z[i]], [c[0], c[1], c[2]])
    }
}

/// Reusable per-worker z-buffer. Each pixel holds one `u64` key: the depth's f32 bits (which
/// order like the values for positive z) in the high half and the point's packed colour in the
/// low half. Points are scattered in index order and a point replaces the pixel's key only when
/// its depth is strictly smaller, so the nearest point wins and, on an exact depth tie, the first
/// one; the resolve pass then reads the colour from the key itself (no gather from the cloud).
pub struct SplatScratch {
    keys: Vec<u64>,
    /// Whether every key is [`EMPTY`] (the resolve pass leaves them so, instead of a separate
    /// clearing pass per view).
    clean: bool,
    /// Instruction-set level of the projection, detected once per scratch.
    level: simd::Level,
}

impl Default for SplatScratch {
    fn default() -> Self {
        SplatScratch {
            keys: Vec::new(),
            clean: false,
            level: simd::best(),
        }
    }
}

const EMPTY: u64 = u64::MAX;
/// The depth half of a key.
const DEPTH_HALF: u64 = 0xffff_ffff_0000_0000;
/// Points per projection block.
const BLOCK: usize = 256;
/// Pixel index of a point that lands nowhere.
const OUTSIDE: u32 = u32::MAX;

/// Renders `cloud` into the camera `cam_k_from_cam` (relative to the cloud's camera) with
/// intrinsics `k` at `width×height`, writing RGB (row-major, 3 bytes a pixel) into `rgb_out` and
/// the validity mask (1 = valid, 0 = empty) into `mask_out`. Returns the number of valid pixels.
///
/// The same result, bit for bit, on every CPU: the projection is compiled three times (AVX-512,
/// AVX2, baseline x86-64 / other targets) and picked at run time, and every variant does the same
/// IEEE-754 operations in the same order (Rust never fuses a multiply and an add).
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
    assert!(
        width <= i32::MAX as u32 && height <= i32::MAX as u32 && n_pix < OUTSIDE as usize,
        "image too large: {width}x{height}"
    );
    assert!(
        cloud.len() < u32::MAX as usize,
        "too many points: {}",
        cloud.len()
    );
    if !scratch.clean || scratch.keys.len() != n_pix {
        scratch.keys.clear();
        scratch.keys.resize(n_pix, EMPTY);
    }
    // Until the resolve pass has reset every key (a panic in between leaves it false).
    scratch.clean = false;

    // P = K · [R | t]: one 3×4 product per point. Rows 0 and 1 are offset by +0.5 · row 2 so
    // that (P0·p)/z = u + 0.5, and the pixel index is the floor of that.
    let kk = k.matrix();
    let rt = cam_k_from_cam.fixed_view::<3, 4>(0, 0).into_owned();
    let mut p = kk * rt;
    for j in 0..4 {
        p[(0, j)] += 0.5 * p[(2, j)];
        p[(1, j)] += 0.5 * p[(2, j)];
    }
    let proj = Projection {
        p: std::array::from_fn(|i| std::array::from_fn(|j| p[(i, j)] as f32)),
        width,
        height,
    };
    let level = scratch.level;
    let keys = &mut scratch.keys[..];

    // Two passes per block of points: a branch-free projection the compiler vectorizes, then
    // the scatter into the z-buffer. Same arithmetic as a per-point loop, same result.
    let mut pix_of = [OUTSIDE; BLOCK];
    let mut z_bits = [0u32; BLOCK];
    let blocks = cloud
        .x
        .chunks(BLOCK)
        .zip(cloud.y.chunks(BLOCK))
        .zip(cloud.z.chunks(BLOCK))
        .zip(cloud.rgb.chunks(BLOCK));
    for (((xs, ys), zs), colours) in blocks {
        simd::project_block(level, &proj, xs, ys, zs, &mut pix_of, &mut z_bits);
        for ((&pix, &zb), &c) in pix_of[..xs.len()].iter().zip(&z_bits).zip(colours) {
            if pix == OUTSIDE {
                continue;
            }
            let key = (u64::from(zb) << 32) | u64::from(c);
            let slot = &mut keys[pix as usize];
            // Strictly nearer than the key's depth (an empty key's depth half is above any
            // finite positive depth's bits).
            if key < (*slot & DEPTH_HALF) {
                *slot = key;
            }
        }
    }

    let valid = resolve_keys(keys, rgb_out, mask_out);
    scratch.clean = true;
    valid
}

/// The resolve pass over z-buffer keys `depth << 32 | rgb` ([`u64::MAX`] empty), one key a
/// pixel, branch-free: writes each pixel's RGB (an empty pixel's key masks to black) and mask
/// (1 valid, 0 empty), resets every key to empty and returns the number of valid pixels. The
/// mesh renderer's z-buffer has the same layout and resolves through this too.
#[inline(always)]
pub(crate) fn resolve_keys(keys: &mut [u64], rgb_out: &mut [u8], mask_out: &mut [u8]) -> u64 {
    let mut valid = 0u64;
    for ((slot, rgb), m) in keys
        .iter_mut()
        .zip(rgb_out.chunks_exact_mut(3))
        .zip(mask_out.iter_mut())
    {
        let key = std::mem::replace(slot, EMPTY);
        let hit = key != EMPTY;
        let c = (key as u32) & 0u32.wrapping_sub(u32::from(hit));
        rgb.copy_from_slice(&c.to_le_bytes()[..3]);
        *m = u8::from(hit);
        valid += u64::from(hit);
    }
    valid
}

/// The 3×4 projection (rows 0, 1 offset by half a pixel) and the image size.
struct Projection {
    p: [[f32; 4]; 3],
    width: u32,
    height: u32,
}

/// The projection pass, compiled per instruction-set level.
mod simd {
    use super::{BLOCK, OUTSIDE, Projection};

    #[derive(Clone, Copy, Debug, PartialEq, Eq)]
    pub(super) enum Level {
        Baseline,
        #[cfg(target_arch = "x86_64")]
        Avx2,
        #[cfg(target_arch = "x86_64")]
        Avx512,
    }

    /// The widest level this CPU runs.
    pub(super) fn best() -> Level {
        available().last().copied().unwrap_or(Level::Baseline)
    }

    /// Every level this CPU runs, narrowest first.
    pub(super) fn available() -> Vec<Level> {
        let mut v = vec![Level::Baseline];
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                v.push(Level::Avx2);
            }
            if std::arch::is_x86_feature_detected!("avx512f") {
                v.push(Level::Avx512);
            }
        }
        v
    }

    /// Projects one block (at most [`BLOCK`] points): pixel index (or [`OUTSIDE`]) and depth
    /// bits per point.
    #[allow(unsafe_code)]
    pub(super) fn project_block(
        level: Level,
        proj: &Projection,
        xs: &[f32],
        ys: &[f32],
        zs: &[f32],
        pix_of: &mut [u32; BLOCK],
        z_bits: &mut [u32; BLOCK],
    ) {
        match level {
            Level::Baseline => body(proj, xs, ys, zs, pix_of, z_bits),
            // SAFETY: `Avx2` / `Avx512` come only from `available()`, which checked that this
            // CPU has the features.
            #[cfg(target_arch = "x86_64")]
            Level::Avx2 => unsafe { avx2(proj, xs, ys, zs, pix_of, z_bits) },
            #[cfg(target_arch = "x86_64")]
            Level::Avx512 => unsafe { avx512(proj, xs, ys, zs, pix_of, z_bits) },
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn avx2(
        proj: &Projection,
        xs: &[f32],
        ys: &[f32],
        zs: &[f32],
        pix_of: &mut [u32; BLOCK],
        z_bits: &mut [u32; BLOCK],
    ) {
        body(proj, xs, ys, zs, pix_of, z_bits)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    fn avx512(
        proj: &Projection,
        xs: &[f32],
        ys: &[f32],
        zs: &[f32],
        pix_of: &mut [u32; BLOCK],
        z_bits: &mut [u32; BLOCK],
    ) {
        body(proj, xs, ys, zs, pix_of, z_bits)
    }

    #[inline(always)]
    #[allow(unsafe_code)]
    fn body(
        proj: &Projection,
        xs: &[f32],
        ys: &[f32],
        zs: &[f32],
        pix_of: &mut [u32; BLOCK],
        z_bits: &mut [u32; BLOCK],
    ) {
        let pf = &proj.p;
        let (wf, hf) = (proj.width as f32, proj.height as f32);
        let w = proj.width;
        let n = xs.len().min(ys.len()).min(zs.len()).min(BLOCK);
        for i in 0..n {
            let (x, y, zc) = (xs[i], ys[i], zs[i]);
            let z = pf[2][0] * x + pf[2][1] * y + pf[2][2] * zc + pf[2][3];
            let inv_z = 1.0 / z;
            let uh = (pf[0][0] * x + pf[0][1] * y + pf[0][2] * zc + pf[0][3]) * inv_z;
            let vh = (pf[1][0] * x + pf[1][1] * y + pf[1][2] * zc + pf[1][3]) * inv_z;
            // z ≤ 0, NaN and +inf are rejected; uh = u + 0.5 ≥ 0 inside, so truncation is
            // floor (and avoids a libm call per point).
            let inside =
                z > 0.0 && z < f32::INFINITY && uh >= 0.0 && uh < wf && vh >= 0.0 && vh < hf;
            let (uc, vc) = if inside { (uh, vh) } else { (0.0, 0.0) };
            // SAFETY: uc ∈ [0, width) and vc ∈ [0, height) (or both 0), finite, and width,
            // height ≤ i32::MAX (asserted by the caller): in range for i32.
            let (ui, vi) = unsafe { (uc.to_int_unchecked::<i32>(), vc.to_int_unchecked::<i32>()) };
            let p = (vi as u32).wrapping_mul(w).wrapping_add(ui as u32);
            pix_of[i] = if inside { p } else { OUTSIDE };
            z_bits[i] = z.to_bits();
        }
    }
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
        fn every_instruction_set_level_gives_the_same_bytes(
            n in 0usize..700, seed in any::<u64>(), tx in -0.3f64..0.3, ry in -0.3f64..0.3
        ) {
            let (w, h) = (23u32, 17u32);
            let kk = k(w, h);
            let mut state = seed | 1;
            let mut next = || { state ^= state << 13; state ^= state >> 7; state ^= state << 17; state };
            let mut unit = || (next() % 10_000) as f32 / 10_000.0;
            let xyz: Vec<[f32; 3]> = (0..n).map(|i| match i % 50 {
                0 => [f32::NAN, 0.0, 1.0],
                1 => [0.0, 0.0, -1.0],
                2 => [0.0, 0.0, f32::INFINITY],
                3 => [1.0e9, 0.0, 1.0],
                _ => [unit() * 2.0 - 1.0, unit() * 1.6 - 0.8, 0.3 + unit() * 2.0],
            }).collect();
            let rgb: Vec<[u8; 3]> = (0..n).map(|i| [i as u8, (i >> 8) as u8, 7]).collect();
            let cloud = PointCloud::from_points(&xyz, &rgb);
            let mut m = Matrix4::identity();
            let (c, s) = (ry.cos(), ry.sin());
            m[(0, 0)] = c; m[(0, 2)] = s; m[(2, 0)] = -s; m[(2, 2)] = c; m[(0, 3)] = tx;
            let render = |level, fill: u8| {
                let mut out = vec![fill; (3 * w * h) as usize];
                let mut mask = vec![fill; (w * h) as usize];
                let mut scratch = SplatScratch { keys: Vec::new(), clean: false, level };
                let valid = splat_view(&cloud, &m, &kk, w, h, &mut scratch, &mut out, &mut mask);
                (valid, out, mask)
            };
            let reference = render(simd::Level::Baseline, 0);
            for level in simd::available() {
                prop_assert_eq!(&render(level, 9), &reference, "level {:?}", level);
            }
            // Every byte of the outputs is written: the pipeline renders into recycled buffers.
            prop_assert_eq!(&render(simd::Level::Baseline, 0xa5), &reference);
        }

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
            let cloud = if near_first {
                PointCloud::from_points(&[near, far], &[[255, 0, 0], [0, 0, 255]])
            } else {
                PointCloud::from_points(&[far, near], &[[0, 0, 255], [255, 0, 0]])
            };
            let mut out = vec![0u8; 16 * 12 * 3];
            let mut mask = vec![0u8; 16 * 12];
            let valid = splat_view(&cloud, &Matrix4::identity(), &kk, 16, 12, &mut SplatScratch::default(), &mut out, &mut mask);
            prop_assert_eq!(valid, 1);
            let pix = (row * 16 + col) as usize;
            prop_assert_eq!(&out[3 * pix..3 * pix + 3], &[255u8, 0, 0]);
        }
    }

    #[test]
    fn on_an_exact_depth_tie_the_first_point_wins() {
        let kk = k(16, 12);
        let dir = kk.unproject(5.0, 4.0, 1.0);
        let p = [dir[0] as f32 * 2.0, dir[1] as f32 * 2.0, 2.0];
        // Colours chosen so that either order of the packed colours would pick the other one.
        for (first, second) in [([10, 0, 0], [0, 0, 200]), ([0, 0, 200], [10, 0, 0])] {
            let cloud = PointCloud::from_points(&[p, p], &[first, second]);
            let mut out = vec![0u8; 16 * 12 * 3];
            let mut mask = vec![0u8; 16 * 12];
            let mut scratch = SplatScratch::default();
            let valid = splat_view(
                &cloud,
                &Matrix4::identity(),
                &kk,
                16,
                12,
                &mut scratch,
                &mut out,
                &mut mask,
            );
            assert_eq!(valid, 1);
            let pix = 4 * 16 + 5;
            assert_eq!(&out[3 * pix..3 * pix + 3], &first);
        }
    }

    #[test]
    fn a_reused_scratch_gives_what_a_fresh_one_gives() {
        let xyz: Vec<[f32; 3]> = (0..300)
            .map(|i| {
                let (a, b) = ((i % 17) as f32 / 17.0, (i % 13) as f32 / 13.0);
                [a - 0.5, b - 0.5, 1.0 + (i % 7) as f32 * 0.1]
            })
            .collect();
        let rgb: Vec<[u8; 3]> = (0..300).map(|i| [i as u8, 3, (i / 3) as u8]).collect();
        let cloud = PointCloud::from_points(&xyz, &rgb);
        let mut shifted = Matrix4::identity();
        shifted[(0, 3)] = 0.2;
        let render = |scratch: &mut SplatScratch, m: &Matrix4<f64>, (w, h): (u32, u32)| {
            let mut out = vec![0u8; (3 * w * h) as usize];
            let mut mask = vec![0u8; (w * h) as usize];
            let valid = splat_view(&cloud, m, &k(w, h), w, h, scratch, &mut out, &mut mask);
            (valid, out, mask)
        };
        let mut reused = SplatScratch::default();
        // The same size three times, then a different size after the others.
        for (m, size) in [
            (Matrix4::identity(), (20, 15)),
            (shifted, (20, 15)),
            (Matrix4::identity(), (20, 15)),
            (shifted, (8, 6)),
        ] {
            assert_eq!(
                render(&mut reused, &m, size),
                render(&mut SplatScratch::default(), &m, size)
            );
        }
    }

    #[test]
    fn points_behind_or_outside_are_dropped() {
        let kk = k(8, 8);
        let cloud = PointCloud::from_points(
            &[[0.0, 0.0, -1.0], [100.0, 0.0, 1.0], [0.0, 0.0, 0.0]],
            &[[1, 1, 1]; 3],
        );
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

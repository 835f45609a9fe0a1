//! Crack-free reprojection of an RGB-D frame into a perturbed camera through a triangle mesh:
//! the alternative to the point splat of [`crate::splat`], which leaves one-pixel cracks
//! wherever the moved camera magnifies the surface.
//!
//! # Conventions (docs/FORMAT.md, "Conventions")
//! - Camera frame OpenCV: x right, y down, z forward; depth is z, not ray length.
//! - A transform `a_from_b` maps points in frame b into frame a; `cam_k_from_cam` maps the
//!   source camera's points into view k's camera.
//! - Pixel (col, row) has its centre at integer coordinates; the image spans
//!   `[-0.5, W-0.5] × [-0.5, H-0.5]`. `K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]`,
//!   `u = (fx·x + s·y)/z + cx`, `v = fy·y/z + cy`; unprojection `p = d · K⁻¹ · [col, row, 1]ᵀ`.
//! - Invalid depth: not finite or ≤ 0 (also a pixel whose unprojected x or y overflows f32).
//! - Output: RGB u8 row-major, mask u8 (1 valid, 0 empty), empty pixels black; the return value
//!   is the number of valid pixels (coverage: [`crate::splat::coverage`]).
//!
//! # The mesh
//! Vertices are the unprojected valid pixels (source camera frame, [`MeshSurface`]). Each 2×2
//! quad of pixels `a b / c d` is split on the diagonal with the smaller depth difference (a
//! diagonal with an invalid end counts as infinitely different; on a tie, `a–d`) into two
//! triangles; a triangle with an invalid vertex is dropped, and so is one that spans a depth
//! discontinuity: `z_max − z_min > z_min · max(τ, k / f)` over its three source depths, with
//! `τ` = [`MeshParams::depth_rtol`], `k` = [`MeshParams::footprint_k`] and `f = √(fx·fy)` the
//! source focal length in pixels (so `k / f` is k pixel footprints, relative). Foreground
//! therefore never smears onto background.
//!
//! **Boundary cells.** A mesh through pixel centres stops half a pixel short of what the
//! source saw: at the image border, around invalid pixels and on both sides of every cut. Each
//! quad is divided into four cells (the quarter nearest each corner, each split into two
//! half-cells by the line from the corner to the quad centre). A half-cell of a valid corner
//! that no emitted triangle covers is drawn as a *patch* triangle (corner, edge midpoint, quad
//! centre) in the corner's flat colour, so every valid pixel covers its whole footprint, as a
//! splatted point does at 1×, and the surface ends at the midline between a foreground and a
//! background pixel. Patch points on an edge to a connected neighbour (pairwise test as above)
//! are the 3D midpoint of the edge (so patches meet the neighbouring quad's triangles and each
//! other without a gap); otherwise they are the pixel position unprojected at the corner's
//! own depth. The quad-centre point is shared by the corners of one connected component (the
//! 3D midpoint of the diagonal when the component holds both connected diagonal ends, else the
//! quad centre unprojected at the component's mean depth). The quads around the image (one
//! ring outside it) count their outside corners as invalid.
//!
//! # Rasterization
//! Vertices are projected (f32, as the splat) into fixed point with 8 sub-pixel bits (round to
//! nearest) and rasterized with integer edge functions and the top-left fill rule
//! ([`raster`]): triangles that share an edge cover every sample exactly once. A quad whose
//! corners are all valid and connected and whose samples fit a 2×2 box (nearly every quad near
//! the source resolution) takes a fast path with the same edge functions and shading, so the
//! bytes do not depend on the path. Depth (1/z) and colour (c/z) are
//! interpolated perspective-correctly; the nearest sample wins, and on an exact depth tie the
//! triangle drawn first (quads in row-major order from the ring's top-left, in a quad its
//! triangles before its patches). Culling: a triangle with a vertex at view depth ≤
//! [`NEAR_PLANE_M`] or projecting beyond ±[`raster::GUARD_PX`] pixels (no fixed-point
//! overflow) is dropped, and so is a triangle whose winding flipped in the view (it is seen
//! edge-on or from behind: the source saw its front, so in a view near the source only a
//! surface seen at grazing angles flips, and what lies behind it is what the view should see).
//! Each view is rendered on one thread; the result is a pure function of the inputs.
//!
//! # Filtering
//! When the output is smaller than the source, colour is area-averaged: the view is rendered
//! at an integer supersampling factor per axis, `s = clamp(ceil(source / output), 1, 4)`
//! ([`supersampling`]), with K scaled by [`Intrinsics::scaled`] (subsamples at the centres of
//! an s×s grid in each output pixel), and box-averaged: a pixel is valid when at least half of
//! its subsamples are covered, and its colour is the rounded mean of the covered subsamples.
//!
//! The hot loop allocates nothing in steady state: the projected vertices and the z-buffer
//! live in a [`MeshScratch`] that a worker reuses across views; the vertex rows are projected
//! as the quad rows reach them. What does not depend on the view is computed once per
//! surface and threshold: every quad's classification (all corners valid and connected, which
//! diagonal) and the boundary patches (their points, and the quads that have them,
//! classified). Where the CPU has AVX2 ([`simd`], detected at run time) the vertices are
//! projected and interior quads run 8 at a time (the kernel writes the z-buffer itself for a
//! chunk without a fallback quad), the patch triangles' samples are found 8 at a time before
//! drawing, and the resolve pass takes 8 samples at a time, all with the same bytes as the
//! scalar path (and the same z-buffer: the tests compare it).

mod raster;
mod simd;
mod topology;

#[cfg(test)]
mod tests;

use crate::camera::Intrinsics;
use crate::splat::resolve_keys;
use nalgebra::Matrix4;
pub use raster::NEAR_PLANE_M;
use raster::{Fixed, GUARD_PX, SUB};

/// Parameters of the mesh (recorded in the bank config).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MeshParams {
    /// τ: a triangle is cut when `z_max − z_min > z_min · max(τ, k / f)` (relative depth
    /// tolerance).
    pub depth_rtol: f32,
    /// k: the same tolerance in source pixel footprints (`k / f`, f the source focal length in
    /// pixels), which lets steep but continuous surfaces stay connected at long focal lengths.
    pub footprint_k: f32,
}

/// Default τ, MoGe's rtol 0.04, kept by the benchmark (docs/FIDELITY.md): smaller values cut
/// continuous surfaces seen at grazing angles (interior cracks 0.27 % at τ = 0.01), larger ones
/// start to connect real steps and smear foreground (unseen drawn +40 % at τ = 0.08).
pub const DEFAULT_DEPTH_RTOL: f32 = 0.04;
/// Default k, MVE's footprint factor 5 (docs/FIDELITY.md): it binds only for source focal
/// lengths below k / τ = 125 px, where it keeps surfaces up to about 79° incidence connected.
pub const DEFAULT_FOOTPRINT_K: f32 = 5.0;
/// Largest supersampling factor per axis.
pub const MAX_SUPERSAMPLING: u32 = 4;

impl Default for MeshParams {
    fn default() -> Self {
        MeshParams {
            depth_rtol: DEFAULT_DEPTH_RTOL,
            footprint_k: DEFAULT_FOOTPRINT_K,
        }
    }
}

impl MeshParams {
    /// Checks that both are finite and ≥ 0.
    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in [
            ("depth_rtol", self.depth_rtol),
            ("footprint_k", self.footprint_k),
        ] {
            if !v.is_finite() || v < 0.0 {
                return Err(format!("mesh {name} must be a finite number ≥ 0, got {v}"));
            }
        }
        Ok(())
    }

    /// `max(τ, k / f)` for a source focal length of `focal_px` pixels.
    pub fn relative_threshold(&self, focal_px: f64) -> f32 {
        let k_over_f = (f64::from(self.footprint_k) / focal_px) as f32;
        let t = self.depth_rtol.max(k_over_f);
        // NaN parameters connect nothing (as a threshold of 0 would) rather than everything.
        if t.is_nan() { 0.0 } else { t }
    }
}

/// The supersampling factors `(sx, sy)` for rendering a `src_w × src_h` surface at
/// `out_w × out_h`: `clamp(ceil(src / out), 1, 4)` per axis.
pub fn supersampling(src_w: u32, src_h: u32, out_w: u32, out_h: u32) -> (u32, u32) {
    let f = |s: u32, o: u32| {
        if o == 0 {
            1
        } else {
            s.div_ceil(o).clamp(1, MAX_SUPERSAMPLING)
        }
    };
    (f(src_w, out_w), f(src_h, out_h))
}

/// The vertices of one frame's mesh: every pixel of the depth map unprojected into the source
/// camera frame (metres), with its colour. Invalid pixels are kept in the grid with `z = 0`.
#[derive(Clone, Debug)]
pub struct MeshSurface {
    width: u32,
    height: u32,
    k: Intrinsics,
    /// Unique per filling (so a [`MeshScratch`] can tell surfaces apart; a clone keeps it,
    /// and its contents).
    id: u64,
    x: Vec<f32>,
    y: Vec<f32>,
    /// Depth; 0 marks an invalid pixel.
    z: Vec<f32>,
    /// `r | g << 8 | b << 16`.
    rgb: Vec<u32>,
}

impl Default for MeshSurface {
    fn default() -> Self {
        MeshSurface {
            width: 0,
            height: 0,
            k: Intrinsics {
                fx: 1.0,
                fy: 1.0,
                cx: 0.0,
                cy: 0.0,
                skew: 0.0,
            },
            id: next_surface_id(),
            x: Vec::new(),
            y: Vec::new(),
            z: Vec::new(),
            rgb: Vec::new(),
        }
    }
}

/// A fresh [`MeshSurface::id`].
fn next_surface_id() -> u64 {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
}

impl MeshSurface {
    /// Unprojects every valid pixel of `depth_m` (row-major `width × height`) with
    /// `p = d · K⁻¹ · [col, row, 1]ᵀ`, taking colours from `rgb` (row-major RGB u8).
    /// Panics if the slices do not have `width · height` (· 3) elements.
    pub fn from_depth(
        depth_m: &[f32],
        rgb: &[u8],
        width: u32,
        height: u32,
        k: &Intrinsics,
    ) -> Self {
        let mut s = MeshSurface::default();
        s.fill_from_depth(depth_m, rgb, width, height, k);
        s
    }

    /// [`MeshSurface::from_depth`] into this surface, reusing its memory.
    pub fn fill_from_depth(
        &mut self,
        depth_m: &[f32],
        rgb: &[u8],
        width: u32,
        height: u32,
        k: &Intrinsics,
    ) {
        let n = (width as usize) * (height as usize);
        assert_eq!(depth_m.len(), n, "depth has the wrong size");
        assert_eq!(rgb.len(), 3 * n, "rgb has the wrong size");
        self.width = width;
        self.height = height;
        self.k = *k;
        self.id = next_surface_id();
        for v in [&mut self.x, &mut self.y, &mut self.z] {
            v.clear();
            v.reserve(n);
        }
        self.rgb.clear();
        self.rgb.reserve(n);
        let w = width as usize;
        if n == 0 {
            return;
        }
        for (row, (depth_row, rgb_row)) in depth_m
            .chunks_exact(w)
            .zip(rgb.chunks_exact(3 * w))
            .enumerate()
        {
            let yr = (row as f64 - k.cy) / k.fy;
            let x0 = (-k.cx - k.skew * yr) / k.fx;
            for (col, (&d, c)) in depth_row.iter().zip(rgb_row.chunks_exact(3)).enumerate() {
                let df = f64::from(d);
                let x = ((x0 + col as f64 / k.fx) * df) as f32;
                let y = (yr * df) as f32;
                let valid = d.is_finite() && d > 0.0 && x.is_finite() && y.is_finite();
                let (x, y, z) = if valid { (x, y, d) } else { (0.0, 0.0, 0.0) };
                self.x.push(x);
                self.y.push(y);
                self.z.push(z);
                self.rgb.push(u32::from_le_bytes([c[0], c[1], c[2], 0]));
            }
        }
    }

    /// Width of the source depth map, pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height of the source depth map, pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// Number of valid vertices.
    pub fn valid_vertices(&self) -> usize {
        self.z.iter().filter(|&&z| z > 0.0).count()
    }

    /// Source focal length in pixels, `√(fx·fy)`.
    pub fn focal_px(&self) -> f64 {
        (self.k.fx * self.k.fy).sqrt()
    }

    fn point(&self, i: usize) -> [f32; 3] {
        [self.x[i], self.y[i], self.z[i]]
    }
}

/// Reusable per-worker buffers: projected vertices and the z-buffer of (super)samples.
///
/// A z-buffer entry is one `u64`: `(u32::MAX − bits(1/z)) << 32 | rgb` (1/z as positive f32
/// bits order like the values, so a smaller key is nearer), [`EMPTY`] when uncovered. A sample
/// is replaced only by a strictly nearer one, in drawing order.
pub struct MeshScratch {
    keys: Vec<u64>,
    /// Whether every key is [`EMPTY`] (the resolve pass leaves them so).
    clean: bool,
    /// Projected vertices: fixed-point x (or [`UNUSABLE`]), fixed-point y, 1/z.
    vx: Vec<i32>,
    vy: Vec<i32>,
    viz: Vec<f32>,
    /// Instruction-set level of the quad fast path, detected once per scratch.
    level: simd::Level,
    /// The boundary patches of the last surface drawn (they do not depend on the view).
    patches: topology::PatchCache,
    /// Test builds: how many triangles covered each sample (before the depth test).
    #[cfg(test)]
    hits: Vec<u32>,
    /// Test builds: draw every quad through the general per-triangle raster.
    #[cfg(test)]
    general_only: bool,
    /// Test builds: the z-buffer of the last view before it was resolved (depth and colour of
    /// every sample, so tests compare depths too, not only the output bytes).
    #[cfg(test)]
    last_keys: Vec<u64>,
}

impl Default for MeshScratch {
    fn default() -> Self {
        MeshScratch {
            keys: Vec::new(),
            clean: false,
            vx: Vec::new(),
            vy: Vec::new(),
            viz: Vec::new(),
            level: simd::best(),
            patches: topology::PatchCache::default(),
            #[cfg(test)]
            hits: Vec::new(),
            #[cfg(test)]
            general_only: false,
            #[cfg(test)]
            last_keys: Vec::new(),
        }
    }
}

const EMPTY: u64 = u64::MAX;
const DEPTH_HALF: u64 = 0xffff_ffff_0000_0000;
/// Fixed-point x of a vertex that is invalid, behind the near plane or beyond the guard band.
const UNUSABLE: i32 = i32::MIN;

/// Renders `surface` into the camera `cam_k_from_cam` (relative to the surface's source camera)
/// with intrinsics `k_out` at `width × height`, writing RGB (row-major, 3 bytes a pixel) into
/// `rgb_out` and the mask (1 valid, 0 empty) into `mask_out`; empty pixels are black. Returns the
/// number of valid pixels. Every byte of both outputs is written.
///
/// Panics if the output slices have the wrong size or the image is too large to index.
#[allow(clippy::too_many_arguments)]
pub fn render_mesh_view(
    surface: &MeshSurface,
    cam_k_from_cam: &Matrix4<f64>,
    k_out: &Intrinsics,
    width: u32,
    height: u32,
    params: &MeshParams,
    scratch: &mut MeshScratch,
    rgb_out: &mut [u8],
    mask_out: &mut [u8],
) -> u64 {
    let n_pix = (width as usize) * (height as usize);
    assert_eq!(rgb_out.len(), 3 * n_pix, "rgb_out has the wrong size");
    assert_eq!(mask_out.len(), n_pix, "mask_out has the wrong size");
    let (sx, sy) = supersampling(surface.width, surface.height, width, height);
    let (ws, hs) = (width * sx, height * sy);
    assert!(
        ws <= i32::MAX as u32 && hs <= i32::MAX as u32,
        "image too large: {width}x{height}"
    );
    let k_ss = if (sx, sy) == (1, 1) {
        *k_out
    } else {
        k_out.scaled(width, height, ws, hs)
    };
    let n_samples = n_pix * (sx * sy) as usize;
    // Spare keys after the samples take the quad kernel's writes for lanes without one.
    if !scratch.clean || scratch.keys.len() != n_samples + simd::SPARE_KEYS {
        scratch.keys.clear();
        scratch.keys.resize(n_samples + simd::SPARE_KEYS, EMPTY);
    }
    #[cfg(test)]
    {
        scratch.hits.clear();
        scratch.hits.resize(n_samples, 0);
    }
    scratch.clean = false;
    if n_samples > 0 {
        let view = View::new(cam_k_from_cam, &k_ss, ws, hs);
        let threshold = params.relative_threshold(surface.focal_px());
        scratch.patches.prepare(scratch.level, surface, threshold);
        scratch.patches.project(scratch.level, &view);
        let mut verts = VertexRows::new(
            scratch.level,
            surface,
            &view,
            [&mut scratch.vx, &mut scratch.vy],
            &mut scratch.viz,
        );
        let mut target = Target {
            keys: &mut scratch.keys,
            #[cfg(test)]
            hits: &mut scratch.hits,
            #[cfg(test)]
            general_only: scratch.general_only,
        };
        topology::draw_at(
            surface,
            &mut verts,
            &view,
            threshold,
            scratch.level,
            &scratch.patches,
            &mut target,
        );
    }
    #[cfg(test)]
    {
        scratch.last_keys.clear();
        scratch
            .last_keys
            .extend_from_slice(&scratch.keys[..n_samples]);
    }
    let valid = resolve_at(
        scratch.level,
        &mut scratch.keys[..n_samples],
        sx,
        sy,
        width,
        height,
        rgb_out,
        mask_out,
    );
    scratch.clean = true;
    valid
}

/// The view camera: `P = K · [R | t]` (3×4, f32 as in the splat) and the (super)sample grid
/// size.
pub(crate) struct View {
    p: [[f32; 4]; 3],
    pub(crate) width: u32,
    pub(crate) height: u32,
}

impl View {
    fn new(cam_k_from_cam: &Matrix4<f64>, k: &Intrinsics, width: u32, height: u32) -> Self {
        let rt = cam_k_from_cam.fixed_view::<3, 4>(0, 0).into_owned();
        let p = k.matrix() * rt;
        View {
            p: std::array::from_fn(|i| std::array::from_fn(|j| p[(i, j)] as f32)),
            width,
            height,
        }
    }

    /// Projects a source-frame point (f32, as the splat): fixed-point (x, y) rounded to
    /// nearest, and 1/z; x is
    /// [`UNUSABLE`] when z ≤ the near plane, anything is not finite, or the point lands beyond
    /// the guard band. Branch-free (the vertex pass vectorizes), and the same arithmetic for
    /// every caller, so a point shared by two triangles projects to the same bits.
    #[inline(always)]
    pub(crate) fn project(&self, p: [f32; 3]) -> (i32, i32, f32) {
        const SUBF: f32 = SUB as f32;
        let pm = &self.p;
        let (x, y, z) = (p[0], p[1], p[2]);
        let zc = pm[2][0] * x + pm[2][1] * y + pm[2][2] * z + pm[2][3];
        let inv = 1.0 / zc;
        let u = (pm[0][0] * x + pm[0][1] * y + pm[0][2] * z + pm[0][3]) * inv;
        let v = (pm[1][0] * x + pm[1][1] * y + pm[1][2] * z + pm[1][3]) * inv;
        let ok = zc > NEAR_PLANE_M as f32 && u.abs() < GUARD_PX && v.abs() < GUARD_PX;
        let (u, v) = if ok { (u, v) } else { (0.0, 0.0) };
        (
            if ok {
                round_nearest(u * SUBF)
            } else {
                UNUSABLE
            },
            round_nearest(v * SUBF),
            inv,
        )
    }
}

/// `x` rounded to the nearest integer (ties to even), for |x| < 2^31, without a libm call or a
/// saturating conversion (so the vertex pass vectorizes): adding 1.5·2^52 in f64 leaves the
/// rounded integer in the low mantissa bits, two's complement.
#[inline(always)]
fn round_nearest(x: f32) -> i32 {
    const MAGIC: f64 = 6_755_399_441_055_744.0;
    (f64::from(x) + MAGIC).to_bits() as i32
}

/// The projected vertices of a view, projected row by row as drawing reaches them into a ring
/// of two rows (vertex row r in slot r % 2), so the quads read them from cache and the
/// projections never travel to memory.
pub(crate) struct VertexRows<'a> {
    level: simd::Level,
    surface: &'a MeshSurface,
    view: &'a View,
    x: &'a mut [i32],
    y: &'a mut [i32],
    iz: &'a mut [f32],
    /// Rows projected so far.
    done: usize,
}

impl<'a> VertexRows<'a> {
    /// Sizes the ring for `surface`'s rows (projecting none yet).
    pub(crate) fn new(
        level: simd::Level,
        surface: &'a MeshSurface,
        view: &'a View,
        out_xy: [&'a mut Vec<i32>; 2],
        out_iz: &'a mut Vec<f32>,
    ) -> Self {
        let n = 2 * surface.width as usize;
        let [out_x, out_y] = out_xy;
        // Every entry is written before it is read: only the length needs setting.
        out_x.resize(n, 0);
        out_y.resize(n, 0);
        out_iz.resize(n, 0.0);
        VertexRows {
            level,
            surface,
            view,
            x: out_x,
            y: out_y,
            iz: out_iz,
            done: 0,
        }
    }

    /// The projections of quad row `qr`'s corners: vertex rows `qr` and `qr + 1` (those in
    /// the image; −1 ≤ qr < height), projecting them if they are not yet. Rows go in order:
    /// a row projected overwrites the one two above.
    pub(crate) fn quad_row(&mut self, qr: i64) -> Projected<'_> {
        let (w, h) = (self.surface.width as usize, self.surface.height as usize);
        let rows = ((qr + 2).max(0) as usize).min(h);
        while self.done < rows {
            let r = self.done;
            let (src, slot) = (r * w..r * w + w, (r % 2) * w..(r % 2) * w + w);
            let s = self.surface;
            project_points_at(
                self.level,
                [&s.x[src.clone()], &s.y[src.clone()], &s.z[src]],
                self.view,
                [&mut self.x[slot.clone()], &mut self.y[slot.clone()]],
                &mut self.iz[slot],
            );
            self.done += 1;
        }
        let top = qr.max(0) as usize;
        let bottom = (qr + 1) as usize;
        Projected {
            x: self.x,
            y: self.y,
            iz: self.iz,
            top_start: top * w,
            top_slot: (top % 2) * w,
            bottom_start: bottom * w,
            bottom_slot: (bottom % 2) * w,
        }
    }
}

/// [`project_points`] at `level`: the AVX2 kernel ([`simd::project`], the same bits) for
/// groups of 8, the scalar loop for the rest. The outputs have the length of the points.
pub(crate) fn project_points_at(
    level: simd::Level,
    src: [&[f32]; 3],
    view: &View,
    out_xy: [&mut [i32]; 2],
    out_iz: &mut [f32],
) {
    let [out_x, out_y] = out_xy;
    let done = match level {
        simd::Level::Baseline => 0,
        #[cfg(target_arch = "x86_64")]
        simd::Level::Avx2 => simd::project(level, src, &view.p, [&mut *out_x, &mut *out_y], out_iz),
    };
    project_points(
        src.map(|v| &v[done..]),
        view,
        [&mut out_x[done..], &mut out_y[done..]],
        &mut out_iz[done..],
    );
}

/// Projects the points `(x, y, z)` of `src` into fixed-point x, y ([`Projected`]'s layout)
/// and 1/z; a point with z ≤ 0 (an invalid source point) is unusable whatever it projects to.
fn project_points(src: [&[f32]; 3], view: &View, out_xy: [&mut [i32]; 2], out_iz: &mut [f32]) {
    let [xs, ys, zs] = src;
    let [out_x, out_y] = out_xy;
    let it = xs
        .iter()
        .zip(ys)
        .zip(zs)
        .zip(out_x.iter_mut())
        .zip(out_y.iter_mut())
        .zip(out_iz.iter_mut());
    for (((((&x, &y), &z), ox), oy), oiz) in it {
        let (px, py, iz) = view.project([x, y, z]);
        *ox = if z > 0.0 { px } else { UNUSABLE };
        *oy = py;
        *oiz = iz;
    }
}

/// Colour of a triangle's samples.
#[derive(Clone, Copy)]
pub(crate) enum Shade {
    /// Perspective-correct interpolation of the three vertex colours.
    Smooth([u32; 3]),
    /// One colour (boundary patches).
    Flat(u32),
}

/// Where triangles are drawn: the z-buffer (and, in tests, the coverage counts).
pub(crate) struct Target<'a> {
    /// The z-buffer, one key per sample, and [`simd::SPARE_KEYS`] spare keys at the end that
    /// the quad kernel writes for its lanes without a sample (never read).
    keys: &'a mut [u64],
    #[cfg(test)]
    hits: &'a mut [u32],
    #[cfg(test)]
    general_only: bool,
}

/// The projected vertices of a view.
///
/// They are a ring of two vertex rows ([`VertexRows`]): the top and bottom row of one quad
/// row, at `top_slot` and `bottom_slot`; [`Projected::slot`] maps a surface index to them.
pub(crate) struct Projected<'a> {
    x: &'a [i32],
    y: &'a [i32],
    iz: &'a [f32],
    /// Surface index of the first vertex of the top row, and its place in the ring.
    top_start: usize,
    top_slot: usize,
    /// The same for the bottom row.
    bottom_start: usize,
    bottom_slot: usize,
}

impl Projected<'_> {
    /// The ring index of surface vertex `i` (in the top or bottom row of the quad row).
    #[inline(always)]
    pub(crate) fn slot(&self, i: usize) -> usize {
        if i >= self.bottom_start {
            i - self.bottom_start + self.bottom_slot
        } else {
            i - self.top_start + self.top_slot
        }
    }

    /// Surface vertex `i` in fixed point with its 1/z, or `None` when unusable.
    #[inline(always)]
    pub(crate) fn get(&self, i: usize) -> Option<(Fixed, f32)> {
        let j = self.slot(i);
        let x = self.x[j];
        (x != UNUSABLE).then(|| ((i64::from(x), i64::from(self.y[j])), self.iz[j]))
    }
}

/// Rasterizes one triangle (fixed-point vertices, 1/z per vertex) into the z-buffer.
#[inline(always)]
pub(crate) fn draw_triangle(
    target: &mut Target<'_>,
    view: &View,
    v: &[Fixed; 3],
    iz: [f32; 3],
    shade: Shade,
) {
    if let Some(bx) = raster::sample_box(v, view.width, view.height) {
        draw_in_box(target, view.width, v, iz, shade, &bx);
    }
}

/// [`draw_triangle`] over the samples of `bx` (see [`raster::raster_in_box`]).
#[inline(always)]
pub(crate) fn draw_in_box(
    target: &mut Target<'_>,
    width: u32,
    v: &[Fixed; 3],
    iz: [f32; 3],
    shade: Shade,
    bx: &raster::SampleBox,
) {
    raster::raster_in_box(v, bx, width, |idx, e| {
        let area = (e[0] + e[1] + e[2]) as f32;
        target.sample(
            idx,
            [e[0] as f32, e[1] as f32, e[2] as f32],
            area,
            iz,
            shade,
        );
    });
}

impl Target<'_> {
    /// Shades sample `idx` of a triangle with barycentric weights `e` (the edge functions
    /// opposite each vertex, ≥ 0, summing to twice the area) and depth-tests it: 1/z is
    /// interpolated linearly in the image, colour as c/z over 1/z (perspective-correct). Every
    /// path of the renderer shades through this one function, so a sample's bits do not depend
    /// on which path drew it.
    #[inline(always)]
    pub(crate) fn sample(
        &mut self,
        idx: usize,
        e: [f32; 3],
        area: f32,
        iz: [f32; 3],
        shade: Shade,
    ) {
        #[cfg(test)]
        {
            self.hits[idx] += 1;
        }
        let (a, d, depth) = depth_of(e, area, iz);
        let depth_key = u64::from(depth) << 32;
        let slot = &mut self.keys[idx];
        if depth_key >= (*slot & DEPTH_HALF) {
            return;
        }
        let rgb = match shade {
            Shade::Flat(c) => c,
            Shade::Smooth(c) => {
                let r = area * d;
                let b = [c[0].to_le_bytes(), c[1].to_le_bytes(), c[2].to_le_bytes()];
                let ch = |k: usize| {
                    let val = (a[0] * f32::from(b[0][k])
                        + a[1] * f32::from(b[1][k])
                        + a[2] * f32::from(b[2][k]))
                        * r;
                    // Round to nearest (even) by the 2^23 trick: val is in [0, 255] up to
                    // rounding, so the low mantissa bits are the rounded value; out-of-range
                    // junk from degenerate input stays junk, never a panic.
                    (val + 8_388_608.0).to_bits() & 0xff
                };
                ch(0) | ch(1) << 8 | ch(2) << 16
            }
        };
        *slot = depth_key | u64::from(rgb);
    }

    /// The depth test and write of [`Target::sample`] for a sample already shaded (the
    /// depth half of its key and its colour).
    #[inline(always)]
    pub(crate) fn store(&mut self, idx: usize, depth: u32, rgb: u32) {
        #[cfg(test)]
        {
            self.hits[idx] += 1;
        }
        let slot = &mut self.keys[idx];
        if u64::from(depth) < *slot >> 32 {
            *slot = u64::from(depth) << 32 | u64::from(rgb);
        }
    }
}

/// The depth half of a sample's key (`u32::MAX − bits(1/z)`) for barycentric weights `e`
/// summing to `area` and vertex 1/z `iz`, with the terms [`Target::sample`] shades colour
/// from: `a = e·iz` and `d = 1 / (Σa · area)`. Every scalar path computes depth here, and the
/// AVX2 kernels with the same operations in the same order.
#[inline(always)]
pub(crate) fn depth_of(e: [f32; 3], area: f32, iz: [f32; 3]) -> ([f32; 3], f32, u32) {
    let a = [e[0] * iz[0], e[1] * iz[1], e[2] * iz[2]];
    let sum = a[0] + a[1] + a[2];
    // One division for both quotients: 1/z = sum / area, colour = Σ a·c / sum.
    let d = 1.0 / (sum * area);
    let z_inv = sum * sum * d;
    (a, d, u32::MAX.saturating_sub(z_inv.to_bits()))
}

/// [`resolve`] compiled for `level`.
#[allow(unsafe_code, clippy::too_many_arguments)]
fn resolve_at(
    level: simd::Level,
    keys: &mut [u64],
    sx: u32,
    sy: u32,
    width: u32,
    height: u32,
    rgb_out: &mut [u8],
    mask_out: &mut [u8],
) -> u64 {
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    #[allow(clippy::too_many_arguments)]
    fn avx2(
        keys: &mut [u64],
        sx: u32,
        sy: u32,
        width: u32,
        height: u32,
        rgb_out: &mut [u8],
        mask_out: &mut [u8],
    ) -> u64 {
        if (sx, sy) != (1, 1) {
            return resolve(keys, sx, sy, width, height, rgb_out, mask_out);
        }
        let (valid, done) = simd::resolve_groups(simd::Level::Avx2, keys, rgb_out, mask_out);
        valid
            + resolve_keys(
                &mut keys[done..],
                &mut rgb_out[3 * done..],
                &mut mask_out[done..],
            )
    }
    match level {
        simd::Level::Baseline => resolve(keys, sx, sy, width, height, rgb_out, mask_out),
        // SAFETY: `Avx2` comes only from `simd::available()`, which checked the CPU.
        #[cfg(target_arch = "x86_64")]
        simd::Level::Avx2 => unsafe { avx2(keys, sx, sy, width, height, rgb_out, mask_out) },
    }
}

/// Writes the output from the z-buffer (box-averaging `sx × sy` subsamples per pixel) and
/// resets every key to [`EMPTY`]. Returns the number of valid pixels.
#[inline(always)]
fn resolve(
    keys: &mut [u64],
    sx: u32,
    sy: u32,
    width: u32,
    height: u32,
    rgb_out: &mut [u8],
    mask_out: &mut [u8],
) -> u64 {
    if (sx, sy) == (1, 1) {
        return resolve_keys(keys, rgb_out, mask_out);
    }
    let mut valid = 0u64;
    let (w, sx, sy) = (width as usize, sx as usize, sy as usize);
    let ws = w * sx;
    let needed = (sx * sy) as u32;
    for row in 0..height as usize {
        for col in 0..w {
            let (mut n, mut sum) = (0u32, [0u32; 3]);
            for r in 0..sy {
                let start = (row * sy + r) * ws + col * sx;
                for slot in &mut keys[start..start + sx] {
                    let key = std::mem::replace(slot, EMPTY);
                    if key != EMPTY {
                        let b = (key as u32).to_le_bytes();
                        n += 1;
                        sum[0] += u32::from(b[0]);
                        sum[1] += u32::from(b[1]);
                        sum[2] += u32::from(b[2]);
                    }
                }
            }
            let pix = row * w + col;
            let hit = 2 * n >= needed;
            let out = &mut rgb_out[3 * pix..3 * pix + 3];
            if hit {
                for (o, s) in out.iter_mut().zip(sum) {
                    *o = ((s + n / 2) / n) as u8;
                }
            } else {
                out.fill(0);
            }
            mask_out[pix] = u8::from(hit);
            valid += u64::from(hit);
        }
    }
    valid
}

//! The mesh of a depth grid, quad by quad: the two triangles of each 2×2 quad (diagonal choice,
//! validity and discontinuity cut) and the boundary patches of the half-cells no triangle
//! covers (see the module doc of [`super`]).

use super::simd::{self, Chunk, LANES, Lanes, Level, PATCH_GENERAL as GENERAL, PatchSamples};
use super::{MeshSurface, Projected, Shade, Target, UNUSABLE, VertexRows, View, draw_triangle};
use crate::camera::Intrinsics;
use crate::mesh::raster::{SUB, SUB_BITS};

/// Corner offsets (col, row) within a quad: a (top-left), b (top-right), c (bottom-left),
/// d (bottom-right).
const OFFS: [(i64, i64); 4] = [(0, 0), (1, 0), (0, 1), (1, 1)];
/// The two triangles of each split (0: diagonal a–d, 1: diagonal b–c), as corner triples
/// positively oriented in the source image.
const TRIS: [[[usize; 3]; 2]; 2] = [[[0, 1, 3], [0, 3, 2]], [[0, 1, 2], [1, 3, 2]]];
/// The diagonal of each split, directed as it runs in the split's second triangle (a → d in
/// a, d, c; c → b in b, d, c): a sample on its inner side can only be in that triangle.
const DIAG_IN_SECOND: [(usize, usize); 2] = [(0, 3), (2, 1)];
/// The diagonal of each split.
const DIAG: [(usize, usize); 2] = [(0, 3), (1, 2)];
/// Per split and corner: which of the split's two triangles holds the corner's horizontal and
/// vertical half-cell.
const HALF: [[[usize; 2]; 4]; 2] = [
    [[0, 1], [0, 0], [1, 1], [1, 0]],
    [[0, 0], [0, 1], [1, 0], [1, 1]],
];
/// Horizontal and vertical neighbour of each corner.
const NH: [usize; 4] = [1, 0, 3, 2];
const NV: [usize; 4] = [2, 3, 0, 1];
/// Offset (pixels) from each corner to the quad centre.
const TOWARD: [(f64, f64); 4] = [(0.5, 0.5), (-0.5, 0.5), (0.5, -0.5), (-0.5, -0.5)];

/// [`crate::mesh::raster::edge`] for small relative coordinates.
#[inline(always)]
fn edge32(a: (i32, i32), b: (i32, i32), p: (i32, i32)) -> i32 {
    (b.0 - a.0) * (p.1 - a.1) - (b.1 - a.1) * (p.0 - a.0)
}

/// [`crate::mesh::raster::bias`] for small relative coordinates.
#[inline(always)]
fn bias32(a: (i32, i32), b: (i32, i32)) -> i32 {
    let top = a.1 == b.1 && b.0 > a.0;
    let left = b.1 < a.1;
    if top || left { 0 } else { -1 }
}

/// Whether a triangle with these source depths spans a discontinuity.
#[inline(always)]
fn cut(z: [f32; 3], threshold: f32) -> bool {
    // Depths are finite and ≥ 0 (the surface stores 0 for invalid), so plain comparisons do
    // (f32::min's NaN handling costs several instructions each).
    let min = |a: f32, b: f32| if a < b { a } else { b };
    let max = |a: f32, b: f32| if a > b { a } else { b };
    let lo = min(min(z[0], z[1]), z[2]);
    let hi = max(max(z[0], z[1]), z[2]);
    hi - lo > lo * threshold
}

/// The pairwise form of [`cut`]: whether two valid depths belong to one surface.
#[inline(always)]
fn connected(a: f32, b: f32, threshold: f32) -> bool {
    (a - b).abs() <= (if a < b { a } else { b }) * threshold
}

fn mid(p: [f32; 3], q: [f32; 3]) -> [f32; 3] {
    [
        (p[0] + q[0]) * 0.5,
        (p[1] + q[1]) * 0.5,
        (p[2] + q[2]) * 0.5,
    ]
}

/// Draws the whole mesh of `surface` into `target`, at the widest instruction-set level.
#[cfg(test)]
pub(super) fn draw(
    surface: &MeshSurface,
    verts: &mut VertexRows<'_>,
    view: &View,
    threshold: f32,
    target: &mut Target<'_>,
) {
    let mut patches = PatchCache::default();
    patches.prepare(simd::best(), surface, threshold);
    patches.project(simd::best(), view);
    draw_at(
        surface,
        verts,
        view,
        threshold,
        simd::best(),
        &patches,
        target,
    );
}

/// Draws the whole mesh of `surface` into `target`, interior quads at `level`, projecting
/// the vertex rows as the quad rows reach them; `patches` must be prepared for `surface` and
/// `threshold` and projected into `view`.
#[allow(clippy::too_many_arguments)]
pub(super) fn draw_at(
    surface: &MeshSurface,
    verts: &mut VertexRows<'_>,
    view: &View,
    threshold: f32,
    level: Level,
    patches: &PatchCache,
    target: &mut Target<'_>,
) {
    let (w, h) = (i64::from(surface.width), i64::from(surface.height));
    if w == 0 || h == 0 {
        return;
    }
    let mut next_patch = 0;
    for qr in -1..h {
        // Quad row qr has its corners in vertex rows qr and qr + 1.
        let projected = verts.quad_row(qr);
        let ctx = Ctx {
            s: surface,
            verts: &projected,
            view,
            threshold,
            level,
            patches,
            next_patch: std::cell::Cell::new(next_patch),
        };
        if qr < 0 || qr >= h - 1 {
            for qc in -1..w {
                ctx.quad(qc, qr, target);
            }
        } else {
            ctx.quad(-1, qr, target);
            ctx.interior_row(qr as usize, target);
            ctx.quad(w - 1, qr, target);
        }
        next_patch = ctx.next_patch.get();
    }
}

struct Ctx<'a> {
    s: &'a MeshSurface,
    verts: &'a Projected<'a>,
    view: &'a View,
    threshold: f32,
    level: Level,
    patches: &'a PatchCache,
    /// The next entry of `patches` to draw.
    next_patch: std::cell::Cell<usize>,
}

/// What a row of the quad kernel writes into: the z-buffer, and the scalar paths for the
/// chunks it does not commit itself.
struct Sink<'c, 'a, 't> {
    ctx: &'c Ctx<'a>,
    qr: usize,
    target: &'c mut Target<'t>,
}

impl simd::RowSink for Sink<'_, '_, '_> {
    #[inline(always)]
    fn keys(&mut self) -> &mut [u64] {
        self.target.keys
    }

    #[inline(always)]
    fn chunk(&mut self, qc0: usize, lanes: &Lanes) {
        self.ctx.commit(self.qr, qc0, lanes, self.target);
    }

    #[cfg(test)]
    fn hits(&mut self, covered: u32, index: &[u32; LANES]) {
        for (i, &idx) in index.iter().enumerate() {
            if covered >> i & 1 != 0 {
                self.target.hits[idx as usize] += 1;
            }
        }
    }
}

/// One quad's corners.
struct Quad {
    qc: i64,
    qr: i64,
    idx: [usize; 4],
    valid: [bool; 4],
    z: [f32; 4],
    split: usize,
    emitted: [bool; 2],
}

impl Ctx<'_> {
    /// The quads `(0..w−1, qr)`, all four corners inside the image: the common case (all
    /// valid, both triangles kept, a sample box of at most 2×2) inline, anything else through
    /// the general paths.
    fn interior_row(&self, qr: usize, target: &mut Target<'_>) {
        let w = self.s.width as usize;
        let mut start = 0;
        #[cfg(test)]
        let simd = !target.general_only;
        #[cfg(not(test))]
        let simd = true;
        if simd && self.level != Level::Baseline {
            let (top, bottom) = (qr * w, (qr + 1) * w);
            let (s, v) = (self.s, self.verts);
            let chunk = Chunk {
                flags: &self.patches.flags,
                x: v.x,
                y: v.y,
                iz: v.iz,
                rgb: &s.rgb,
                top,
                bottom,
                vtop: v.slot(top),
                vbottom: v.slot(bottom),
            };
            let (vw, vh) = (self.view.width, self.view.height);
            let mut sink = Sink {
                ctx: self,
                qr,
                target,
            };
            start = simd::quads(self.level, &chunk, w - 1, vw, vh, &mut sink);
        }
        self.interior_scalar(qr, start, target);
    }

    /// Writes the samples [`simd::quads`] computed for the chunk of quads `(qc0.., qr)`, and
    /// draws its fallback quads through the scalar paths, in quad order.
    #[inline(never)]
    fn commit(&self, qr: usize, qc0: usize, lanes: &Lanes, target: &mut Target<'_>) {
        let w = self.s.width as usize;
        let mut todo = lanes.fallback | lanes.covered;
        while todo != 0 {
            let i = (todo.trailing_zeros() as usize) % LANES;
            todo &= todo - 1;
            let qc = qc0 + i;
            if lanes.fallback >> i & 1 != 0 {
                if lanes.full >> i & 1 != 0 {
                    let (top, bottom) = (qr * w + qc, (qr + 1) * w + qc);
                    let idx = [top, top + 1, bottom, bottom + 1];
                    self.full_quad(&idx, (lanes.split >> i & 1) as usize, target);
                } else {
                    self.quad(qc as i64, qr as i64, target);
                }
                continue;
            }
            target.store(
                lanes.index[0][i] as usize,
                lanes.depth[0][i],
                lanes.rgb[0][i],
            );
            if lanes.two >> i & 1 != 0 {
                target.store(
                    lanes.index[1][i] as usize,
                    lanes.depth[1][i],
                    lanes.rgb[1][i],
                );
            }
        }
    }

    /// The scalar path of [`Ctx::interior_row`] for the quads `(start..w−1, qr)`.
    fn interior_scalar(&self, qr: usize, start: usize, target: &mut Target<'_>) {
        let w = self.s.width as usize;
        let (top, bottom) = (qr * w, (qr + 1) * w);
        for qc in start..w - 1 {
            let idx = [top + qc, top + qc + 1, bottom + qc, bottom + qc + 1];
            #[cfg(test)]
            if target.general_only {
                self.quad(qc as i64, qr as i64, target);
                continue;
            }
            let flags = self.patches.flags[top + qc];
            if flags & simd::FULL != 0 {
                self.full_quad(&idx, usize::from(flags & simd::SPLIT_BC != 0), target);
            } else {
                self.quad(qc as i64, qr as i64, target);
            }
        }
    }

    /// Both triangles of a quad whose four corners are valid and connected.
    #[inline(always)]
    fn full_quad(&self, idx: &[usize; 4], split: usize, target: &mut Target<'_>) {
        let (vx, vy) = (self.verts.x, self.verts.y);
        let v = idx.map(|i| self.verts.slot(i));
        let xs = [vx[v[0]], vx[v[1]], vx[v[2]], vx[v[3]]];
        let ys = [vy[v[0]], vy[v[1]], vy[v[2]], vy[v[3]]];
        if xs.contains(&UNUSABLE) {
            // Near plane or guard band: each triangle is culled on its own vertices.
            for tri in &TRIS[split] {
                self.smooth(idx, tri, target);
            }
            return;
        }
        let (width, height) = (self.view.width as i32, self.view.height as i32);
        // One box for both triangles: most quads near the source resolution hold one or two
        // samples, or none. Coordinates are below 2^28 (the guard band), so i32 is enough.
        let min_x = xs[0].min(xs[1]).min(xs[2].min(xs[3]));
        let max_x = xs[0].max(xs[1]).max(xs[2].max(xs[3]));
        let min_y = ys[0].min(ys[1]).min(ys[2].min(ys[3]));
        let max_y = ys[0].max(ys[1]).max(ys[2].max(ys[3]));
        let sub = SUB as i32;
        // The samples in the quad's bounding box, before and after clipping to the grid.
        let (c0u, c1u) = ((min_x + sub - 1) >> SUB_BITS, max_x >> SUB_BITS);
        let (r0u, r1u) = ((min_y + sub - 1) >> SUB_BITS, max_y >> SUB_BITS);
        let (c0, c1) = (c0u.max(0), c1u.min(width - 1));
        let (r0, r1) = (r0u.max(0), r1u.min(height - 1));
        if c0 > c1 || r0 > r1 {
            return;
        }
        // The unclipped box decides: a quad reaching far outside the grid can have a small
        // clipped box and vertices too far from it for i32 edge functions.
        if c1u - c0u > 1 || r1u - r0u > 1 {
            for tri in &TRIS[split] {
                self.smooth(idx, tri, target);
            }
            return;
        }
        // At most 2×2 samples, unclipped. Relative to the first one the coordinates are below
        // 2^11, so the edge functions fit i32 (and f32, exactly): the same values as the
        // general path.
        // The diagonal's edge function picks the one triangle a sample can be in, then that
        // triangle's edge test.
        let (ox, oy) = (c0 << SUB_BITS, r0 << SUB_BITS);
        let p: [(i32, i32); 4] = std::array::from_fn(|j| (xs[j] - ox, ys[j] - oy));
        let tris = &TRIS[split];
        let (dp, dq) = DIAG_IN_SECOND[split];
        let (pd, qd) = (p[dp], p[dq]);
        let bias_d = bias32(pd, qd);
        let w = self.view.width as usize;
        for row in 0..(r1 - r0 + 1) {
            for col in 0..(c1 - c0 + 1) {
                let pt = (col << SUB_BITS, row << SUB_BITS);
                let second = edge32(pd, qd, pt) + bias_d >= 0;
                let tri = &tris[usize::from(second)];
                let (v0, v1, v2) = (p[tri[0]], p[tri[1]], p[tri[2]]);
                let e = [edge32(v1, v2, pt), edge32(v2, v0, pt), edge32(v0, v1, pt)];
                let inside =
                    (e[0] + bias32(v1, v2)) | (e[1] + bias32(v2, v0)) | (e[2] + bias32(v0, v1));
                if inside >= 0 {
                    let (ia, ib, ic) = (idx[tri[0]], idx[tri[1]], idx[tri[2]]);
                    let (rgb, iz) = (&self.s.rgb, &self.verts.iz);
                    target.sample(
                        (r0 + row) as usize * w + (c0 + col) as usize,
                        [e[0] as f32, e[1] as f32, e[2] as f32],
                        (e[0] + e[1] + e[2]) as f32,
                        [iz[v[tri[0]]], iz[v[tri[1]]], iz[v[tri[2]]]],
                        Shade::Smooth([rgb[ia], rgb[ib], rgb[ic]]),
                    );
                }
            }
        }
    }

    fn quad(&self, qc: i64, qr: i64, target: &mut Target<'_>) {
        // Quads with patches were classified when the cache was prepared; any other quad
        // drawn here has no valid corner (or, in tests drawing every quad this way, is full).
        let cached = (self.patches.quads.get(self.next_patch.get()))
            .filter(|e| (e.quad.qc, e.quad.qr) == (qc, qr));
        let classified;
        let q = match cached {
            Some(entry) => &entry.quad,
            None => match classify(self.s, self.threshold, qc, qr) {
                Some(q) => {
                    classified = q;
                    &classified
                }
                None => return,
            },
        };
        for (t, tri) in TRIS[q.split].iter().enumerate() {
            if q.emitted[t] {
                self.smooth(&q.idx, tri, target);
            }
        }
        if !(q.emitted[0] && q.emitted[1]) {
            self.patches(q, target);
        }
    }

    /// One of the quad's two triangles, colour interpolated.
    #[inline(never)]
    fn smooth(&self, idx: &[usize; 4], tri: &[usize; 3], target: &mut Target<'_>) {
        let (Some(a), Some(b), Some(c)) = (
            self.verts.get(idx[tri[0]]),
            self.verts.get(idx[tri[1]]),
            self.verts.get(idx[tri[2]]),
        ) else {
            return;
        };
        let rgb = &self.s.rgb;
        draw_triangle(
            target,
            self.view,
            &[a.0, b.0, c.0],
            [a.1, b.1, c.1],
            Shade::Smooth([rgb[idx[tri[0]]], rgb[idx[tri[1]]], rgb[idx[tri[2]]]]),
        );
    }

    /// Draws the quad's patches (the next entry of the patch cache, which holds the quads
    /// drawn through [`Ctx::quad`] in drawing order).
    #[inline(never)]
    fn patches(&self, q: &Quad, target: &mut Target<'_>) {
        let i = self.next_patch.get();
        self.next_patch.set(i + 1);
        let entry = &self.patches.quads[i];
        assert_eq!(
            (entry.quad.qc, entry.quad.qr),
            (q.qc, q.qr),
            "the patch cache does not follow the drawing order"
        );
        let patches = self.patches;
        let found = &patches.samples;
        // The quad's triangles (at most 8) whose state is not 0, as bits from its first.
        let first = entry.tris.start;
        let count = entry.tris.len();
        assert!(count <= 8, "more than 8 patch triangles in a quad");
        let at = first / LANES;
        let pair = u16::from_le_bytes([found.nonzero[at], found.nonzero[at + 1]]);
        let mut todo = (pair >> (first % LANES)) & ((1u16 << count) - 1);
        while todo != 0 {
            let t = first + todo.trailing_zeros() as usize;
            todo &= todo - 1;
            let state = found.state[t];
            #[cfg(test)]
            let state = if target.general_only { GENERAL } else { state };
            let colour = patches.colour[t];
            if state == GENERAL {
                // Its state is not 0, so its vertices are usable.
                let (v, iz) = patches.triangle(t, self.view);
                let v = v.map(|(x, y)| (i64::from(x), i64::from(y)));
                draw_triangle(target, self.view, &v, iz, Shade::Flat(colour));
                continue;
            }
            target.store(found.index[0][t] as usize, found.depth[0][t], colour);
            if state == 2 {
                target.store(found.index[1][t] as usize, found.depth[1][t], colour);
            }
        }
    }
}

/// The corners, depths, split and kept triangles of quad `(qc, qr)` (one ring outside the
/// image included); `None` when no corner is valid.
fn classify(s: &MeshSurface, threshold: f32, qc: i64, qr: i64) -> Option<Quad> {
    let (w, h) = (i64::from(s.width), i64::from(s.height));
    let mut q = Quad {
        qc,
        qr,
        idx: [0; 4],
        valid: [false; 4],
        z: [0.0; 4],
        split: 0,
        emitted: [false; 2],
    };
    for (i, &(dc, dr)) in OFFS.iter().enumerate() {
        let (c, r) = (qc + dc, qr + dr);
        if (0..w).contains(&c) && (0..h).contains(&r) {
            let j = (r * w + c) as usize;
            q.idx[i] = j;
            q.z[i] = s.z[j];
            q.valid[i] = q.z[i] > 0.0;
        }
    }
    if !q.valid.iter().any(|&v| v) {
        return None;
    }
    let diff = |i: usize, j: usize| {
        if q.valid[i] && q.valid[j] {
            (q.z[i] - q.z[j]).abs()
        } else {
            f32::INFINITY
        }
    };
    q.split = usize::from(diff(1, 2) < diff(0, 3));
    for (t, tri) in TRIS[q.split].iter().enumerate() {
        q.emitted[t] = tri.iter().all(|&i| q.valid[i])
            && !cut([q.z[tri[0]], q.z[tri[1]], q.z[tri[2]]], threshold);
    }
    Some(q)
}

/// The point `p` of a pixel moved by `(dc, dr)` pixels at the same depth `p[2]`:
/// `unproject(col + dc, row + dr, z)`.
fn offset(k: &Intrinsics, p: [f32; 3], dc: f64, dr: f64) -> [f32; 3] {
    let z = f64::from(p[2]);
    let dy = dr / k.fy;
    let dx = (dc - k.skew * dy) / k.fx;
    [
        (f64::from(p[0]) + z * dx) as f32,
        (f64::from(p[1]) + z * dy) as f32,
        p[2],
    ]
}

/// What a frame's mesh has that does not depend on the view, computed once per surface and
/// threshold by a [`super::MeshScratch`]: every interior quad's classification (`flags`) and
/// the boundary patches in the source camera frame; every view only projects the patches
/// ([`PatchCache::project`]) and draws them.
#[derive(Default)]
pub(super) struct PatchCache {
    /// The surface and threshold (bits) they were computed for.
    key: Option<(u64, u32)>,
    /// Per interior quad, at its corner a's index: [`simd::FULL`] and [`simd::SPLIT_BC`].
    flags: Vec<u8>,
    /// Every quad drawn through [`Ctx::quad`] that has patches, in drawing order.
    quads: Vec<PatchQuad>,
    /// The patch triangles, quad by quad (corners a..d, each its horizontal then vertical
    /// half-cell), positively oriented in the source image: vertex 0 is the corner's own
    /// vertex, 1 and 2 its component's centre and the edge point, in the order that keeps the
    /// orientation; drawn in the corner's flat colour.
    colour: Vec<u32>,
    /// Vertex i of every triangle, source frame.
    src: [Points; 3],
    /// The triangles' samples in the last view.
    samples: PatchSamples,
}

/// Points in the source camera frame, one array per coordinate.
#[derive(Default)]
struct Points {
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
}

struct PatchQuad {
    /// The quad, classified.
    quad: Quad,
    /// Its entries in `tris`.
    tris: std::ops::Range<usize>,
}

impl PatchCache {
    /// Makes the cache hold the patches of `s` at `threshold`.
    pub(super) fn prepare(&mut self, level: Level, s: &MeshSurface, threshold: f32) {
        let key = (s.id, threshold.to_bits());
        if self.key == Some(key) {
            return;
        }
        self.key = None;
        self.quads.clear();
        self.colour.clear();
        self.flags.clear();
        self.flags.resize(s.z.len(), 0);
        for p in &mut self.src {
            for v in [&mut p.x, &mut p.y, &mut p.z] {
                v.clear();
            }
        }
        let (w, h) = (i64::from(s.width), i64::from(s.height));
        if w > 0 && h > 0 {
            classify_rows_at(level, s, threshold, &mut self.flags);
            let wu = w as usize;
            // The quads in drawing order (`draw_at`: row by row from the ring's top-left); of
            // the interior ones only those not full can have patches.
            let flags = std::mem::take(&mut self.flags);
            for qr in -1..h {
                if (0..h - 1).contains(&qr) {
                    self.add_quad(s, threshold, -1, qr);
                    let row = &flags[qr as usize * wu..qr as usize * wu + wu - 1];
                    for qc in not_full(row) {
                        self.add_quad(s, threshold, qc as i64, qr);
                    }
                    self.add_quad(s, threshold, w - 1, qr);
                } else {
                    for qc in -1..w {
                        self.add_quad(s, threshold, qc, qr);
                    }
                }
            }
            self.flags = flags;
        }
        self.key = Some(key);
    }

    /// Classifies quad `(qc, qr)` and adds its patches, if it has any.
    fn add_quad(&mut self, s: &MeshSurface, threshold: f32, qc: i64, qr: i64) {
        let Some(q) = classify(s, threshold, qc, qr) else {
            return;
        };
        if q.emitted[0] && q.emitted[1] {
            return;
        }
        let start = self.colour.len();
        self.push_patches(s, threshold, &q);
        self.quads.push(PatchQuad {
            quad: q,
            tris: start..self.colour.len(),
        });
    }

    /// Finds the samples the patch triangles may cover in `view`, projecting them on the way
    /// (every view, before drawing).
    pub(super) fn project(&mut self, level: Level, view: &View) {
        let [p0, p1, p2] = &self.src;
        let tris = simd::PatchTris {
            x: [&p0.x, &p1.x, &p2.x],
            y: [&p0.y, &p1.y, &p2.y],
            z: [&p0.z, &p1.z, &p2.z],
        };
        patch_samples(level, &tris, view, &mut self.samples);
    }

    /// Patch triangle `t` projected into `view`: fixed-point vertices (x [`UNUSABLE`] when
    /// unusable) and 1/z.
    fn triangle(&self, t: usize, view: &View) -> ([(i32, i32); 3], [f32; 3]) {
        let s = &self.src;
        project_triangle(
            [
                [s[0].x[t], s[0].y[t], s[0].z[t]],
                [s[1].x[t], s[1].y[t], s[1].z[t]],
                [s[2].x[t], s[2].y[t], s[2].z[t]],
            ],
            view,
        )
    }

    /// Adds a patch triangle.
    fn push(&mut self, v: [[f32; 3]; 3], colour: u32) {
        for (p, out) in v.iter().zip(&mut self.src) {
            out.x.push(p[0]);
            out.y.push(p[1]);
            out.z.push(p[2]);
        }
        self.colour.push(colour);
    }

    /// The patches for the half-cells of the valid corners of `q` that no emitted triangle
    /// covers.
    fn push_patches(&mut self, s: &MeshSurface, th: f32, q: &Quad) {
        let conn = |i: usize, j: usize| q.valid[i] && q.valid[j] && connected(q.z[i], q.z[j], th);
        // Connected components of the corners (quad edges and the split's diagonal), labelled
        // by their smallest corner.
        let (p, pq) = DIAG[q.split];
        let links = [(0, 1), (1, 3), (2, 3), (0, 2), (p, pq)];
        let mut comp = [0usize, 1, 2, 3];
        for _ in 0..3 {
            for &(i, j) in &links {
                if conn(i, j) {
                    let m = comp[i].min(comp[j]);
                    comp[i] = m;
                    comp[j] = m;
                }
            }
        }
        let k = &s.k;
        let point = |i: usize| s.point(q.idx[i]);
        let centre = |v: usize| -> [f32; 3] {
            if conn(p, pq) && comp[p] == comp[v] {
                return mid(point(p), point(pq));
            }
            let (mut n, mut sum) = (0u32, 0f32);
            for i in 0..4 {
                if q.valid[i] && comp[i] == comp[v] {
                    n += 1;
                    sum += q.z[i];
                }
            }
            if n == 1 {
                let (tc, tr) = TOWARD[v];
                return offset(k, point(v), tc, tr);
            }
            let z = f64::from(sum / n as f32);
            let yr = (q.qr as f64 + 0.5 - k.cy) / k.fy;
            let xr = (q.qc as f64 + 0.5 - k.cx - k.skew * yr) / k.fx;
            [(xr * z) as f32, (yr * z) as f32, z as f32]
        };
        for v in 0..4 {
            if !q.valid[v] {
                continue;
            }
            let holders = HALF[q.split][v];
            if q.emitted[holders[0]] && q.emitted[holders[1]] {
                continue;
            }
            let (tc, tr) = TOWARD[v];
            let positive = tc * tr > 0.0;
            let c = centre(v);
            for (half, &holder) in holders.iter().enumerate() {
                if q.emitted[holder] {
                    continue;
                }
                let n = if half == 0 { NH[v] } else { NV[v] };
                let m = if conn(v, n) {
                    mid(point(v), point(n))
                } else if half == 0 {
                    offset(k, point(v), tc, 0.0)
                } else {
                    offset(k, point(v), 0.0, tr)
                };
                let (p1, p2) = if (half == 0) == positive {
                    (m, c)
                } else {
                    (c, m)
                };
                self.push([point(v), p1, p2], s.rgb[q.idx[v]]);
            }
        }
    }
}

/// The positions in a row of quad flags whose quad is not [`simd::FULL`], in order (8 flags
/// at a time: nearly every quad is full).
fn not_full(row: &[u8]) -> impl Iterator<Item = usize> + '_ {
    const LOW_BITS: u64 = u64::from_le_bytes([simd::FULL; 8]);
    row.chunks(8).enumerate().flat_map(|(k, group)| {
        let mut word = [simd::FULL; 8];
        word[..group.len()].copy_from_slice(group);
        // A set bit i·8: flag i of the group lacks FULL.
        let mut missing = !u64::from_le_bytes(word) & LOW_BITS;
        std::iter::from_fn(move || {
            (missing != 0).then(|| {
                let i = missing.trailing_zeros() as usize / 8;
                missing &= missing - 1;
                8 * k + i
            })
        })
    })
}

/// [`classify_rows`] compiled for `level`.
#[allow(unsafe_code)]
fn classify_rows_at(level: Level, s: &MeshSurface, threshold: f32, flags: &mut [u8]) {
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn avx2(s: &MeshSurface, threshold: f32, flags: &mut [u8]) {
        classify_rows(s, threshold, flags)
    }
    match level {
        Level::Baseline => classify_rows(s, threshold, flags),
        // SAFETY: `Avx2` comes only from `simd::available()`, which checked the CPU.
        #[cfg(target_arch = "x86_64")]
        Level::Avx2 => unsafe { avx2(s, threshold, flags) },
    }
}

/// The classification of every interior quad, branch-free (it vectorizes): at its corner a's
/// index, [`simd::FULL`] when it keeps both triangles and [`simd::SPLIT_BC`] when it is split
/// on the diagonal b–c. `flags` has one entry per pixel; the last column and row stay 0.
#[inline(always)]
fn classify_rows(s: &MeshSurface, threshold: f32, flags: &mut [u8]) {
    let (w, h) = (s.width as usize, s.height as usize);
    if w < 2 || h < 2 {
        return;
    }
    let n = w - 1;
    for (r, out) in flags.chunks_exact_mut(w).take(h - 1).enumerate() {
        let (top, bottom) = (&s.z[r * w..r * w + w], &s.z[(r + 1) * w..(r + 1) * w + w]);
        let (ta, tb, ba, bb) = (&top[..n], &top[1..], &bottom[..n], &bottom[1..]);
        for i in 0..n {
            let (za, zbb, zc, zd) = (ta[i], tb[i], ba[i], bb[i]);
            let split_bc = (zbb - zc).abs() < (za - zd).abs();
            let valid = za > 0.0 && zbb > 0.0 && zc > 0.0 && zd > 0.0;
            // Both triangles kept: split a–d keeps abd and adc, split b–c abc and bdc; each
            // holds the diagonal (p, q) and one of the other corners (r, s).
            let (p, q) = if split_bc { (zbb, zc) } else { (za, zd) };
            let (r, t) = if split_bc { (za, zd) } else { (zbb, zc) };
            let full = valid & !cut([p, q, r], threshold) & !cut([p, q, t], threshold);
            out[i] = (u8::from(full) * simd::FULL) | (u8::from(split_bc) * simd::SPLIT_BC);
        }
    }
}

/// Fills `out` for the patch triangles `tris` on the view's grid: groups of 8 through the
/// kernel at `level`, the rest (and every triangle at the baseline level) through
/// [`patch_sample`].
fn patch_samples(level: Level, tris: &simd::PatchTris<'_>, view: &View, out: &mut PatchSamples) {
    let n = tris.x[0].len();
    out.state.resize(n, 0);
    out.nonzero.clear();
    out.nonzero.resize(n / LANES + 2, 0);
    for v in out.index.iter_mut().chain(&mut out.depth) {
        v.resize(n, 0);
    }
    let (width, height) = (view.width, view.height);
    let t = if level == Level::Baseline {
        0
    } else {
        simd::patch_samples(level, tris, &view.p, [width, height], out)
    };
    for t in t..n {
        let p = std::array::from_fn(|i| [tris.x[i][t], tris.y[i][t], tris.z[i][t]]);
        let (v, iz) = project_triangle(p, view);
        let (state, index, depth) = patch_sample(v, iz, width, height);
        out.state[t] = state;
        out.nonzero[t / LANES] |= u8::from(state != 0) << (t % LANES);
        for k in 0..2 {
            out.index[k][t] = index[k];
            out.depth[k][t] = depth[k];
        }
    }
}

/// A triangle's three source points projected into `view` as the vertex pass projects points
/// (`super::project_points`: a point with z ≤ 0 is unusable).
fn project_triangle(p: [[f32; 3]; 3], view: &View) -> ([(i32, i32); 3], [f32; 3]) {
    let q = p.map(|p| {
        let (x, y, iz) = view.project(p);
        (if p[2] > 0.0 { x } else { UNUSABLE }, y, iz)
    });
    (q.map(|(x, y, _)| (x, y)), q.map(|(_, _, iz)| iz))
}

/// One patch triangle's [`PatchSamples`] entry: state, z-buffer indices and depth halves of
/// the keys. The edge functions are the general raster's (in i32, relative to the box's
/// first sample: the box before clipping holds at most 2×2 samples, so they fit), and the
/// depth [`super::depth_of`].
fn patch_sample(
    v: [(i32, i32); 3],
    iz: [f32; 3],
    width: u32,
    height: u32,
) -> (u32, [u32; 2], [u32; 2]) {
    let none = (0, [0; 2], [0; 2]);
    if v.iter().any(|p| p.0 == UNUSABLE) {
        return none;
    }
    let sub = SUB as i32;
    let (min_x, max_x) = (
        v[0].0.min(v[1].0).min(v[2].0),
        v[0].0.max(v[1].0).max(v[2].0),
    );
    let (min_y, max_y) = (
        v[0].1.min(v[1].1).min(v[2].1),
        v[0].1.max(v[1].1).max(v[2].1),
    );
    let (c0u, c1u) = ((min_x + sub - 1) >> SUB_BITS, max_x >> SUB_BITS);
    let (r0u, r1u) = ((min_y + sub - 1) >> SUB_BITS, max_y >> SUB_BITS);
    let (c0, c1) = (c0u.max(0), c1u.min(width as i32 - 1));
    let (r0, r1) = (r0u.max(0), r1u.min(height as i32 - 1));
    if c0 > c1 || r0 > r1 {
        return none;
    }
    if c1u - c0u > 1 || r1u - r0u > 1 {
        return (GENERAL, [0; 2], [0; 2]);
    }
    let (ox, oy) = (c0 << SUB_BITS, r0 << SUB_BITS);
    let p = v.map(|(x, y)| (x - ox, y - oy));
    let b = [bias32(p[1], p[2]), bias32(p[2], p[0]), bias32(p[0], p[1])];
    let (mut n, mut index, mut depth) = (0, [0u32; 2], [0u32; 2]);
    for row in 0..=(r1 - r0) {
        for col in 0..=(c1 - c0) {
            let q = (col << SUB_BITS, row << SUB_BITS);
            let e = [
                edge32(p[1], p[2], q),
                edge32(p[2], p[0], q),
                edge32(p[0], p[1], q),
            ];
            if ((e[0] + b[0]) | (e[1] + b[1]) | (e[2] + b[2])) < 0 {
                continue;
            }
            if n == 2 {
                return (GENERAL, [0; 2], [0; 2]);
            }
            let area = (e[0] + e[1] + e[2]) as f32;
            let (_, _, d) = super::depth_of([e[0] as f32, e[1] as f32, e[2] as f32], area, iz);
            index[n] = ((r0 + row) as u32) * width + (c0 + col) as u32;
            depth[n] = d;
            n += 1;
        }
    }
    (n as u32, index, depth)
}

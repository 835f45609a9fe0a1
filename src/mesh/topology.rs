//! The mesh of a depth grid, quad by quad: the two triangles of each 2×2 quad (diagonal choice,
//! validity and discontinuity cut) and the boundary patches of the half-cells no triangle
//! covers (see the module doc of [`super`]).

use super::{MeshSurface, Projected, Shade, Target, View, draw_triangle};
use crate::mesh::raster::{Fixed, SUB_BITS, bias, edge};

/// Corner offsets (col, row) within a quad: a (top-left), b (top-right), c (bottom-left),
/// d (bottom-right).
const OFFS: [(i64, i64); 4] = [(0, 0), (1, 0), (0, 1), (1, 1)];
/// The two triangles of each split (0: diagonal a–d, 1: diagonal b–c), as corner triples
/// positively oriented in the source image.
const TRIS: [[[usize; 3]; 2]; 2] = [[[0, 1, 3], [0, 3, 2]], [[0, 1, 2], [1, 3, 2]]];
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

/// Whether a triangle with these source depths spans a discontinuity.
#[inline(always)]
fn cut(z: [f32; 3], threshold: f32) -> bool {
    let lo = z[0].min(z[1]).min(z[2]);
    let hi = z[0].max(z[1]).max(z[2]);
    hi - lo > lo * threshold
}

/// The pairwise form of [`cut`]: whether two valid depths belong to one surface.
#[inline(always)]
fn connected(a: f32, b: f32, threshold: f32) -> bool {
    (a - b).abs() <= a.min(b) * threshold
}

fn mid(p: [f32; 3], q: [f32; 3]) -> [f32; 3] {
    [
        (p[0] + q[0]) * 0.5,
        (p[1] + q[1]) * 0.5,
        (p[2] + q[2]) * 0.5,
    ]
}

/// Draws the whole mesh of `surface` into `target`.
pub(super) fn draw(
    surface: &MeshSurface,
    verts: &Projected<'_>,
    view: &View,
    threshold: f32,
    target: &mut Target<'_>,
) {
    let (w, h) = (i64::from(surface.width), i64::from(surface.height));
    if w == 0 || h == 0 {
        return;
    }
    let ctx = Ctx {
        s: surface,
        verts,
        view,
        threshold,
    };
    for qr in -1..h {
        if qr < 0 || qr >= h - 1 {
            for qc in -1..w {
                ctx.quad(qc, qr, target);
            }
        } else {
            ctx.quad(-1, qr, target);
            ctx.interior_row(qr as usize, target);
            ctx.quad(w - 1, qr, target);
        }
    }
}

struct Ctx<'a> {
    s: &'a MeshSurface,
    verts: &'a Projected<'a>,
    view: &'a View,
    threshold: f32,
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
    /// valid, both triangles kept) inline, anything else through [`Ctx::quad`].
    fn interior_row(&self, qr: usize, target: &mut Target<'_>) {
        let w = self.s.width as usize;
        let (top, bottom) = (qr * w, (qr + 1) * w);
        let z = &self.s.z;
        // Classification first, in a branch-free pass over chunks of the row (it vectorizes).
        const CHUNK: usize = 256;
        let mut full = [false; CHUNK];
        let mut bc = [false; CHUNK];
        let mut start = 0;
        while start < w - 1 {
            let n = CHUNK.min(w - 1 - start);
            let (zt, zb) = (
                &z[top + start..top + start + n + 1],
                &z[bottom + start..bottom + start + n + 1],
            );
            for i in 0..n {
                let (za, zb_, zc, zd) = (zt[i], zt[i + 1], zb[i], zb[i + 1]);
                let split_bc = (zb_ - zc).abs() < (za - zd).abs();
                let valid = za > 0.0 && zb_ > 0.0 && zc > 0.0 && zd > 0.0;
                // Both triangles kept ⇔ each connected: for split a–d the triangles are abd
                // and adc; for b–c, abc and bdc.
                let (p, q) = if split_bc { (zb_, zc) } else { (za, zd) };
                let (r, s) = if split_bc { (za, zd) } else { (zb_, zc) };
                let ok1 = !cut([p, q, r], self.threshold);
                let ok2 = !cut([p, q, s], self.threshold);
                full[i] = valid & ok1 & ok2;
                bc[i] = split_bc;
            }
            for i in 0..n {
                let qc = start + i;
                if full[i] {
                    let idx = [top + qc, top + qc + 1, bottom + qc, bottom + qc + 1];
                    self.full_quad(&idx, &TRIS[usize::from(bc[i])], target);
                } else {
                    self.quad(qc as i64, qr as i64, target);
                }
            }
            start += n;
        }
    }

    /// Both triangles of a quad whose four corners are valid and connected.
    #[inline(always)]
    fn full_quad(&self, idx: &[usize; 4], tris: &[[usize; 3]; 2], target: &mut Target<'_>) {
        let (Some(a), Some(b), Some(c), Some(d)) = (
            self.verts.get(idx[0]),
            self.verts.get(idx[1]),
            self.verts.get(idx[2]),
            self.verts.get(idx[3]),
        ) else {
            return;
        };
        let p = [a, b, c, d];
        let (width, height) = (self.view.width, self.view.height);
        // One box for both triangles: most quads near the source resolution hold one or two
        // samples, or none.
        let Some(bx) = super::raster::sample_box(&[a.0, b.0, c.0, d.0], width, height) else {
            return;
        };
        let rgb = &self.s.rgb;
        if bx.c1 - bx.c0 <= 1 && bx.r1 - bx.r0 <= 1 {
            // At most 2×2 samples: test each against the two triangles directly (the same
            // edge functions and shading as the general path, without its set-up).
            let w = width as usize;
            for row in bx.r0..=bx.r1 {
                for col in bx.c0..=bx.c1 {
                    let pt = (col << SUB_BITS, row << SUB_BITS);
                    for tri in tris {
                        let (v0, v1, v2) = (p[tri[0]].0, p[tri[1]].0, p[tri[2]].0);
                        let e = [edge(v1, v2, pt), edge(v2, v0, pt), edge(v0, v1, pt)];
                        let inside =
                            (e[0] + bias(v1, v2)) | (e[1] + bias(v2, v0)) | (e[2] + bias(v0, v1));
                        if inside >= 0 {
                            let shade = Shade::Smooth([
                                rgb[idx[tri[0]]],
                                rgb[idx[tri[1]]],
                                rgb[idx[tri[2]]],
                            ]);
                            let iz = [p[tri[0]].1, p[tri[1]].1, p[tri[2]].1];
                            target.sample(row as usize * w + col as usize, e, iz, shade);
                            // A sample lies in at most one of the two triangles.
                            break;
                        }
                    }
                }
            }
            return;
        }
        for tri in tris {
            let v = [p[tri[0]].0, p[tri[1]].0, p[tri[2]].0];
            let iz = [p[tri[0]].1, p[tri[1]].1, p[tri[2]].1];
            let shade = Shade::Smooth([rgb[idx[tri[0]]], rgb[idx[tri[1]]], rgb[idx[tri[2]]]]);
            draw_triangle(target, self.view, &v, iz, shade);
        }
    }

    fn quad(&self, qc: i64, qr: i64, target: &mut Target<'_>) {
        let (w, h) = (i64::from(self.s.width), i64::from(self.s.height));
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
                q.z[i] = self.s.z[j];
                q.valid[i] = q.z[i] > 0.0;
            }
        }
        if !q.valid.iter().any(|&v| v) {
            return;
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
            let ok = tri.iter().all(|&i| q.valid[i])
                && !cut([q.z[tri[0]], q.z[tri[1]], q.z[tri[2]]], self.threshold);
            q.emitted[t] = ok;
            if ok {
                self.smooth(&q, tri, target);
            }
        }
        if !(q.emitted[0] && q.emitted[1]) {
            self.patches(&q, target);
        }
    }

    /// One of the quad's two triangles, colour interpolated.
    #[inline(never)]
    fn smooth(&self, q: &Quad, tri: &[usize; 3], target: &mut Target<'_>) {
        let (Some(a), Some(b), Some(c)) = (
            self.verts.get(q.idx[tri[0]]),
            self.verts.get(q.idx[tri[1]]),
            self.verts.get(q.idx[tri[2]]),
        ) else {
            return;
        };
        let rgb = &self.s.rgb;
        draw_triangle(
            target,
            self.view,
            &[a.0, b.0, c.0],
            [a.1, b.1, c.1],
            Shade::Smooth([rgb[q.idx[tri[0]]], rgb[q.idx[tri[1]]], rgb[q.idx[tri[2]]]]),
        );
    }

    /// The point `p` of a pixel moved by `(dc, dr)` pixels at the same depth `p[2]`:
    /// `unproject(col + dc, row + dr, z)`.
    fn offset(&self, p: [f32; 3], dc: f64, dr: f64) -> [f32; 3] {
        let k = &self.s.k;
        let z = f64::from(p[2]);
        let dy = dr / k.fy;
        let dx = (dc - k.skew * dy) / k.fx;
        [
            (f64::from(p[0]) + z * dx) as f32,
            (f64::from(p[1]) + z * dy) as f32,
            p[2],
        ]
    }

    /// Patches for the half-cells of valid corners that no emitted triangle covers.
    #[inline(never)]
    fn patches(&self, q: &Quad, target: &mut Target<'_>) {
        let th = self.threshold;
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
        let point = |i: usize| self.s.point(q.idx[i]);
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
                return self.offset(point(v), tc, tr);
            }
            let z = f64::from(sum / n as f32);
            let k = &self.s.k;
            let yr = (q.qr as f64 + 0.5 - k.cy) / k.fy;
            let xr = (q.qc as f64 + 0.5 - k.cx - k.skew * yr) / k.fx;
            [(xr * z) as f32, (yr * z) as f32, z as f32]
        };
        for v in 0..4 {
            if !q.valid[v] {
                continue;
            }
            let Some(pv) = self.verts.get(q.idx[v]) else {
                continue;
            };
            let (tc, tr) = TOWARD[v];
            let positive = tc * tr > 0.0;
            for (half, &holder) in HALF[q.split][v].iter().enumerate() {
                if q.emitted[holder] {
                    continue;
                }
                let n = if half == 0 { NH[v] } else { NV[v] };
                let m = if conn(v, n) {
                    mid(point(v), point(n))
                } else if half == 0 {
                    self.offset(point(v), tc, 0.0)
                } else {
                    self.offset(point(v), 0.0, tr)
                };
                let (pm, pc) = (self.view.project(m), self.view.project(centre(v)));
                if pm.0 == super::UNUSABLE || pc.0 == super::UNUSABLE {
                    continue;
                }
                let fm: Fixed = (i64::from(pm.0), i64::from(pm.1));
                let fc: Fixed = (i64::from(pc.0), i64::from(pc.1));
                let (tri, iz) = if (half == 0) == positive {
                    ([pv.0, fm, fc], [pv.1, pm.2, pc.2])
                } else {
                    ([pv.0, fc, fm], [pv.1, pc.2, pm.2])
                };
                draw_triangle(
                    target,
                    self.view,
                    &tri,
                    iz,
                    Shade::Flat(self.s.rgb[q.idx[v]]),
                );
            }
        }
    }
}

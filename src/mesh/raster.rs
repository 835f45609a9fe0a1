//! Integer edge-function rasterization of one triangle in sub-pixel fixed point, with the
//! top-left fill rule.
//!
//! Coordinates are continuous pixel coordinates (pixel centres at integers) times
//! [`SUB`] (8 sub-pixel bits), rounded to nearest. A triangle `(v0, v1, v2)` is *positively
//! oriented* when `(x1 − x0)(y2 − y0) − (y1 − y0)(x2 − x0) > 0` (clockwise on screen, y down);
//! a sample p is inside when the three edge functions `E_ij(p) = (xj − xi)(py − yi) −
//! (yj − yi)(px − xi)` of the directed edges `v0→v1, v1→v2, v2→v0` are all ≥ 0, where a sample
//! exactly on an edge (`E = 0`) belongs to the triangle only if that edge is a *top* edge
//! (horizontal, running right) or a *left* edge (running up). Two triangles that share an edge
//! traverse it in opposite directions, so exactly one of them owns a sample on it, and around a
//! shared vertex exactly one triangle of the fan owns the vertex: a closed mesh covers every
//! sample once. Negatively oriented and degenerate triangles cover nothing (the three edge
//! functions sum to twice the signed area, so they cannot all be ≥ 0, and a zero-length or
//! collinear edge set always has an edge that is neither top nor left).
//!
//! Vertex coordinates are bounded by [`GUARD_PX`] (vertices beyond it are culled by the
//! caller), so every edge function fits an `i64` with room to spare: differences are below
//! 2^30, products below 2^60.

/// Sub-pixel bits of the fixed-point coordinates.
pub(crate) const SUB_BITS: u32 = 8;
/// One pixel in fixed point.
pub(crate) const SUB: i64 = 1 << SUB_BITS;
/// Triangles with a vertex at or in front of this view depth (metres) are dropped.
pub const NEAR_PLANE_M: f64 = 1e-3;
/// Largest |projected coordinate| (pixels) a vertex may have; beyond it the vertex is unusable
/// and its triangles are culled (only triangles within millimetres of the camera get there).
pub(crate) const GUARD_PX: f32 = (1u64 << 20) as f32;

/// A fixed-point vertex.
pub(crate) type Fixed = (i64, i64);

/// Edge function of the directed edge `a → b` at `p`.
#[inline(always)]
pub(crate) fn edge(a: Fixed, b: Fixed, p: Fixed) -> i64 {
    (b.0 - a.0) * (p.1 - a.1) - (b.1 - a.1) * (p.0 - a.0)
}

/// 0 when `a → b` is a top or left edge of a positively oriented triangle, −1 otherwise: a
/// sample is inside when `E + bias ≥ 0` for all three edges.
#[inline(always)]
pub(crate) fn bias(a: Fixed, b: Fixed) -> i64 {
    let top = a.1 == b.1 && b.0 > a.0;
    let left = b.1 < a.1;
    if top || left { 0 } else { -1 }
}

/// Twice the signed area (fixed point squared).
#[cfg(test)]
pub(crate) fn area2(v: &[Fixed; 3]) -> i64 {
    edge(v[0], v[1], v[2])
}

/// The samples `[c0, c1] × [r0, r1]` (inclusive, clipped to the grid) inside the bounding box
/// of some fixed-point points.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct SampleBox {
    pub(crate) c0: i64,
    pub(crate) c1: i64,
    pub(crate) r0: i64,
    pub(crate) r1: i64,
}

/// The [`SampleBox`] of `pts` on a `width × height` grid, or `None` when it holds no sample.
#[inline(always)]
pub(crate) fn sample_box(pts: &[Fixed], width: u32, height: u32) -> Option<SampleBox> {
    let (mut min_x, mut max_x, mut min_y, mut max_y) = (i64::MAX, i64::MIN, i64::MAX, i64::MIN);
    for p in pts {
        min_x = min_x.min(p.0);
        max_x = max_x.max(p.0);
        min_y = min_y.min(p.1);
        max_y = max_y.max(p.1);
    }
    // Samples inside: ceil(min / SUB) ..= floor(max / SUB), clipped.
    let b = SampleBox {
        c0: ((min_x + SUB - 1) >> SUB_BITS).max(0),
        c1: (max_x >> SUB_BITS).min(i64::from(width) - 1),
        r0: ((min_y + SUB - 1) >> SUB_BITS).max(0),
        r1: (max_y >> SUB_BITS).min(i64::from(height) - 1),
    };
    (b.c0 <= b.c1 && b.r0 <= b.r1).then_some(b)
}

/// Calls `sample(index, [w0, w1, w2])` for every sample `(col, row)` of a `width × height` grid
/// (sample at fixed point `(col·SUB, row·SUB)`, `index = row·width + col`) that the triangle
/// covers under the top-left rule. `w_i` is the (unnormalized) barycentric weight of vertex i:
/// the edge function of the edge opposite it, ≥ 0, and `w0 + w1 + w2 = area2(v) > 0`.
/// Samples are visited row by row, left to right. (The renderer calls [`raster_in_box`] with
/// the box it has already computed; this is the single-triangle form the tests use.)
#[cfg(test)]
pub(crate) fn raster_triangle<F: FnMut(usize, [i64; 3])>(
    v: &[Fixed; 3],
    width: u32,
    height: u32,
    sample: F,
) {
    if let Some(b) = sample_box(v, width, height) {
        raster_in_box(v, &b, width, sample);
    }
}

/// [`raster_triangle`] over the samples of `bx`, which must hold every covered sample of the
/// grid (the triangle's own [`sample_box`], or a larger one such as its quad's).
#[inline(always)]
pub(crate) fn raster_in_box<F: FnMut(usize, [i64; 3])>(
    v: &[Fixed; 3],
    bx: &SampleBox,
    width: u32,
    mut sample: F,
) {
    let SampleBox { c0, c1, r0, r1 } = *bx;
    // Weight of vertex i = edge function of the edge opposite it.
    let pairs = [(v[1], v[2]), (v[2], v[0]), (v[0], v[1])];
    let p0 = (c0 << SUB_BITS, r0 << SUB_BITS);
    let mut row_e = [0i64; 3];
    let mut dx = [0i64; 3];
    let mut dy = [0i64; 3];
    let mut b = [0i64; 3];
    for (i, &(a, bb)) in pairs.iter().enumerate() {
        row_e[i] = edge(a, bb, p0);
        dx[i] = (a.1 - bb.1) << SUB_BITS;
        dy[i] = (bb.0 - a.0) << SUB_BITS;
        b[i] = bias(a, bb);
    }
    let w = width as usize;
    // Narrow boxes are scanned; wide ones get each row's span from the edge equations, so a
    // long thin triangle costs its rows plus its samples, not its bounding box.
    let solve_spans = c1 - c0 >= SPAN_MIN_WIDTH;
    for row in r0..r1 + 1 {
        let base = row as usize * w;
        let (lo, hi) = if solve_spans {
            span(&row_e, &dx, &b, c1 - c0)
        } else {
            (0, c1 - c0)
        };
        if lo <= hi {
            let mut e = [
                row_e[0] + lo * dx[0],
                row_e[1] + lo * dx[1],
                row_e[2] + lo * dx[2],
            ];
            for col in (c0 + lo)..(c0 + hi + 1) {
                if ((e[0] + b[0]) | (e[1] + b[1]) | (e[2] + b[2])) >= 0 {
                    sample(base + col as usize, e);
                }
                e[0] += dx[0];
                e[1] += dx[1];
                e[2] += dx[2];
            }
        }
        row_e[0] += dy[0];
        row_e[1] += dy[1];
        row_e[2] += dy[2];
    }
}

/// Bounding boxes at least this many samples wide solve each row's span instead of scanning.
const SPAN_MIN_WIDTH: i64 = 8;

/// The columns `j ∈ [0, max_j]` (relative to the box's first column) where all three
/// `e_i + j·dx_i + b_i ≥ 0`; empty when `lo > hi`.
#[inline]
fn span(e: &[i64; 3], dx: &[i64; 3], b: &[i64; 3], max_j: i64) -> (i64, i64) {
    let (mut lo, mut hi) = (0i64, max_j);
    for i in 0..3 {
        let a = e[i] + b[i];
        if dx[i] > 0 {
            // j ≥ ceil(−a / dx)
            lo = lo.max(-(a.div_euclid(dx[i])));
        } else if dx[i] < 0 {
            // j ≤ floor(a / −dx)
            hi = hi.min(a.div_euclid(-dx[i]));
        } else if a < 0 {
            return (1, 0);
        }
    }
    (lo, hi)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn fx(x: f64, y: f64) -> Fixed {
        (
            (x * SUB as f64).round() as i64,
            (y * SUB as f64).round() as i64,
        )
    }

    /// Rasterizes a jittered grid mesh (two positively oriented triangles per cell, diagonal
    /// chosen per cell) and counts how often each sample is covered.
    fn coverage_counts(
        nx: usize,
        ny: usize,
        jitter: &[(f64, f64)],
        diag: &[bool],
        scale: f64,
        w: u32,
        h: u32,
    ) -> Option<Vec<u32>> {
        let vert = |i: usize, j: usize| {
            let (jx, jy) = jitter[j * (nx + 1) + i];
            fx(
                (i as f64 + jx) * scale - 0.5 * scale,
                (j as f64 + jy) * scale - 0.5 * scale,
            )
        };
        let mut counts = vec![0u32; (w * h) as usize];
        for j in 0..ny {
            for i in 0..nx {
                let (a, b, c, d) = (
                    vert(i, j),
                    vert(i + 1, j),
                    vert(i, j + 1),
                    vert(i + 1, j + 1),
                );
                let tris = if diag[j * nx + i] {
                    [[a, b, d], [a, d, c]]
                } else {
                    [[a, b, c], [b, d, c]]
                };
                for t in &tris {
                    if area2(t) <= 0 {
                        return None; // folded mesh: not the case under test
                    }
                    raster_triangle(t, w, h, |idx, e| {
                        assert!(e.iter().all(|&x| x >= 0));
                        assert_eq!(e.iter().sum::<i64>(), area2(t));
                        counts[idx] += 1;
                    });
                }
            }
        }
        Some(counts)
    }

    proptest! {
        #[test]
        fn a_jittered_grid_mesh_covers_every_interior_sample_exactly_once(
            seed in any::<u64>(), scale in 0.3f64..4.0, amp in 0.0f64..0.3, snap in any::<bool>()
        ) {
            let (nx, ny) = (12usize, 9usize);
            let mut s = seed | 1;
            let mut next = || { s ^= s << 13; s ^= s >> 7; s ^= s << 17; (s % 10_000) as f64 / 10_000.0 };
            // Jitter below half a cell keeps every triangle positively oriented. With `snap`
            // the vertices sit on sample positions and half-sample lines (the exact-tie cases).
            let jitter: Vec<(f64, f64)> = (0..(nx + 1) * (ny + 1)).map(|_| {
                let (a, b) = ((next() - 0.5) * 2.0 * amp, (next() - 0.5) * 2.0 * amp);
                if snap { ((a * 4.0).round() / 4.0 * 0.5, (b * 4.0).round() / 4.0 * 0.5) } else { (a, b) }
            }).collect();
            let diag: Vec<bool> = (0..nx * ny).map(|_| next() < 0.5).collect();
            let (w, h) = ((nx as f64 * scale) as u32 + 2, (ny as f64 * scale) as u32 + 2);
            let counts = coverage_counts(nx, ny, &jitter, &diag, scale, w, h);
            prop_assume!(counts.is_some());
            let counts = counts.unwrap_or_default();
            // The union's inner region: safely inside the jittered boundary.
            let margin = amp * scale + 1.0;
            for row in 0..h {
                for col in 0..w {
                    let (x, y) = (col as f64 + 0.5 * scale, row as f64 + 0.5 * scale);
                    let inside = x > margin && y > margin
                        && x < nx as f64 * scale - margin && y < ny as f64 * scale - margin;
                    let c = counts[(row * w + col) as usize];
                    prop_assert!(c <= 1, "sample ({col}, {row}) covered {c} times");
                    if inside {
                        prop_assert_eq!(c, 1, "sample ({}, {}) not covered", col, row);
                    }
                }
            }
        }
    }

    proptest! {
        #[test]
        fn visits_exactly_the_samples_the_edge_test_accepts(
            pts in proptest::collection::vec((-40.0f64..80.0, -40.0f64..80.0), 3),
            snap in any::<bool>(),
        ) {
            let q = |x: f64| if snap { (x * 2.0).round() / 2.0 } else { x };
            let t = [fx(q(pts[0].0), q(pts[0].1)), fx(q(pts[1].0), q(pts[1].1)), fx(q(pts[2].0), q(pts[2].1))];
            let (w, h) = (41u32, 37u32);
            let mut got = vec![false; (w * h) as usize];
            raster_triangle(&t, w, h, |i, _| {
                assert!(!got[i], "visited twice");
                got[i] = true;
            });
            for row in 0..h as i64 {
                for col in 0..w as i64 {
                    let p = (col * SUB, row * SUB);
                    let inside = edge(t[1], t[2], p) + bias(t[1], t[2]) >= 0
                        && edge(t[2], t[0], p) + bias(t[2], t[0]) >= 0
                        && edge(t[0], t[1], p) + bias(t[0], t[1]) >= 0;
                    prop_assert_eq!(got[(row * w as i64 + col) as usize], inside, "({}, {})", col, row);
                }
            }
        }
    }

    #[test]
    fn axis_aligned_unit_grid_at_sample_positions_is_covered_once() {
        // Vertices exactly on samples: every vertex is shared by six or eight triangles, every
        // edge lies on sample rows or columns.
        let (nx, ny) = (6usize, 5usize);
        let jitter = vec![(0.5, 0.5); (nx + 1) * (ny + 1)];
        for diag in [true, false] {
            let counts = coverage_counts(nx, ny, &jitter, &vec![diag; nx * ny], 1.0, 8, 7).unwrap();
            for row in 0..7u32 {
                for col in 0..8u32 {
                    let expect = u32::from(col <= nx as u32 && row <= ny as u32);
                    // Samples on the mesh's right and bottom boundary lie on right/bottom
                    // edges, which the top-left rule leaves to the (absent) neighbour.
                    let expect = if col == nx as u32 || row == ny as u32 {
                        0
                    } else {
                        expect
                    };
                    assert_eq!(counts[(row * 8 + col) as usize], expect, "({col}, {row})");
                }
            }
        }
    }

    #[test]
    fn flipped_and_degenerate_triangles_cover_nothing() {
        let tris = [
            [fx(0.0, 0.0), fx(0.0, 3.0), fx(3.0, 0.0)], // negative orientation
            [fx(1.0, 1.0), fx(1.0, 1.0), fx(1.0, 1.0)], // a point on a sample
            [fx(0.0, 1.0), fx(3.0, 1.0), fx(1.0, 1.0)], // collinear on a sample row
            [fx(1.0, 0.0), fx(1.0, 3.0), fx(1.0, 2.0)], // collinear on a sample column
        ];
        for t in &tris {
            let mut n = 0;
            raster_triangle(t, 5, 5, |_, _| n += 1);
            assert_eq!(n, 0, "{t:?}");
        }
        let mut n = 0;
        raster_triangle(&[fx(0.0, 0.0), fx(3.0, 0.0), fx(0.0, 3.0)], 5, 5, |_, _| {
            n += 1
        });
        assert!(n > 0);
    }

    #[test]
    fn extreme_coordinates_do_not_overflow() {
        let g = (f64::from(GUARD_PX) * SUB as f64) as i64;
        let t = [(-g, -g), (g, -g), (0, g)];
        let mut n = 0u32;
        raster_triangle(&t, 16, 16, |_, e| {
            assert!(e.iter().all(|&x| x >= 0));
            n += 1;
        });
        assert_eq!(n, 256);
    }
}

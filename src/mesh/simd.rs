//! The quad fast path for 8 quads at once (AVX2, detected at run time): the same
//! classification, sample box, edge functions and shading as the scalar path of
//! [`super::topology`], lane by lane, with the same f32 operations in the same order, so the
//! bytes do not depend on the level (a property test compares them). The z-buffer writes
//! happen after a chunk's shading, in quad order: by the kernel for a chunk without a fallback
//! quad, by the caller's scalar paths ([`RowSink::chunk`]) for any other. Also here: the
//! vertex projection, the patch triangles' samples and the resolve pass, 8 at a time.

/// Instruction-set level of the quad fast path.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Level {
    /// The scalar path, one quad at a time.
    Baseline,
    /// 8 quads at once.
    #[cfg(target_arch = "x86_64")]
    Avx2,
}

/// The widest level this CPU runs.
pub(crate) fn best() -> Level {
    available().last().copied().unwrap_or(Level::Baseline)
}

/// Every level this CPU runs, narrowest first.
pub(crate) fn available() -> Vec<Level> {
    #[allow(unused_mut)]
    let mut v = vec![Level::Baseline];
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        v.push(Level::Avx2);
    }
    v
}

/// Quad flag: all four corners valid and connected (both triangles kept).
pub(crate) const FULL: u8 = 1;
/// Quad flag: split on the diagonal b–c.
pub(crate) const SPLIT_BC: u8 = 2;

/// Quads per kernel call.
pub(crate) const LANES: usize = 8;

/// The inputs of the kernel for one row of quads: the quads' classification
/// ([`FULL`], [`SPLIT_BC`], at each quad's corner a) and colours, each the whole grid, and the
/// projected vertices of the quad row's two vertex rows; in the grids corner `a` of the quad
/// in column `qc` is at `top + qc`, `b` at `top + qc + 1`, `c` and `d` the same from
/// `bottom`; in the projections the same from `vtop` and `vbottom`.
pub(crate) struct Chunk<'a> {
    pub(crate) flags: &'a [u8],
    pub(crate) x: &'a [i32],
    pub(crate) y: &'a [i32],
    pub(crate) iz: &'a [f32],
    pub(crate) rgb: &'a [u32],
    pub(crate) top: usize,
    pub(crate) bottom: usize,
    pub(crate) vtop: usize,
    pub(crate) vbottom: usize,
}

/// What the kernel found for each lane.
#[derive(Default)]
pub(crate) struct Lanes {
    /// Bit i: lane i's corners are all valid and connected (both triangles kept).
    pub(crate) full: u32,
    /// Bit i: lane i is split on the diagonal b–c.
    pub(crate) split: u32,
    /// Bit i: lane i needs the scalar path (a corner invalid or cut, unusable, a sample box
    /// larger than 2×2, or three or more covered samples).
    pub(crate) fallback: u32,
    /// Bit i: lane i has covered samples (and is not a fallback).
    pub(crate) covered: u32,
    /// Bit i: lane i covers a second sample (slot 1).
    pub(crate) two: u32,
    /// Per slot and lane: the z-buffer index of the lane's first (slot 0) and second
    /// (slot 1) covered sample, in row-major order.
    pub(crate) index: [[u32; LANES]; 2],
    /// Per slot and lane: the depth half of the key (`u32::MAX − bits(1/z)`).
    pub(crate) depth: [[u32; LANES]; 2],
    /// Per slot and lane: the packed colour.
    pub(crate) rgb: [[u32; LANES]; 2],
}

/// Spare keys at the end of the z-buffer: lane i of the quad kernel writes the i-th when it
/// has no sample (one per lane, so the lanes' writes never depend on each other).
pub(crate) const SPARE_KEYS: usize = LANES;

/// Where [`quads`] puts what it finds.
pub(crate) trait RowSink {
    /// The z-buffer, with [`SPARE_KEYS`] spare keys at the end (never read) for the lanes
    /// without a sample.
    fn keys(&mut self) -> &mut [u64];
    /// A chunk the kernel does not commit itself (a lane needs the scalar paths or writes a
    /// second sample), its first quad `qc0`.
    fn chunk(&mut self, qc0: usize, lanes: &Lanes);
    /// Test builds: the samples a common chunk covers (bit i: lane i's slot 0), before the
    /// depth test.
    #[cfg(test)]
    fn hits(&mut self, covered: u32, index: &[u32; LANES]);
}

/// Runs the kernel on the quads of a row in chunks of [`LANES`] from the start, while a whole
/// chunk (and its quads' corners b and d) fits in the row's `quads` quads; returns the first
/// quad not done (the caller's scalar path draws the rest). A chunk whose covered lanes each
/// write one sample and none needs the scalar paths (nearly all) is depth-tested and written
/// here, lane by lane in quad order (a sample is replaced only by a strictly nearer one, as
/// in `Target::store`); any other goes to [`RowSink::chunk`]. `level` must not be
/// [`Level::Baseline`] (that level has no kernel). `width`, `height`: the sample grid. Panics
/// if the row does not hold those quads, or the z-buffer has no spare keys or more than `i32::MAX`.
#[allow(unsafe_code)]
pub(crate) fn quads<S: RowSink>(
    level: Level,
    chunk: &Chunk<'_>,
    quads: usize,
    width: u32,
    height: u32,
    sink: &mut S,
) -> usize {
    // Corner b of the last quad is at `top + quads` (and `vtop + quads`).
    let end = chunk.top.max(chunk.bottom) + quads + 1;
    let vend = chunk.vtop.max(chunk.vbottom) + quads + 1;
    let len = chunk.flags.len().min(chunk.rgb.len());
    let vlen = chunk.x.len().min(chunk.y.len()).min(chunk.iz.len());
    assert!(
        end <= len && vend <= vlen,
        "quads 0..{quads} are outside the grid"
    );
    let keys = sink.keys().len();
    assert!(
        (SPARE_KEYS..=i32::MAX as usize).contains(&keys),
        "the z-buffer has no spare keys or is too large for i32 lane indices"
    );
    match level {
        Level::Baseline => unreachable!("the baseline level has no kernel"),
        // SAFETY: `Avx2` comes only from `available()`, which checked that this CPU has it;
        // the assertion above is the kernel's bounds precondition.
        #[cfg(target_arch = "x86_64")]
        Level::Avx2 => unsafe { avx2::quads_row(chunk, quads, width, height, sink) },
    }
}

/// The patch triangles in the source camera frame (vertex i of triangle t at
/// `x[i][t], y[i][t], z[i][t]`), projected into a view by the kernel that finds their samples.
pub(crate) struct PatchTris<'a> {
    pub(crate) x: [&'a [f32]; 3],
    pub(crate) y: [&'a [f32]; 3],
    pub(crate) z: [&'a [f32]; 3],
}

/// What the patch triangles cover in a view, found in one pass before drawing: per triangle
/// a state, 0 (nothing: a vertex unusable or no sample in its box), 1 or 2 (that many
/// covered samples, in row-major order, with their z-buffer index and the depth half of their
/// key) or [`PATCH_GENERAL`] (draw it through the general raster: a box larger than 2×2
/// samples before clipping, or three or more samples).
#[derive(Default)]
pub(crate) struct PatchSamples {
    pub(crate) state: Vec<u32>,
    /// Bit t % 8 of byte t / 8: triangle t's state is not 0 (and a byte to spare at the end,
    /// so two bytes can be read from any triangle's).
    pub(crate) nonzero: Vec<u8>,
    pub(crate) index: [Vec<u32>; 2],
    pub(crate) depth: [Vec<u32>; 2],
}

/// [`PatchSamples`] state: the triangle goes through the general raster.
pub(crate) const PATCH_GENERAL: u32 = 3;

/// The entries of `out` in groups of 8 from the start (the scalar `topology::patch_sample`,
/// lane by lane, with the same operations), the triangles projected with the view's
/// `P = K · [R | t]` (`view_p`) onto its `width × height` grid; returns how many were done (the
/// caller's scalar loop does the rest). `level` must not be [`Level::Baseline`]. Panics if
/// `out` does not have an entry for every triangle.
#[allow(unsafe_code)]
pub(crate) fn patch_samples(
    level: Level,
    tris: &PatchTris<'_>,
    view_p: &[[f32; 4]; 3],
    [width, height]: [u32; 2],
    out: &mut PatchSamples,
) -> usize {
    let len = (tris.x.iter().chain(&tris.y).chain(&tris.z).map(|v| v.len()))
        .chain(out.index.iter().chain(&out.depth).map(|v| v.len()))
        .min()
        .unwrap_or(0)
        .min(out.state.len())
        .min(8 * out.nonzero.len());
    assert!(
        len == tris.x[0].len(),
        "patch triangles and their entries differ in number"
    );
    let mut t = 0;
    while t + LANES <= len {
        match level {
            Level::Baseline => unreachable!("the baseline level has no kernel"),
            // SAFETY: `Avx2` comes only from `available()`, which checked that this CPU has
            // it; `t + 8 ≤ len`, the shortest array, is the kernel's bounds precondition.
            #[cfg(target_arch = "x86_64")]
            Level::Avx2 => unsafe { avx2::patch_samples(tris, t, view_p, [width, height], out) },
        }
        t += LANES;
    }
    t
}

/// The resolve pass without supersampling, 8 samples at a time from the start (the
/// caller's scalar loop does the rest): writes each sample's RGB (black when empty) and mask
/// and resets its key to empty. Returns the number of valid samples and of samples done;
/// `level` must not be [`Level::Baseline`]. Panics if the outputs do not match `keys`.
#[allow(unsafe_code)]
pub(crate) fn resolve_groups(
    level: Level,
    keys: &mut [u64],
    rgb_out: &mut [u8],
    mask_out: &mut [u8],
) -> (u64, usize) {
    assert!(rgb_out.len() == 3 * keys.len() && mask_out.len() == keys.len());
    match level {
        Level::Baseline => unreachable!("the baseline level has no kernel"),
        // SAFETY: `Avx2` comes only from `available()`, which checked that this CPU has it;
        // the assertion above is the kernel's bounds precondition.
        #[cfg(target_arch = "x86_64")]
        Level::Avx2 => unsafe { avx2::resolve_groups(keys, rgb_out, mask_out) },
    }
}

/// The vertex projection (`super::View::project`, with an invalid source point unusable, as
/// `super::project_points` does) for the points `src[..][i]`, 8 at a time from the start,
/// into `out_xy` and `out_iz`; returns how many were done (the caller's scalar loop does the
/// rest). The same f32 operations in the same order; rounding to nearest even by the CPU's
/// conversion (the default rounding mode, which Rust never changes) gives the same integers as
/// the scalar path's f64 trick for the |x| < 2^28 the guard band leaves. `view_p` is the view's
/// `P = K · [R | t]` (`super::View`'s). `level` must not be [`Level::Baseline`]. Panics if the
/// arrays differ in length.
#[allow(unsafe_code)]
pub(crate) fn project(
    level: Level,
    src: [&[f32]; 3],
    view_p: &[[f32; 4]; 3],
    out_xy: [&mut [i32]; 2],
    out_iz: &mut [f32],
) -> usize {
    let n = src[0].len();
    assert!(
        src.iter().all(|v| v.len() == n)
            && out_xy.iter().all(|v| v.len() == n)
            && out_iz.len() == n,
        "points and projections differ in number"
    );
    match level {
        Level::Baseline => unreachable!("the baseline level has no kernel"),
        // SAFETY: `Avx2` comes only from `available()`, which checked that this CPU has it;
        // the assertion above is the kernel's bounds precondition.
        #[cfg(target_arch = "x86_64")]
        Level::Avx2 => unsafe { avx2::project(src, view_p, out_xy, out_iz) },
    }
}

/// Byte i of entry m is bit i of m: 8 mask bits as 8 mask bytes.
const SPREAD: [u64; 256] = {
    let mut t = [0u64; 256];
    let mut m = 0;
    while m < 256 {
        let mut i = 0;
        while i < 8 {
            if m >> i & 1 != 0 {
                t[m] |= 1 << (8 * i);
            }
            i += 1;
        }
        m += 1;
    }
    t
};

#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod avx2 {
    use super::{Chunk, LANES, Lanes, RowSink, SPARE_KEYS};
    use crate::mesh::raster::SUB_BITS;
    use std::arch::x86_64::*;

    /// Loads `row[off..off + 8]`.
    ///
    /// # Safety
    /// `off + 8 ≤ row.len()`.
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn load_i<T: Copy>(row: &[T], off: usize) -> __m256i {
        debug_assert!(off + LANES <= row.len() && size_of::<T>() == 4);
        // SAFETY: the caller keeps `off + 8` within `row` (of 4-byte elements); unaligned load.
        unsafe { _mm256_loadu_si256(row.as_ptr().add(off).cast()) }
    }

    /// [`load_i`] for f32.
    ///
    /// # Safety
    /// `off + 8 ≤ row.len()`.
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn load_f(row: &[f32], off: usize) -> __m256 {
        debug_assert!(off + LANES <= row.len());
        // SAFETY: as in `load_i`.
        unsafe { _mm256_loadu_ps(row.as_ptr().add(off)) }
    }

    #[inline]
    #[target_feature(enable = "avx2")]
    fn store(dst: &mut [u32; LANES], v: __m256i) {
        // SAFETY: `dst` holds 8 u32; unaligned store.
        unsafe { _mm256_storeu_si256(dst.as_mut_ptr().cast(), v) }
    }

    /// Corners a, b, c, d of the quads `qc..qc + 8` in one of the chunk's grids (rows at
    /// `top`, `bottom`).
    ///
    /// # Safety
    /// `max(top, bottom) + qc + 9 ≤ grid.len()`.
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn corners_i<T: Copy>([top, bottom]: [usize; 2], grid: &[T], qc: usize) -> [__m256i; 4] {
        let (t, b) = (top + qc, bottom + qc);
        // SAFETY: the caller's bound covers all four loads.
        unsafe {
            [
                load_i(grid, t),
                load_i(grid, t + 1),
                load_i(grid, b),
                load_i(grid, b + 1),
            ]
        }
    }

    /// [`corners_i`] for f32.
    ///
    /// # Safety
    /// As for [`corners_i`].
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn corners_f([top, bottom]: [usize; 2], grid: &[f32], qc: usize) -> [__m256; 4] {
        let (t, b) = (top + qc, bottom + qc);
        // SAFETY: the caller's bound covers all four loads.
        unsafe {
            [
                load_f(grid, t),
                load_f(grid, t + 1),
                load_f(grid, b),
                load_f(grid, b + 1),
            ]
        }
    }

    /// `m ? t : f` per lane (`m` all ones or all zeros).
    #[inline]
    #[target_feature(enable = "avx2")]
    fn sel(m: __m256i, t: __m256i, f: __m256i) -> __m256i {
        _mm256_blendv_epi8(f, t, m)
    }

    #[inline]
    #[target_feature(enable = "avx2")]
    fn self_f(m: __m256i, t: __m256, f: __m256) -> __m256 {
        _mm256_blendv_ps(f, t, _mm256_castsi256_ps(m))
    }

    /// A 2D point per lane (fixed point, relative to the box's first sample).
    #[derive(Clone, Copy)]
    struct P {
        x: __m256i,
        y: __m256i,
    }

    #[inline]
    #[target_feature(enable = "avx2")]
    fn sel_p(m: __m256i, t: P, f: P) -> P {
        P {
            x: sel(m, t.x, f.x),
            y: sel(m, t.y, f.y),
        }
    }

    /// `edge32(a, b, p)` of the scalar path: `(b.x − a.x)(p.y − a.y) − (b.y − a.y)(p.x − a.x)`.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn edge(a: P, b: P, px: __m256i, py: __m256i) -> __m256i {
        _mm256_sub_epi32(
            _mm256_mullo_epi32(_mm256_sub_epi32(b.x, a.x), _mm256_sub_epi32(py, a.y)),
            _mm256_mullo_epi32(_mm256_sub_epi32(b.y, a.y), _mm256_sub_epi32(px, a.x)),
        )
    }

    /// `bias32(a, b)`: 0 for a top or left edge, −1 otherwise.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn bias(a: P, b: P) -> __m256i {
        let top = _mm256_and_si256(_mm256_cmpeq_epi32(a.y, b.y), _mm256_cmpgt_epi32(b.x, a.x));
        let left = _mm256_cmpgt_epi32(a.y, b.y);
        _mm256_xor_si256(_mm256_or_si256(top, left), _mm256_set1_epi32(-1))
    }

    #[inline]
    #[target_feature(enable = "avx2")]
    fn mask(v: __m256i) -> u32 {
        _mm256_movemask_ps(_mm256_castsi256_ps(v)) as u32
    }

    /// The row loop of [`super::quads`].
    ///
    /// # Safety
    /// The CPU must have AVX2, and `max(top, bottom) + quads + 1` must not exceed the length
    /// of the chunk's flags and colours, `max(vtop, vbottom) + quads + 1` that of its
    /// projections.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn quads_row<S: RowSink>(
        chunk: &Chunk<'_>,
        quads: usize,
        width: u32,
        height: u32,
        sink: &mut S,
    ) -> usize {
        let mut lanes = Lanes::default();
        let mut qc = 0;
        while qc + LANES <= quads {
            // SAFETY: corner b of quad qc + 7 is at top + qc + 8 ≤ top + quads (and d the
            // same from bottom), within the caller's bound.
            unsafe { self::quads(chunk, qc, width, height, &mut lanes) };
            if lanes.fallback != 0 {
                sink.chunk(qc, &lanes);
            } else if lanes.two != 0 {
                commit::<2, S>(sink, &lanes);
            } else if lanes.covered != 0 {
                commit::<1, S>(sink, &lanes);
            }
            qc += LANES;
        }
        qc
    }

    /// [`commit`] for the tests.
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[cfg(test)]
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn commit_for_tests<const SLOTS: usize, S: RowSink>(
        sink: &mut S,
        lanes: &Lanes,
    ) {
        commit::<SLOTS, S>(sink, lanes)
    }

    /// The keys `depth << 32 | rgb` of a slot's 8 lanes and their z-buffer indices, a lane
    /// not in `lanes` at its spare key (`spares`).
    #[inline]
    #[target_feature(enable = "avx2")]
    fn slot_keys(
        lanes: u32,
        index: &[u32; LANES],
        depth: &[u32; LANES],
        rgb: &[u32; LANES],
        spares: __m256i,
        last: __m256i,
    ) -> ([u64; LANES], [u32; LANES]) {
        let bits = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
        let used = _mm256_cmpeq_epi32(
            _mm256_and_si256(_mm256_set1_epi32(lanes as i32), bits),
            bits,
        );
        // SAFETY: the arrays hold 8 u32; unaligned loads.
        let (index, depth, rgb) = unsafe {
            (
                _mm256_loadu_si256(index.as_ptr().cast()),
                _mm256_loadu_si256(depth.as_ptr().cast()),
                _mm256_loadu_si256(rgb.as_ptr().cast()),
            )
        };
        let index = sel(used, index, spares);
        // Every index is within the z-buffer (checked here, once for the stores).
        let in_range = _mm256_cmpeq_epi32(_mm256_max_epu32(index, last), last);
        assert!(
            mask(in_range) == 0xff,
            "a kernel sample is outside the z-buffer"
        );
        // Lanes 0, 1, 4, 5 and 2, 3, 6, 7.
        let (lo, hi) = (
            _mm256_unpacklo_epi32(rgb, depth),
            _mm256_unpackhi_epi32(rgb, depth),
        );
        let mut k = [0u64; LANES];
        let mut at = [0u32; LANES];
        // SAFETY: `k` holds 8 u64, `at` 8 u32; unaligned stores.
        unsafe {
            _mm256_storeu_si256(
                k.as_mut_ptr().cast(),
                _mm256_permute2x128_si256::<0x20>(lo, hi),
            );
            _mm256_storeu_si256(
                k.as_mut_ptr().add(4).cast(),
                _mm256_permute2x128_si256::<0x31>(lo, hi),
            );
            _mm256_storeu_si256(at.as_mut_ptr().cast(), index);
        }
        (k, at)
    }

    /// The depth test and write of a chunk's samples when no lane needs the scalar paths:
    /// slot 0 of its covered lanes and, with `SLOTS` = 2, slot 1 of those with two, lane by
    /// lane in quad order (a lane's slot 0, then its slot 1). Branch-free: every lane
    /// writes each slot, a slot without a sample to the lane's spare key; a sample is
    /// replaced only by a strictly nearer one, so two lanes on one sample keep the nearer and
    /// the first on a tie, as `Target::store` in quad order.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn commit<const SLOTS: usize, S: RowSink>(sink: &mut S, lanes: &Lanes) {
        #[cfg(test)]
        {
            sink.hits(lanes.covered, &lanes.index[0]);
            if SLOTS == 2 {
                sink.hits(lanes.two, &lanes.index[1]);
            }
        }
        // Its length was checked once per row ([`super::quads`]); every index is checked
        // against it in `slot_keys`.
        let keys = sink.keys();
        let spares = _mm256_add_epi32(
            _mm256_set1_epi32((keys.len() - SPARE_KEYS) as i32),
            _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
        );
        let last = _mm256_set1_epi32((keys.len() - 1) as i32);
        let used = [lanes.covered, lanes.two];
        let slot = |s: usize| {
            let l = lanes;
            slot_keys(used[s], &l.index[s], &l.depth[s], &l.rgb[s], spares, last)
        };
        let (k0, at0) = slot(0);
        let (k1, at1) = if SLOTS == 2 {
            slot(1)
        } else {
            ([0; LANES], [0; LANES])
        };
        let mut write = |key: u64, i: u32| {
            // SAFETY: i < keys.len() (checked in `slot_keys`).
            let slot = unsafe { keys.get_unchecked_mut(i as usize) };
            let old = *slot;
            // `key < old's depth half` exactly when its depth is smaller (colour < 2^32).
            *slot = if key < old & 0xffff_ffff_0000_0000 {
                key
            } else {
                old
            };
        };
        for i in 0..LANES {
            write(k0[i], at0[i]);
            if SLOTS == 2 {
                write(k1[i], at1[i]);
            }
        }
    }

    /// The kernel for the quads `qc..qc + 8`.
    ///
    /// # Safety
    /// The CPU must have AVX2, and `max(top, bottom) + qc + 9` must not exceed the length of
    /// the chunk's flags and colours, `max(vtop, vbottom) + qc + 9` that of its projections.
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn quads(chunk: &Chunk<'_>, qc: usize, width: u32, height: u32, out: &mut Lanes) {
        let ones = _mm256_set1_epi32(-1);
        // Classification (computed once per surface).
        // SAFETY: the caller's bound covers the 8 flags at `top + qc`.
        let flags = _mm256_cvtepu8_epi32(unsafe {
            _mm_loadl_epi64(chunk.flags.as_ptr().add(chunk.top + qc).cast())
        });
        let flag = |f: u8| {
            let f = _mm256_set1_epi32(i32::from(f));
            _mm256_cmpeq_epi32(_mm256_and_si256(flags, f), f)
        };
        let (full, split) = (flag(super::FULL), flag(super::SPLIT_BC));
        // The scalar `full_quad`'s box.
        // SAFETY (every `corners_*` call): the caller's bound.
        let rows = [chunk.vtop, chunk.vbottom];
        let [xa, xb, xc, xd] = unsafe { corners_i(rows, chunk.x, qc) };
        let [ya, yb, yc, yd] = unsafe { corners_i(rows, chunk.y, qc) };
        // An unusable vertex (x = i32::MIN) needs no test of its own: with a usable one its
        // box is far larger than 2×2 (`big`), with none it is empty.
        let min4 = |a, b, c, d| _mm256_min_epi32(_mm256_min_epi32(a, b), _mm256_min_epi32(c, d));
        let max4 = |a, b, c, d| _mm256_max_epi32(_mm256_max_epi32(a, b), _mm256_max_epi32(c, d));
        let SampleBoxes {
            c: [c0, c1],
            r: [r0, r1],
            empty,
            big,
        } = sample_boxes(
            [min4(xa, xb, xc, xd), max4(xa, xb, xc, xd)],
            [min4(ya, yb, yc, yd), max4(ya, yb, yc, yd)],
            width,
            height,
        );
        // Fallback: not full, or (not empty and big).
        let fallback = _mm256_or_si256(
            _mm256_xor_si256(full, ones),
            _mm256_andnot_si256(empty, big),
        );
        let simple = _mm256_andnot_si256(_mm256_or_si256(fallback, empty), ones);
        out.full = mask(full);
        out.split = mask(split);
        out.fallback = mask(fallback);
        if mask(simple) == 0 {
            out.covered = 0;
            out.two = 0;
            return;
        }
        let boxes = Boxes {
            split,
            simple,
            c: [c0, c1],
            r: [r0, r1],
            x: [xa, xb, xc, xd],
            y: [ya, yb, yc, yd],
        };
        // SAFETY: the caller's bound.
        // SAFETY: the caller's bound.
        unsafe {
            if !samples::<false>(&boxes, chunk, qc, width, out) {
                samples::<true>(&boxes, chunk, qc, width, out);
            }
        }
    }

    /// Per lane, the samples in a fixed-point bounding box: the first and last column and row
    /// clipped to the grid, whether none is left, and whether the box held more than 2×2
    /// samples before clipping (that decides, as in the scalar paths: a shape reaching far
    /// outside the grid can have a small clipped box and vertices too far for i32 edges).
    struct SampleBoxes {
        c: [__m256i; 2],
        r: [__m256i; 2],
        empty: __m256i,
        big: __m256i,
    }

    /// [`SampleBoxes`] of the bounding boxes `[min, max]` in x and y on a `width × height`
    /// grid.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn sample_boxes(x: [__m256i; 2], y: [__m256i; 2], width: u32, height: u32) -> SampleBoxes {
        let (zero, one) = (_mm256_setzero_si256(), _mm256_set1_epi32(1));
        let round_up = _mm256_set1_epi32((1 << SUB_BITS) - 1);
        let ceil_sample =
            |v: __m256i| _mm256_srai_epi32::<{ SUB_BITS as i32 }>(_mm256_add_epi32(v, round_up));
        let floor_sample = |v: __m256i| _mm256_srai_epi32::<{ SUB_BITS as i32 }>(v);
        let (c0u, c1u) = (ceil_sample(x[0]), floor_sample(x[1]));
        let (r0u, r1u) = (ceil_sample(y[0]), floor_sample(y[1]));
        let c0 = _mm256_max_epi32(c0u, zero);
        let c1 = _mm256_min_epi32(c1u, _mm256_set1_epi32(width as i32 - 1));
        let r0 = _mm256_max_epi32(r0u, zero);
        let r1 = _mm256_min_epi32(r1u, _mm256_set1_epi32(height as i32 - 1));
        SampleBoxes {
            c: [c0, c1],
            r: [r0, r1],
            empty: _mm256_or_si256(_mm256_cmpgt_epi32(c0, c1), _mm256_cmpgt_epi32(r0, r1)),
            big: _mm256_or_si256(
                _mm256_cmpgt_epi32(_mm256_sub_epi32(c1u, c0u), one),
                _mm256_cmpgt_epi32(_mm256_sub_epi32(r1u, r0u), one),
            ),
        }
    }

    /// A lane's first two covered samples (in row-major order, slots 0 and 1) and whether it
    /// has a third, as the edge tests find them.
    struct Slots {
        slot: [Slot; 2],
        /// Lanes with a sample in slot 0, slot 1.
        has: [__m256i; 2],
        /// Lanes with three or more.
        more: __m256i,
    }

    impl Slots {
        /// Puts the samples of the lanes `inside` (edge functions `e`, `second`, z-buffer
        /// `index`) into each lane's first free slot.
        #[inline]
        #[target_feature(enable = "avx2")]
        fn assign(&mut self, e: [__m256i; 3], second: __m256i, index: __m256i, inside: __m256i) {
            let [has1, has2] = self.has;
            let to0 = _mm256_andnot_si256(has1, inside);
            let to1 = _mm256_and_si256(inside, _mm256_andnot_si256(has2, has1));
            self.more = _mm256_or_si256(self.more, _mm256_and_si256(inside, has2));
            self.has = [_mm256_or_si256(has1, to0), _mm256_or_si256(has2, to1)];
            for (slot, m) in self.slot.iter_mut().zip([to0, to1]) {
                for (se, &ee) in slot.e.iter_mut().zip(&e) {
                    *se = sel(m, ee, *se);
                }
                slot.second = sel(m, second, slot.second);
                slot.index = sel(m, index, slot.index);
            }
        }
    }

    /// What [`quads`] found for the lanes that may take the fast path.
    struct Boxes {
        /// Split on the diagonal b–c.
        split: __m256i,
        /// Lanes whose box holds 1 to 2×2 samples (and no fallback).
        simple: __m256i,
        /// The box's first and last column and row.
        c: [__m256i; 2],
        r: [__m256i; 2],
        /// Fixed-point corners a, b, c, d.
        x: [__m256i; 4],
        y: [__m256i; 4],
    }

    /// The edge tests and shading of the box samples of the simple lanes (second half of
    /// [`quads`]).
    ///
    /// # Safety
    /// As for [`quads`].
    #[target_feature(enable = "avx2")]
    unsafe fn samples<const EXACT: bool>(
        bx: &Boxes,
        chunk: &Chunk<'_>,
        qc: usize,
        width: u32,
        out: &mut Lanes,
    ) -> bool {
        let ones = _mm256_set1_epi32(-1);
        let zero = _mm256_setzero_si256();
        let one = _mm256_set1_epi32(1);
        let (split, simple) = (bx.split, bx.simple);
        let ([c0, c1], [r0, r1]) = (bx.c, bx.r);
        let ([xa, xb, xc, xd], [ya, yb, yc, yd]) = (bx.x, bx.y);
        let base = _mm256_add_epi32(_mm256_mullo_epi32(r0, _mm256_set1_epi32(width as i32)), c0);
        let two_cols = _mm256_cmpgt_epi32(c1, c0);
        let two_rows = _mm256_cmpgt_epi32(r1, r0);
        // Corners relative to the box's first sample.
        let (ox, oy) = (
            _mm256_slli_epi32::<{ SUB_BITS as i32 }>(c0),
            _mm256_slli_epi32::<{ SUB_BITS as i32 }>(r0),
        );
        let rel = |x: __m256i, y: __m256i| P {
            x: _mm256_sub_epi32(x, ox),
            y: _mm256_sub_epi32(y, oy),
        };
        let (pa, pb, pc, pd) = (rel(xa, ya), rel(xb, yb), rel(xc, yc), rel(xd, yd));
        let not_split = _mm256_xor_si256(split, ones);
        // Edge tests for each sample of the box; a lane's first two covered samples (in
        // row-major order) go to slots 0 and 1, shaded afterwards in one pass per slot (most
        // lanes cover one sample); a lane that covers three or more takes the scalar path.
        // Every simple lane's box holds sample (0, 0): its covered lanes fill slot 0.
        let tri = Tri {
            pa,
            pb,
            pc,
            pd,
            split,
            not_split,
        };
        let Some(first) = tri.test::<0, 0, EXACT>(simple) else {
            return false;
        };
        let empty_slot = Slot {
            e: [zero; 3],
            second: zero,
            index: zero,
        };
        let mut slots = Slots {
            slot: [
                Slot {
                    e: first.e,
                    second: first.second,
                    index: base,
                },
                empty_slot,
            ],
            has: [first.inside, zero],
            more: zero,
        };
        let w_vec = _mm256_set1_epi32(width as i32);
        let mut assign = |t: Tested, index: __m256i| slots.assign(t.e, t.second, index, t.inside);
        let right = _mm256_and_si256(simple, two_cols);
        if mask(right) != 0 {
            let Some(t) = tri.test::<1, 0, EXACT>(right) else {
                return false;
            };
            if mask(t.inside) != 0 {
                assign(t, _mm256_add_epi32(base, one));
            }
        }
        let below = _mm256_and_si256(simple, two_rows);
        if mask(below) != 0 {
            let Some(t) = tri.test::<0, 1, EXACT>(below) else {
                return false;
            };
            if mask(t.inside) != 0 {
                assign(t, _mm256_add_epi32(base, w_vec));
            }
            let diagonal = _mm256_and_si256(below, two_cols);
            if mask(diagonal) != 0 {
                let Some(t) = tri.test::<1, 1, EXACT>(diagonal) else {
                    return false;
                };
                if mask(t.inside) != 0 {
                    assign(t, _mm256_add_epi32(_mm256_add_epi32(base, w_vec), one));
                }
            }
        }
        let Slots {
            slot: slots,
            has: [has1, has2],
            more,
        } = slots;
        let covered = _mm256_andnot_si256(more, has1);
        out.fallback |= mask(more);
        out.covered = mask(covered);
        out.two = mask(_mm256_andnot_si256(more, has2));
        let vrows = [chunk.vtop, chunk.vbottom];
        let [iza, izb, izc, izd] = unsafe { corners_f(vrows, chunk.iz, qc) };
        let [ca, cb, cc, cd] = unsafe { corners_i([chunk.top, chunk.bottom], chunk.rgb, qc) };
        for (k, slot) in slots.iter().enumerate() {
            if mask(if k == 0 { covered } else { has2 }) == 0 {
                continue;
            }
            let (depth, rgb) = shade(
                slot,
                split,
                not_split,
                [iza, izb, izc, izd],
                [ca, cb, cc, cd],
            );
            store(&mut out.index[k], slot.index);
            store(&mut out.depth[k], depth);
            store(&mut out.rgb[k], rgb);
        }
        true
    }

    /// A lane's quad relative to its box's first sample, for the edge tests.
    struct Tri {
        pa: P,
        pb: P,
        pc: P,
        pd: P,
        split: __m256i,
        not_split: __m256i,
    }

    /// One box sample's edge test.
    struct Tested {
        /// The edge functions of the triangle the sample can be in.
        e: [__m256i; 3],
        /// Whether that is the split's second triangle.
        second: __m256i,
        /// The lanes (of those asked) whose triangle covers the sample.
        inside: __m256i,
    }

    /// `edge(a, b, 0)`, the edge function at the origin: the cross product `a × b` (the
    /// same integer as the scalar `edge32`, which expands to it).
    #[inline]
    #[target_feature(enable = "avx2")]
    fn cross(a: P, b: P) -> __m256i {
        _mm256_sub_epi32(_mm256_mullo_epi32(a.x, b.y), _mm256_mullo_epi32(a.y, b.x))
    }

    impl Tri {
        /// The edge test of box sample (COL, ROW) in the lanes `in_box`, with the scalar
        /// `full_quad`'s result. The quad's five edge functions at the sample (its four sides
        /// and the diagonal) decide it: where none is 0 the fill rule's biases cannot matter
        /// (an edge passes exactly when its function is > 0), so the diagonal's sign picks the
        /// triangle and two sides test it. With `EXACT`, [`Tri::exact`], the scalar test
        /// operation for operation; without, `None` when a lane asked has a 0 (the caller
        /// then redoes the chunk exactly).
        #[inline]
        #[target_feature(enable = "avx2")]
        fn test<const COL: i32, const ROW: i32, const EXACT: bool>(
            &self,
            in_box: __m256i,
        ) -> Option<Tested> {
            if EXACT {
                return Some(self.exact::<COL, ROW>(in_box));
            }
            let zero = _mm256_setzero_si256();
            let at = |p: P| P {
                x: _mm256_sub_epi32(p.x, _mm256_set1_epi32(COL << SUB_BITS)),
                y: _mm256_sub_epi32(p.y, _mm256_set1_epi32(ROW << SUB_BITS)),
            };
            let (a, b, c, d) = (at(self.pa), at(self.pb), at(self.pc), at(self.pd));
            let split = self.split;
            let (ab, bd, dc, ca) = (cross(a, b), cross(b, d), cross(d, c), cross(c, a));
            // The diagonal, directed as in the split's second triangle: a → d or c → b.
            let diag = sel(split, cross(c, b), cross(a, d));
            let is_zero = |v| _mm256_cmpeq_epi32(v, zero);
            let zeros = _mm256_or_si256(
                _mm256_or_si256(_mm256_or_si256(is_zero(ab), is_zero(bd)), is_zero(dc)),
                _mm256_or_si256(is_zero(ca), is_zero(diag)),
            );
            if mask(_mm256_and_si256(zeros, in_box)) != 0 {
                return None;
            }
            // The sides of the first triangle besides a → b (the second's besides d → c):
            // split a–d: b → d (c → a), split b–c: c → a (b → d).
            let x = sel(split, ca, bd);
            let y = sel(split, bd, ca);
            let second = _mm256_cmpgt_epi32(diag, zero);
            // Sign bits: a side of the triangle the diagonal picks is negative.
            let bad = _mm256_castps_si256(_mm256_blendv_ps(
                _mm256_castsi256_ps(_mm256_or_si256(dc, y)),
                _mm256_castsi256_ps(_mm256_or_si256(ab, x)),
                _mm256_castsi256_ps(diag),
            ));
            let inside = _mm256_andnot_si256(_mm256_srai_epi32::<31>(bad), in_box);
            // Opposite v0, v1, v2 of TRIS[split][second]: first (a b d | a b c):
            // [b→d | −diag, −diag | c→a, a→b]; second (a d c | b d c): [d→c, c→a | diag,
            // diag | b→d].
            let neg = _mm256_sub_epi32(zero, diag);
            let e = [
                sel(second, dc, sel(split, neg, x)),
                sel(second, sel(split, diag, y), sel(split, x, neg)),
                sel(second, sel(split, y, diag), ab),
            ];
            Some(Tested { e, second, inside })
        }

        /// [`Tri::test`] as the scalar `full_quad` computes it: the diagonal's biased edge
        /// test picks the triangle, then its three biased edge tests.
        #[inline]
        #[target_feature(enable = "avx2")]
        fn exact<const COL: i32, const ROW: i32>(&self, in_box: __m256i) -> Tested {
            let ones = _mm256_set1_epi32(-1);
            let px = _mm256_set1_epi32(COL << SUB_BITS);
            let py = _mm256_set1_epi32(ROW << SUB_BITS);
            let split = self.split;
            let (dp, dq) = (
                sel_p(split, self.pc, self.pa),
                sel_p(split, self.pb, self.pd),
            );
            let second =
                _mm256_cmpgt_epi32(_mm256_add_epi32(edge(dp, dq, px, py), bias(dp, dq)), ones);
            let [m0, m1, m2] = vertex_masks(split, self.not_split, second);
            let v0 = sel_p(m0, self.pb, self.pa);
            let v1 = sel_p(m1, self.pd, self.pb);
            let v2 = sel_p(m2, self.pd, self.pc);
            let e = [
                edge(v1, v2, px, py),
                edge(v2, v0, px, py),
                edge(v0, v1, px, py),
            ];
            let inside_bits = _mm256_or_si256(
                _mm256_or_si256(
                    _mm256_add_epi32(e[0], bias(v1, v2)),
                    _mm256_add_epi32(e[1], bias(v2, v0)),
                ),
                _mm256_add_epi32(e[2], bias(v0, v1)),
            );
            let inside = _mm256_andnot_si256(_mm256_srai_epi32::<31>(inside_bits), in_box);
            Tested { e, second, inside }
        }
    }

    /// The samples a lane may write, until shaded.
    #[derive(Clone, Copy)]
    struct Slot {
        /// The triangle's edge functions opposite v0, v1, v2.
        e: [__m256i; 3],
        /// Whether the sample is in the split's second triangle.
        second: __m256i,
        /// z-buffer index.
        index: __m256i,
    }

    /// Which corner each vertex of the sample's triangle (TRIS[split][second]) is, as masks:
    /// v0 = b (else a) for split b–c's second triangle; v1 = d (else b) in a second
    /// triangle; v2 = d (else c) for split a–d's first.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn vertex_masks(split: __m256i, not_split: __m256i, second: __m256i) -> [__m256i; 3] {
        [
            _mm256_and_si256(split, second),
            second,
            _mm256_andnot_si256(second, not_split),
        ]
    }

    /// The patch kernel: see [`super::patch_samples`].
    ///
    /// # Safety
    /// The CPU must have AVX2, and `t + 8` must not exceed the length of any of the arrays
    /// of `tris` and `out`.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn patch_samples(
        tris: &super::PatchTris<'_>,
        t: usize,
        pm: &[[f32; 4]; 3],
        [width, height]: [u32; 2],
        out: &mut super::PatchSamples,
    ) {
        let zero = _mm256_setzero_si256();
        let three = _mm256_set1_epi32(3);
        let projector = Projector::new(pm);
        // SAFETY (every load and store): the caller's bound; unaligned.
        let projected: [(__m256i, __m256i, __m256); 3] = std::array::from_fn(|i| unsafe {
            projector.project(
                load_f(tris.x[i], t),
                load_f(tris.y[i], t),
                load_f(tris.z[i], t),
            )
        });
        let v: [P; 3] = projected.map(|(x, y, _)| P { x, y });
        let put = |dst: &mut [u32], val: __m256i| unsafe {
            _mm256_storeu_si256(dst.as_mut_ptr().add(t).cast(), val)
        };
        let bx = patch_box(&v, width, height);
        if mask(bx.simple) == 0 {
            put(&mut out.state, _mm256_and_si256(bx.general, three));
            out.nonzero[t / LANES] = mask(bx.general) as u8;
            return;
        }
        let found = patch_slots(&v, &bx, width);
        // State: 3 for the general path, else the number of covered samples.
        let count = _mm256_sub_epi32(_mm256_sub_epi32(zero, found.has[0]), found.has[1]);
        let state = sel(
            _mm256_or_si256(bx.general, found.more),
            three,
            _mm256_and_si256(count, _mm256_and_si256(bx.simple, three)),
        );
        put(&mut out.state, state);
        out.nonzero[t / LANES] = mask(_mm256_cmpgt_epi32(state, zero)) as u8;
        let iz: [__m256; 3] = projected.map(|(_, _, iz)| iz);
        for (k, slot) in found.slot.iter().enumerate() {
            if mask(found.has[k]) != 0 {
                put(&mut out.index[k], slot.index);
                put(&mut out.depth[k], flat_depth(&slot.e, iz));
            }
        }
    }

    /// The sample box of 8 patch triangles (the scalar `topology::patch_sample`'s).
    struct PatchBox {
        /// First column and row, clipped to the grid.
        c0: __m256i,
        r0: __m256i,
        /// Whether the clipped box has a second column, a second row.
        two_cols: __m256i,
        two_rows: __m256i,
        /// Lanes for the general raster: usable, a sample in the clipped box, and more than
        /// 2×2 before clipping.
        general: __m256i,
        /// Lanes for the kernel: usable, a sample in the box, at most 2×2 before clipping.
        simple: __m256i,
    }

    #[inline]
    #[target_feature(enable = "avx2")]
    fn patch_box(v: &[P; 3], width: u32, height: u32) -> PatchBox {
        let ones = _mm256_set1_epi32(-1);
        let unusable_x = _mm256_set1_epi32(i32::MIN);
        let unusable = _mm256_or_si256(
            _mm256_or_si256(
                _mm256_cmpeq_epi32(v[0].x, unusable_x),
                _mm256_cmpeq_epi32(v[1].x, unusable_x),
            ),
            _mm256_cmpeq_epi32(v[2].x, unusable_x),
        );
        let min3 = |a, b, c| _mm256_min_epi32(_mm256_min_epi32(a, b), c);
        let max3 = |a, b, c| _mm256_max_epi32(_mm256_max_epi32(a, b), c);
        let bx = sample_boxes(
            [min3(v[0].x, v[1].x, v[2].x), max3(v[0].x, v[1].x, v[2].x)],
            [min3(v[0].y, v[1].y, v[2].y), max3(v[0].y, v[1].y, v[2].y)],
            width,
            height,
        );
        let drawn = _mm256_andnot_si256(_mm256_or_si256(unusable, bx.empty), ones);
        PatchBox {
            c0: bx.c[0],
            r0: bx.r[0],
            two_cols: _mm256_cmpgt_epi32(bx.c[1], bx.c[0]),
            two_rows: _mm256_cmpgt_epi32(bx.r[1], bx.r[0]),
            general: _mm256_and_si256(drawn, bx.big),
            simple: _mm256_andnot_si256(bx.big, drawn),
        }
    }

    /// The edge tests of the box samples of the simple lanes: the scalar raster's edge
    /// functions and biases (the edge opposite each vertex), relative to the box's first
    /// sample. (Patches are flat: the slots' `second` is unused.)
    #[inline]
    #[target_feature(enable = "avx2")]
    fn patch_slots(v: &[P; 3], bx: &PatchBox, width: u32) -> Slots {
        let zero = _mm256_setzero_si256();
        let (ox, oy) = (
            _mm256_slli_epi32::<{ SUB_BITS as i32 }>(bx.c0),
            _mm256_slli_epi32::<{ SUB_BITS as i32 }>(bx.r0),
        );
        let p: [P; 3] = std::array::from_fn(|i| P {
            x: _mm256_sub_epi32(v[i].x, ox),
            y: _mm256_sub_epi32(v[i].y, oy),
        });
        let b = [bias(p[1], p[2]), bias(p[2], p[0]), bias(p[0], p[1])];
        let w_vec = _mm256_set1_epi32(width as i32);
        let base = _mm256_add_epi32(_mm256_mullo_epi32(bx.r0, w_vec), bx.c0);
        let empty_slot = Slot {
            e: [zero; 3],
            second: zero,
            index: zero,
        };
        let mut found = Slots {
            slot: [empty_slot; 2],
            has: [zero; 2],
            more: zero,
        };
        for sample in 0..4 {
            let (col, row) = (sample & 1, sample >> 1);
            let mut in_box = bx.simple;
            if col == 1 {
                in_box = _mm256_and_si256(in_box, bx.two_cols);
            }
            if row == 1 {
                in_box = _mm256_and_si256(in_box, bx.two_rows);
            }
            if mask(in_box) == 0 {
                continue;
            }
            let (px, py) = (
                _mm256_set1_epi32(col << SUB_BITS),
                _mm256_set1_epi32(row << SUB_BITS),
            );
            let e = [
                edge(p[1], p[2], px, py),
                edge(p[2], p[0], px, py),
                edge(p[0], p[1], px, py),
            ];
            let bits = _mm256_or_si256(
                _mm256_or_si256(_mm256_add_epi32(e[0], b[0]), _mm256_add_epi32(e[1], b[1])),
                _mm256_add_epi32(e[2], b[2]),
            );
            let inside = _mm256_andnot_si256(_mm256_srai_epi32::<31>(bits), in_box);
            if mask(inside) == 0 {
                continue;
            }
            let mut index = _mm256_add_epi32(base, _mm256_set1_epi32(col));
            if row == 1 {
                index = _mm256_add_epi32(index, w_vec);
            }
            found.assign(e, zero, index, inside);
        }
        found
    }

    /// The depth half of `Target::sample`'s key for edge functions `e` and vertex 1/z `iz`,
    /// operation for operation.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn flat_depth(e: &[__m256i; 3], iz: [__m256; 3]) -> __m256i {
        let area = _mm256_cvtepi32_ps(_mm256_add_epi32(_mm256_add_epi32(e[0], e[1]), e[2]));
        let a0 = _mm256_mul_ps(_mm256_cvtepi32_ps(e[0]), iz[0]);
        let a1 = _mm256_mul_ps(_mm256_cvtepi32_ps(e[1]), iz[1]);
        let a2 = _mm256_mul_ps(_mm256_cvtepi32_ps(e[2]), iz[2]);
        let sum = _mm256_add_ps(_mm256_add_ps(a0, a1), a2);
        let d = _mm256_div_ps(_mm256_set1_ps(1.0), _mm256_mul_ps(sum, area));
        let z_inv = _mm256_mul_ps(_mm256_mul_ps(sum, sum), d);
        _mm256_xor_si256(_mm256_castps_si256(z_inv), _mm256_set1_epi32(-1))
    }

    /// The constants of the vertex projection for a view matrix `pm` (`super::View::p`).
    #[derive(Clone, Copy)]
    pub(super) struct Projector {
        m: [[__m256; 4]; 3],
    }

    impl Projector {
        #[inline]
        #[target_feature(enable = "avx2")]
        pub(super) fn new(pm: &[[f32; 4]; 3]) -> Self {
            Projector {
                m: pm.map(|row| row.map(|v| _mm256_set1_ps(v))),
            }
        }

        /// `super::View::project` of 8 points, with a point of z ≤ 0 unusable (as
        /// `super::super::project_points`): fixed-point x (or `UNUSABLE`), y, and 1/z.
        #[inline]
        #[target_feature(enable = "avx2")]
        pub(super) fn project(
            &self,
            x: __m256,
            y: __m256,
            z: __m256,
        ) -> (__m256i, __m256i, __m256) {
            let near = _mm256_set1_ps(crate::mesh::raster::NEAR_PLANE_M as f32);
            let guard = _mm256_set1_ps(crate::mesh::raster::GUARD_PX);
            let sub = _mm256_set1_ps(crate::mesh::raster::SUB as f32);
            let abs = _mm256_castsi256_ps(_mm256_set1_epi32(i32::MAX));
            let row = |r: &[__m256; 4]| {
                _mm256_add_ps(
                    _mm256_add_ps(
                        _mm256_add_ps(_mm256_mul_ps(r[0], x), _mm256_mul_ps(r[1], y)),
                        _mm256_mul_ps(r[2], z),
                    ),
                    r[3],
                )
            };
            let m = &self.m;
            let zc = row(&m[2]);
            let inv = _mm256_div_ps(_mm256_set1_ps(1.0), zc);
            let u = _mm256_mul_ps(row(&m[0]), inv);
            let v = _mm256_mul_ps(row(&m[1]), inv);
            let ok = _mm256_and_ps(
                _mm256_cmp_ps::<_CMP_GT_OQ>(zc, near),
                _mm256_and_ps(
                    _mm256_cmp_ps::<_CMP_LT_OQ>(_mm256_and_ps(u, abs), guard),
                    _mm256_cmp_ps::<_CMP_LT_OQ>(_mm256_and_ps(v, abs), guard),
                ),
            );
            let usable = _mm256_and_ps(ok, _mm256_cmp_ps::<_CMP_GT_OQ>(z, _mm256_setzero_ps()));
            let px = _mm256_cvtps_epi32(_mm256_mul_ps(_mm256_and_ps(u, ok), sub));
            let py = _mm256_cvtps_epi32(_mm256_mul_ps(_mm256_and_ps(v, ok), sub));
            let px =
                _mm256_blendv_epi8(_mm256_set1_epi32(i32::MIN), px, _mm256_castps_si256(usable));
            (px, py, inv)
        }
    }

    /// [`super::project`].
    ///
    /// # Safety
    /// The CPU must have AVX2; every array has the length of `src[0]`.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn project(
        src: [&[f32]; 3],
        pm: &[[f32; 4]; 3],
        out_xy: [&mut [i32]; 2],
        out_iz: &mut [f32],
    ) -> usize {
        let projector = Projector::new(pm);
        let [xs, ys, zs] = src;
        let [out_x, out_y] = out_xy;
        let n = xs.len();
        let mut i = 0;
        while i + LANES <= n {
            // SAFETY: i + 8 ≤ n, the length of every array (the caller's precondition);
            // unaligned loads and stores.
            unsafe {
                let (x, y, z) = (load_f(xs, i), load_f(ys, i), load_f(zs, i));
                let (px, py, inv) = projector.project(x, y, z);
                _mm256_storeu_si256(out_x.as_mut_ptr().add(i).cast(), px);
                _mm256_storeu_si256(out_y.as_mut_ptr().add(i).cast(), py);
                _mm256_storeu_ps(out_iz.as_mut_ptr().add(i), inv);
            }
            i += LANES;
        }
        i
    }

    /// [`super::resolve_groups`].
    ///
    /// # Safety
    /// The CPU must have AVX2; `rgb_out` holds 3 and `mask_out` 1 byte per key.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn resolve_groups(
        keys: &mut [u64],
        rgb_out: &mut [u8],
        mask_out: &mut [u8],
    ) -> (u64, usize) {
        let empty = _mm256_set1_epi64x(-1);
        // Low dwords of 4 u64 to the low half; then bytes 0–2 of each dword packed per lane.
        let low_dwords = _mm256_setr_epi32(0, 2, 4, 6, 1, 3, 5, 7);
        let rgb_bytes = _mm256_setr_epi8(
            0, 1, 2, 4, 5, 6, 8, 9, 10, 12, 13, 14, -1, -1, -1, -1, 0, 1, 2, 4, 5, 6, 8, 9, 10, 12,
            13, 14, -1, -1, -1, -1,
        );
        // Each group writes 28 RGB bytes (the last 4 rewritten by the next group or the
        // caller's loop), so it stops while 32 remain.
        let groups = (keys.len() / 8).min(if rgb_out.len() >= 32 {
            (rgb_out.len() - 32) / 24 + 1
        } else {
            0
        });
        // Minus the number of empty samples, per lane (at most `groups` each).
        assert!(
            groups <= i32::MAX as usize,
            "too many samples to count in i32 lanes"
        );
        let mut empties = _mm256_setzero_si256();
        for g in 0..groups {
            let i = 8 * g;
            // SAFETY: i + 8 ≤ keys.len(); unaligned loads and stores.
            let (k0, k1) = unsafe {
                let p = keys.as_mut_ptr().add(i).cast::<__m256i>();
                let k = (_mm256_loadu_si256(p), _mm256_loadu_si256(p.add(1)));
                _mm256_storeu_si256(p, empty);
                _mm256_storeu_si256(p.add(1), empty);
                k
            };
            // The keys' low dwords in order. A key is empty exactly when its low dword is all
            // ones: a colour's top byte is 0.
            let low = _mm256_permute2x128_si256::<0x20>(
                _mm256_permutevar8x32_epi32(k0, low_dwords),
                _mm256_permutevar8x32_epi32(k1, low_dwords),
            );
            let is_empty = _mm256_cmpeq_epi32(low, empty);
            empties = _mm256_add_epi32(empties, is_empty);
            let packed = _mm256_shuffle_epi8(_mm256_andnot_si256(is_empty, low), rgb_bytes);
            // SAFETY: 3i + 32 ≤ rgb_out.len(); i + 8 ≤ mask_out.len() (= keys.len()).
            unsafe {
                let out = rgb_out.as_mut_ptr().add(3 * i);
                _mm_storeu_si128(out.cast(), _mm256_castsi256_si128(packed));
                _mm_storeu_si128(out.add(12).cast(), _mm256_extracti128_si256::<1>(packed));
            }
            let hit_bits = !(mask(is_empty) as usize) & 0xff;
            mask_out[i..i + 8].copy_from_slice(&super::SPREAD[hit_bits].to_le_bytes());
        }
        let mut lanes = [0i32; LANES];
        // SAFETY: `lanes` holds 8 i32; unaligned store.
        unsafe { _mm256_storeu_si256(lanes.as_mut_ptr().cast(), empties) };
        let empty_count: i64 = lanes.iter().map(|&v| i64::from(v)).sum();
        (((8 * groups) as i64 + empty_count) as u64, 8 * groups)
    }

    /// Shading: the scalar `Target::sample`, operation for operation. Returns the depth half
    /// of the key and the packed colour.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn shade(
        slot: &Slot,
        split: __m256i,
        not_split: __m256i,
        iz: [__m256; 4],
        c: [__m256i; 4],
    ) -> (__m256i, __m256i) {
        let [m0, m1, m2] = vertex_masks(split, not_split, slot.second);
        let [iza, izb, izc, izd] = iz;
        let [ca, cb, cc, cd] = c;
        let [e0, e1, e2] = slot.e;
        let iz0 = self_f(m0, izb, iza);
        let iz1 = self_f(m1, izd, izb);
        let iz2 = self_f(m2, izd, izc);
        let area = _mm256_cvtepi32_ps(_mm256_add_epi32(_mm256_add_epi32(e0, e1), e2));
        let a0 = _mm256_mul_ps(_mm256_cvtepi32_ps(e0), iz0);
        let a1 = _mm256_mul_ps(_mm256_cvtepi32_ps(e1), iz1);
        let a2 = _mm256_mul_ps(_mm256_cvtepi32_ps(e2), iz2);
        let sum = _mm256_add_ps(_mm256_add_ps(a0, a1), a2);
        let d = _mm256_div_ps(_mm256_set1_ps(1.0), _mm256_mul_ps(sum, area));
        let z_inv = _mm256_mul_ps(_mm256_mul_ps(sum, sum), d);
        let depth = _mm256_xor_si256(_mm256_castps_si256(z_inv), _mm256_set1_epi32(-1));
        let rr = _mm256_mul_ps(area, d);
        let c0 = sel(m0, cb, ca);
        let c1 = sel(m1, cd, cb);
        let c2 = sel(m2, cd, cc);
        let byte = _mm256_set1_epi32(0xff);
        let magic = _mm256_set1_ps(8_388_608.0);
        // Byte k of each colour as a dword (the colours' top byte is 0).
        let channel = |k: i8| {
            let z = -1i8;
            let pick = _mm256_setr_epi8(
                k,
                z,
                z,
                z,
                k + 4,
                z,
                z,
                z,
                k + 8,
                z,
                z,
                z,
                k + 12,
                z,
                z,
                z,
                k,
                z,
                z,
                z,
                k + 4,
                z,
                z,
                z,
                k + 8,
                z,
                z,
                z,
                k + 12,
                z,
                z,
                z,
            );
            let f = |c: __m256i| _mm256_cvtepi32_ps(_mm256_shuffle_epi8(c, pick));
            let val = _mm256_mul_ps(
                _mm256_add_ps(
                    _mm256_add_ps(_mm256_mul_ps(a0, f(c0)), _mm256_mul_ps(a1, f(c1))),
                    _mm256_mul_ps(a2, f(c2)),
                ),
                rr,
            );
            _mm256_and_si256(_mm256_castps_si256(_mm256_add_ps(val, magic)), byte)
        };
        let rgb = _mm256_or_si256(
            _mm256_or_si256(channel(0), _mm256_slli_epi32::<8>(channel(1))),
            _mm256_slli_epi32::<16>(channel(2)),
        );
        (depth, rgb)
    }
}

#[cfg(test)]
#[allow(unsafe_code)]
mod tests {
    use super::*;

    /// A z-buffer of 16 samples and its spare keys.
    struct Keys {
        keys: Vec<u64>,
        hits: Vec<u32>,
    }

    impl RowSink for Keys {
        fn keys(&mut self) -> &mut [u64] {
            &mut self.keys
        }
        fn chunk(&mut self, _: usize, _: &Lanes) {
            unreachable!("a common chunk");
        }
        fn hits(&mut self, covered: u32, index: &[u32; LANES]) {
            for (i, &idx) in index.iter().enumerate() {
                if covered >> i & 1 != 0 {
                    self.hits[idx as usize] += 1;
                }
            }
        }
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn the_kernel_commit_keeps_the_nearer_sample_and_the_first_on_a_tie() {
        if !available().contains(&Level::Avx2) {
            return;
        }
        let lanes = Lanes {
            // Lanes 0–4 covered; 5–7 not (their indices must not be written).
            covered: 0b1_1111,
            index: [[3, 3, 7, 7, 9, 10, 11, 12], [0; LANES]],
            depth: [[50, 50, 60, 40, 70, 1, 1, 1], [0; LANES]],
            // On the tie at 3 the second lane has the smaller colour (a full-key compare would
            // keep it).
            rgb: [[2, 1, 3, 4, 5, 6, 7, 8], [0; LANES]],
            ..Lanes::default()
        };
        let mut sink = Keys {
            keys: vec![super::super::EMPTY; 16 + SPARE_KEYS],
            hits: vec![0; 16 + SPARE_KEYS],
        };
        // An earlier, nearer sample at 9 stays.
        sink.keys[9] = 10 << 32 | 99;
        // SAFETY: the CPU has AVX2 (checked above).
        unsafe { avx2::commit_for_tests::<1, _>(&mut sink, &lanes) };
        let key = |d: u64, c: u64| d << 32 | c;
        assert_eq!(sink.keys[3], key(50, 2), "a tie keeps the first lane");
        assert_eq!(sink.keys[7], key(40, 4), "a nearer later lane replaces");
        assert_eq!(
            sink.keys[9],
            key(10, 99),
            "a farther sample does not replace"
        );
        for i in [10, 11, 12] {
            assert_eq!(
                sink.keys[i],
                super::super::EMPTY,
                "lane without a sample wrote {i}"
            );
        }
        assert_eq!(sink.hits[3], 2);
        assert_eq!(sink.hits[10], 0);
    }
}

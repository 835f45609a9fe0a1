use super::*;
use crate::splat::{PointCloud, SplatScratch, splat_view};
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

fn translation(t: [f64; 3]) -> Matrix4<f64> {
    let mut m = Matrix4::identity();
    for (i, v) in t.iter().enumerate() {
        m[(i, 3)] = *v;
    }
    m
}

fn rot_y(a: f64) -> Matrix4<f64> {
    let mut m = Matrix4::identity();
    let (c, s) = (a.cos(), a.sin());
    m[(0, 0)] = c;
    m[(0, 2)] = s;
    m[(2, 0)] = -s;
    m[(2, 2)] = c;
    m
}

struct Out {
    valid: u64,
    rgb: Vec<u8>,
    mask: Vec<u8>,
}

#[allow(clippy::too_many_arguments)]
fn render(
    s: &MeshSurface,
    m: &Matrix4<f64>,
    kk: &Intrinsics,
    w: u32,
    h: u32,
    params: &MeshParams,
    scratch: &mut MeshScratch,
    fill: u8,
) -> Out {
    let mut rgb = vec![fill; (3 * w * h) as usize];
    let mut mask = vec![fill; (w * h) as usize];
    let valid = render_mesh_view(s, m, kk, w, h, params, scratch, &mut rgb, &mut mask);
    Out { valid, rgb, mask }
}

fn xorshift(seed: u64) -> impl FnMut() -> u64 {
    let mut s = seed | 1;
    move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        s
    }
}

#[test]
fn a_plane_at_identity_covers_every_pixel_exactly_once() {
    for (w, h, skew) in [(24u32, 17u32, 0.0), (9, 31, 0.4), (2, 2, 0.0), (1, 5, 0.0)] {
        let mut kk = k(w, h);
        kk.skew = skew;
        let n = (w * h) as usize;
        let depth = vec![1.7f32; n];
        let rgb: Vec<u8> = (0..3 * n).map(|i| (i * 11 % 253) as u8).collect();
        let s = MeshSurface::from_depth(&depth, &rgb, w, h, &kk);
        let mut scratch = MeshScratch::default();
        let out = render(
            &s,
            &Matrix4::identity(),
            &kk,
            w,
            h,
            &MeshParams::default(),
            &mut scratch,
            7,
        );
        assert!(
            scratch.hits.iter().all(|&c| c == 1),
            "{w}x{h}: hits {:?}",
            scratch.hits
        );
        assert_eq!(out.valid as usize, n);
        assert_eq!(out.rgb, rgb);
    }
}

#[test]
fn a_moved_plane_covers_interior_pixels_exactly_once() {
    // Tilted plane, view rotated and translated: triangles no longer align with samples.
    let (w, h) = (40u32, 30u32);
    let kk = k(w, h);
    let depth: Vec<f32> = (0..w * h)
        .map(|i| 1.0 + 0.01 * (i / w) as f32 + 0.004 * (i % w) as f32)
        .collect();
    let rgb = vec![100u8; (3 * w * h) as usize];
    let s = MeshSurface::from_depth(&depth, &rgb, w, h, &kk);
    let m = translation([0.03, -0.02, -0.1]) * rot_y(0.05);
    let mut scratch = MeshScratch::default();
    let out = render(&s, &m, &kk, w, h, &MeshParams::default(), &mut scratch, 0);
    assert!(
        scratch.hits.iter().all(|&c| c <= 1),
        "a sample covered twice"
    );
    // Interior: pixels whose 3×3 neighbourhood is all covered must be covered (no cracks).
    let mut interior = 0;
    for r in 1..h - 1 {
        for c in 1..w - 1 {
            let i = (r * w + c) as usize;
            let ring = [i - 1, i + 1, i - w as usize, i + w as usize];
            if ring.iter().all(|&j| out.mask[j] == 1) {
                interior += 1;
                assert_eq!(scratch.hits[i], 1);
            }
        }
    }
    assert!(interior > 500);
}

proptest! {
    #[test]
    fn identity_reproduces_the_source(
        w in 1u32..30, h in 1u32..30, seed in any::<u64>(), skew in -0.5f64..0.5
    ) {
        let mut kk = k(w, h);
        kk.skew = skew;
        let n = (w * h) as usize;
        let mut next = xorshift(seed);
        // Random depths with holes: many discontinuities, cuts and boundary patches.
        let depth: Vec<f32> = (0..n).map(|_| {
            let r = next() % 12;
            if r == 0 { 0.0 } else if r < 6 { 1.0 + (r as f32) * 0.01 } else { 0.3 + (r as f32) * 0.37 }
        }).collect();
        let rgb: Vec<u8> = (0..3 * n).map(|_| (next() % 255) as u8 + 1).collect();
        let s = MeshSurface::from_depth(&depth, &rgb, w, h, &kk);
        let mut scratch = MeshScratch::default();
        let out = render(&s, &Matrix4::identity(), &kk, w, h, &MeshParams::default(), &mut scratch, 9);
        prop_assert_eq!(out.valid as usize, s.valid_vertices());
        for i in 0..n {
            if depth[i] > 0.0 {
                prop_assert_eq!(out.mask[i], 1, "pixel {}", i);
                prop_assert_eq!(&out.rgb[3 * i..3 * i + 3], &rgb[3 * i..3 * i + 3], "pixel {}", i);
                prop_assert_eq!(scratch.hits[i], 1);
            } else {
                prop_assert_eq!(out.mask[i], 0);
                prop_assert_eq!(&out.rgb[3 * i..3 * i + 3], &[0u8, 0, 0]);
            }
        }
    }

    #[test]
    fn output_is_a_pure_function_of_the_inputs(
        seed in any::<u64>(), tx in -0.2f64..0.2, ry in -0.2f64..0.2, scale in 0.3f64..2.2
    ) {
        let (w, h) = (23u32, 17u32);
        let kk = k(w, h);
        let n = (w * h) as usize;
        let mut next = xorshift(seed);
        let depth: Vec<f32> = (0..n).map(|_| match next() % 20 {
            0 => 0.0,
            1 => f32::NAN,
            r => 0.5 + (r as f32) * 0.05,
        }).collect();
        let rgb: Vec<u8> = (0..3 * n).map(|_| next() as u8).collect();
        let s = MeshSurface::from_depth(&depth, &rgb, w, h, &kk);
        let (ow, oh) = ((w as f64 * scale) as u32 + 1, (h as f64 * scale) as u32 + 1);
        let ko = kk.scaled(w, h, ow, oh);
        let m = translation([tx, 0.0, 0.05]) * rot_y(ry);
        let p = MeshParams::default();
        let fresh = render(&s, &m, &ko, ow, oh, &p, &mut MeshScratch::default(), 0);
        // A scratch used before for other sizes and poses, and outputs pre-filled with junk.
        let mut reused = MeshScratch::default();
        render(&s, &translation([0.1, 0.1, 0.0]), &kk, w, h, &p, &mut reused, 0);
        render(&s, &m, &ko, ow + 3, oh, &p, &mut reused, 0);
        let again = render(&s, &m, &ko, ow, oh, &p, &mut reused, 0xa5);
        prop_assert_eq!((fresh.valid, &fresh.rgb, &fresh.mask), (again.valid, &again.rgb, &again.mask));
        let count = fresh.mask.iter().filter(|&&x| x == 1).count() as u64;
        prop_assert_eq!(count, fresh.valid);
        for (i, &mk) in fresh.mask.iter().enumerate() {
            prop_assert!(mk <= 1);
            if mk == 0 {
                prop_assert_eq!(&fresh.rgb[3 * i..3 * i + 3], &[0u8, 0, 0]);
            }
        }
    }
}

proptest! {
    #[test]
    fn the_quad_fast_path_gives_the_general_path_bytes(
        seed in any::<u64>(), tx in -0.15f64..0.15, tz in -0.15f64..0.15, ry in -0.17f64..0.17,
        scale in 0.3f64..2.2, skew in -0.3f64..0.3,
    ) {
        let (w, h) = (37u32, 29u32);
        let mut kk = k(w, h);
        kk.skew = skew;
        let n = (w * h) as usize;
        let mut next = xorshift(seed);
        // Smooth surface with a few steps and holes.
        let depth: Vec<f32> = (0..n).map(|i| {
            let (c, r) = ((i % w as usize) as f32, (i / w as usize) as f32);
            if next().is_multiple_of(40) { return 0.0; }
            let step = if (c as u32 / 9 + r as u32 / 7).is_multiple_of(3) { -0.2 } else { 0.0 };
            1.0 + 0.01 * r + 0.005 * c + step
        }).collect();
        let rgb: Vec<u8> = (0..3 * n).map(|_| next() as u8).collect();
        let s = MeshSurface::from_depth(&depth, &rgb, w, h, &kk);
        let (ow, oh) = ((w as f64 * scale) as u32 + 1, (h as f64 * scale) as u32 + 1);
        let ko = kk.scaled(w, h, ow, oh);
        let m = translation([tx, 0.02, tz]) * rot_y(ry);
        let p = MeshParams::default();
        let mut fast_scratch = MeshScratch::default();
        let fast = render(&s, &m, &ko, ow, oh, &p, &mut fast_scratch, 0);
        let mut general = MeshScratch { general_only: true, ..MeshScratch::default() };
        let slow = render(&s, &m, &ko, ow, oh, &p, &mut general, 0);
        prop_assert_eq!(fast.valid, slow.valid);
        prop_assert!(fast.rgb == slow.rgb && fast.mask == slow.mask);
        // The z-buffers too: every sample's depth bits, not only what the output shows.
        prop_assert!(fast_scratch.last_keys == general.last_keys);
    }
}

proptest! {
    #[test]
    fn every_instruction_set_level_gives_the_same_bytes(
        seed in any::<u64>(), tx in -0.15f64..0.15, tz in -0.5f64..0.15, ry in -0.4f64..0.4,
        scale in 0.3f64..2.5, skew in -0.3f64..0.3, w in 2u32..60,
    ) {
        // Rows of every length around the 8-quad chunks, holes, steps, NaN, pixels behind
        // the near plane (tz < −z) and quads larger than 2×2 samples (scale > 1).
        let h = 23u32;
        let mut kk = k(w, h);
        kk.skew = skew;
        let n = (w * h) as usize;
        let mut next = xorshift(seed);
        let depth: Vec<f32> = (0..n).map(|i| {
            let (c, r) = ((i % w as usize) as f32, (i / w as usize) as f32);
            match next() % 60 {
                0 => return 0.0,
                1 => return f32::NAN,
                2 => return 0.2,
                _ => {}
            }
            let step = if (c as u32 / 9 + r as u32 / 7).is_multiple_of(3) { -0.2 } else { 0.0 };
            0.6 + 0.01 * r + 0.005 * c + step + (next() % 8) as f32 * 0.001
        }).collect();
        let rgb: Vec<u8> = (0..3 * n).map(|_| next() as u8).collect();
        let s = MeshSurface::from_depth(&depth, &rgb, w, h, &kk);
        let (ow, oh) = ((w as f64 * scale) as u32 + 1, (h as f64 * scale) as u32 + 1);
        let ko = kk.scaled(w, h, ow, oh);
        let m = translation([tx, 0.02, tz]) * rot_y(ry);
        let p = MeshParams::default();
        let mut base = MeshScratch { level: simd::Level::Baseline, ..MeshScratch::default() };
        let reference = render(&s, &m, &ko, ow, oh, &p, &mut base, 0);
        for level in simd::available() {
            let mut scratch = MeshScratch { level, ..MeshScratch::default() };
            let got = render(&s, &m, &ko, ow, oh, &p, &mut scratch, 7);
            prop_assert_eq!(got.valid, reference.valid, "level {:?}", level);
            prop_assert!(got.rgb == reference.rgb && got.mask == reference.mask, "level {:?}", level);
            prop_assert!(scratch.last_keys == base.last_keys, "level {:?}: z-buffer", level);
        }
    }
}

/// A far plane (blue, `z_far`) with a foreground square (red, `z_near`) in
/// `[c0, c1) × [r0, r1)`.
fn square_scene(w: u32, h: u32, z_near: f32, z_far: f32) -> (Vec<f32>, Vec<u8>) {
    let (c0, c1, r0, r1) = (w / 3, 2 * w / 3, h / 3, 2 * h / 3);
    let mut depth = vec![z_far; (w * h) as usize];
    let mut rgb = vec![0u8; (3 * w * h) as usize];
    for r in 0..h {
        for c in 0..w {
            let i = (r * w + c) as usize;
            let fg = (c0..c1).contains(&c) && (r0..r1).contains(&r);
            if fg {
                depth[i] = z_near;
            }
            rgb[3 * i..3 * i + 3].copy_from_slice(if fg { &[255, 0, 0] } else { &[0, 0, 255] });
        }
    }
    (depth, rgb)
}

#[test]
fn nearest_surface_wins_and_discontinuities_are_cut() {
    let (w, h) = (48u32, 36u32);
    let kk = k(w, h);
    let (depth, rgb) = square_scene(w, h, 1.0, 3.0);
    let s = MeshSurface::from_depth(&depth, &rgb, w, h, &kk);
    for m in [
        translation([0.15, 0.0, 0.0]),
        translation([-0.1, 0.08, 0.0]),
        translation([0.0, 0.0, -0.3]),
        translation([0.05, 0.0, 0.2]) * rot_y(0.08),
    ] {
        for (ow, oh) in [(w, h), (2 * w, 2 * h), (w / 3, h / 3)] {
            let ko = kk.scaled(w, h, ow, oh);
            let mut scratch = MeshScratch::default();
            let out = render(&s, &m, &ko, ow, oh, &MeshParams::default(), &mut scratch, 0);
            let (sx, sy) = supersampling(w, h, ow, oh);
            for (i, px) in out.rgb.chunks_exact(3).enumerate() {
                if out.mask[i] == 0 {
                    continue;
                }
                if (sx, sy) == (1, 1) {
                    // No triangle spans the two depths, so no colour is interpolated between them.
                    assert!(
                        px == [255, 0, 0] || px == [0, 0, 255],
                        "pixel {i}: {px:?} (view {m})"
                    );
                }
            }
            // Where the square's centre projects, red (it is in front).
            let centre = kk.unproject(f64::from(w) / 2.0, f64::from(h) / 2.0, 1.0);
            let p = m * nalgebra::Vector4::new(centre[0], centre[1], centre[2], 1.0);
            let (u, v) = ko.project([p[0], p[1], p[2]]);
            let i = (v.round() as u32 * ow + u.round() as u32) as usize;
            assert_eq!(out.mask[i], 1);
            assert_eq!(&out.rgb[3 * i..3 * i + 3], &[255, 0, 0]);
        }
    }
}

#[test]
fn every_sample_depth_is_one_of_the_two_surfaces() {
    // The z-buffer itself: each covered sample's depth is within the near square's or the far
    // plane's range, none in between.
    let (w, h) = (48u32, 36u32);
    let kk = k(w, h);
    let (depth, rgb) = square_scene(w, h, 1.0, 3.0);
    let s = MeshSurface::from_depth(&depth, &rgb, w, h, &kk);
    let m = translation([0.2, -0.1, 0.1]);
    let view = View::new(&m, &kk, w, h);
    let mut scratch = MeshScratch {
        keys: vec![EMPTY; (w * h) as usize + simd::SPARE_KEYS],
        hits: vec![0; (w * h) as usize],
        ..MeshScratch::default()
    };
    let mut verts = VertexRows::new(
        simd::Level::Baseline,
        &s,
        &view,
        [&mut scratch.vx, &mut scratch.vy],
        &mut scratch.viz,
    );
    let mut target = Target {
        keys: &mut scratch.keys,
        hits: &mut scratch.hits,
        general_only: false,
    };
    let threshold = MeshParams::default().relative_threshold(s.focal_px());
    topology::draw(&s, &mut verts, &view, threshold, &mut target);
    let mut counts = [0; 2];
    for &key in &scratch.keys[..(w * h) as usize] {
        if key == EMPTY {
            continue;
        }
        let z = 1.0 / f32::from_bits(u32::MAX - (key >> 32) as u32);
        // View depth of the square: 1.1, of the plane: 3.1 (translation z = 0.1).
        if (z - 1.1).abs() < 1e-3 {
            counts[0] += 1;
        } else if (z - 3.1).abs() < 1e-3 {
            counts[1] += 1;
        } else {
            panic!("interpolated depth {z}");
        }
    }
    assert!(counts[0] > 100 && counts[1] > 500, "{counts:?}");
}

#[test]
fn magnification_leaves_no_interior_cracks_where_the_splat_does() {
    let (w, h) = (40u32, 30u32);
    let kk = k(w, h);
    let n = (w * h) as usize;
    let depth: Vec<f32> = (0..n)
        .map(|i| 1.2 + 0.01 * (i / w as usize) as f32)
        .collect();
    let rgb: Vec<u8> = (0..3 * n).map(|i| (i % 200) as u8 + 20).collect();
    let s = MeshSurface::from_depth(&depth, &rgb, w, h, &kk);
    let (ow, oh) = (2 * w, 2 * h);
    let ko = kk.scaled(w, h, ow, oh);
    // Moved 30 cm closer (and a little sideways): the surface is magnified ~3×.
    let m = translation([0.02, 0.0, -0.3]);
    let out = render(
        &s,
        &m,
        &ko,
        ow,
        oh,
        &MeshParams::default(),
        &mut MeshScratch::default(),
        0,
    );
    let cloud = PointCloud::from_depth(&depth, &rgb, w, h, &kk);
    let mut srgb = vec![0u8; (3 * ow * oh) as usize];
    let mut smask = vec![0u8; (ow * oh) as usize];
    splat_view(
        &cloud,
        &m,
        &ko,
        ow,
        oh,
        &mut SplatScratch::default(),
        &mut srgb,
        &mut smask,
    );
    // Pixels whose ray hits the plane well inside the source image's footprint.
    let (mut interior, mut splat_holes) = (0, 0);
    let inv = crate::transform::rigid_inverse(&m);
    for r in 0..oh {
        for c in 0..ow {
            // Intersect the pixel's ray (view frame) with the source plane: find its depth by
            // fixed-point iteration on the plane's z(row) relation in the source frame.
            let dir = ko.unproject(f64::from(c), f64::from(r), 1.0);
            let mut t = 1.0;
            let mut src = [0.0; 3];
            for _ in 0..50 {
                let p = inv * nalgebra::Vector4::new(dir[0] * t, dir[1] * t, t, 1.0);
                let (_, row) = kk.project([p[0], p[1], p[2]]);
                let z_plane = 1.2 + 0.01 * row;
                // Move t so that the point's source depth matches the plane's.
                t *= z_plane / p[2];
                src = [p[0], p[1], p[2]];
            }
            let (u, v) = kk.project(src);
            if u > 1.0 && v > 1.0 && u < f64::from(w) - 2.0 && v < f64::from(h) - 2.0 {
                interior += 1;
                let i = (r * ow + c) as usize;
                assert_eq!(out.mask[i], 1, "crack at ({c}, {r})");
                splat_holes += usize::from(smask[i] == 0);
            }
        }
    }
    assert!(interior > 2000, "{interior}");
    // The splat cracks here (the reason for the mesh).
    assert!(splat_holes > interior / 4, "{splat_holes} of {interior}");
}

#[test]
fn downsampled_colour_is_the_box_average() {
    // A 1-pixel checker rendered at a quarter of its size is uniform grey, not a point sample
    // of the checker.
    let (w, h) = (64u32, 48u32);
    let kk = k(w, h);
    let n = (w * h) as usize;
    let depth = vec![2.0f32; n];
    let rgb: Vec<u8> = (0..n)
        .flat_map(|i| {
            let v = if (i % w as usize + i / w as usize).is_multiple_of(2) {
                250
            } else {
                10
            };
            [v, v, v]
        })
        .collect();
    let s = MeshSurface::from_depth(&depth, &rgb, w, h, &kk);
    let (ow, oh) = (w / 4, h / 4);
    assert_eq!(supersampling(w, h, ow, oh), (4, 4));
    let ko = kk.scaled(w, h, ow, oh);
    let out = render(
        &s,
        &translation([0.003, 0.001, 0.0]),
        &ko,
        ow,
        oh,
        &MeshParams::default(),
        &mut MeshScratch::default(),
        0,
    );
    for r in 1..oh - 1 {
        for c in 1..ow - 1 {
            let i = (r * ow + c) as usize;
            assert_eq!(out.mask[i], 1);
            let g = i32::from(out.rgb[3 * i]);
            assert!((g - 130).abs() <= 25, "({c}, {r}) = {g}");
        }
    }
}

#[test]
fn degenerate_depth_never_panics() {
    let cases: Vec<(u32, u32, Vec<f32>)> = vec![
        (0, 0, vec![]),
        (0, 5, vec![]),
        (1, 1, vec![1.0]),
        (1, 1, vec![f32::NAN]),
        (8, 6, vec![0.0; 48]),
        (8, 6, vec![f32::NAN; 48]),
        (8, 6, vec![f32::INFINITY; 48]),
        (8, 6, vec![-1.0; 48]),
        (8, 6, vec![1e30; 48]),
        (8, 6, vec![f32::MAX; 48]),
        (8, 6, vec![f32::MIN_POSITIVE; 48]),
        (8, 6, vec![1e-40; 48]),
        (
            8,
            6,
            (0..48).map(|i| if i == 20 { 1.0 } else { 0.0 }).collect(),
        ),
        (
            8,
            6,
            (0..48)
                .map(|i| match i % 5 {
                    0 => f32::NAN,
                    1 => f32::INFINITY,
                    2 => 1e30,
                    3 => 1e-30,
                    _ => 1.0,
                })
                .collect(),
        ),
        (
            8,
            6,
            (0..48)
                .map(|i| if i < 30 { f32::NAN } else { 1.5 })
                .collect(),
        ),
        (
            8,
            6,
            (0..48)
                .map(|i| if i % 2 == 0 { 1e30 } else { 0.5 })
                .collect(),
        ),
    ];
    let poses = [
        Matrix4::identity(),
        translation([0.0, 0.0, -1.0]),
        translation([0.0, 0.0, -0.999]),
        translation([1e6, 0.0, 0.0]),
        translation([0.0, 0.0, 1e30]),
        rot_y(std::f64::consts::PI),
        rot_y(1.5),
        translation([f64::NAN, 0.0, 0.0]),
    ];
    let p = MeshParams::default();
    let odd = [
        MeshParams {
            depth_rtol: f32::NAN,
            footprint_k: f32::NAN,
        },
        MeshParams {
            depth_rtol: f32::INFINITY,
            footprint_k: 0.0,
        },
        MeshParams {
            depth_rtol: -1.0,
            footprint_k: -1.0,
        },
    ];
    let mut scratch = MeshScratch::default();
    for (w, h, depth) in &cases {
        let kk = k((*w).max(1), (*h).max(1));
        let rgb = vec![200u8; depth.len() * 3];
        let s = MeshSurface::from_depth(depth, &rgb, *w, *h, &kk);
        for m in &poses {
            for (ow, oh) in [(8u32, 6u32), (1, 1), (0, 0), (16, 12), (2, 2)] {
                let ko = kk.scaled((*w).max(1), (*h).max(1), ow.max(1), oh.max(1));
                for params in std::iter::once(&p).chain(&odd) {
                    let out = render(&s, m, &ko, ow, oh, params, &mut scratch, 3);
                    let count = out.mask.iter().filter(|&&x| x == 1).count() as u64;
                    assert_eq!(count, out.valid);
                    assert!(out.mask.iter().all(|&x| x <= 1));
                }
            }
        }
        if s.valid_vertices() == 0 {
            let out = render(&s, &Matrix4::identity(), &kk, 8, 6, &p, &mut scratch, 3);
            assert_eq!(out.valid, 0);
            assert!(out.rgb.iter().all(|&x| x == 0));
        }
    }
}

#[test]
fn a_single_valid_pixel_draws_its_footprint() {
    let (w, h) = (9u32, 7u32);
    let kk = k(w, h);
    let mut depth = vec![0.0f32; 63];
    depth[3 * 9 + 4] = 2.0;
    let rgb = vec![77u8; 63 * 3];
    let s = MeshSurface::from_depth(&depth, &rgb, w, h, &kk);
    let p = MeshParams::default();
    let out = render(
        &s,
        &Matrix4::identity(),
        &kk,
        w,
        h,
        &p,
        &mut MeshScratch::default(),
        0,
    );
    assert_eq!(out.valid, 1);
    assert_eq!(out.mask[3 * 9 + 4], 1);
    // Twice the size: the footprint is 2×2 output pixels.
    let ko = kk.scaled(w, h, 2 * w, 2 * h);
    let out = render(
        &s,
        &Matrix4::identity(),
        &ko,
        2 * w,
        2 * h,
        &p,
        &mut MeshScratch::default(),
        0,
    );
    assert_eq!(out.valid, 4);
}

#[test]
fn params_serialize_and_validate() {
    let p = MeshParams::default();
    let json = serde_json::to_string(&p).unwrap();
    assert_eq!(json, r#"{"depth_rtol":0.04,"footprint_k":5.0}"#);
    assert_eq!(serde_json::from_str::<MeshParams>(&json).unwrap(), p);
    assert!(p.validate().is_ok());
    assert!(
        MeshParams {
            depth_rtol: -0.1,
            footprint_k: 5.0
        }
        .validate()
        .is_err()
    );
    assert_eq!(supersampling(640, 480, 128, 96), (4, 4));
    assert_eq!(supersampling(320, 240, 128, 96), (3, 3));
    assert_eq!(supersampling(320, 240, 224, 168), (2, 2));
    assert_eq!(supersampling(320, 240, 640, 480), (1, 1));
    assert_eq!(supersampling(640, 480, 100, 480), (4, 1));
}

#[test]
fn a_scratch_reused_across_surfaces_and_params_gives_fresh_bytes() {
    // The boundary patches are cached per surface and threshold: a refilled surface, another
    // surface and other parameters must each get their own.
    let (w, h) = (31u32, 19u32);
    let kk = k(w, h);
    let (d1, rgb1) = square_scene(w, h, 0.6, 1.5);
    let (d2, rgb2) = square_scene(w, h, 0.9, 1.1);
    let m = translation([0.03, -0.02, 0.01]) * rot_y(0.05);
    let tight = MeshParams {
        depth_rtol: 0.001,
        footprint_k: 0.0,
    };
    let mut reused = MeshScratch::default();
    let mut surface = MeshSurface::from_depth(&d1, &rgb1, w, h, &kk);
    let other = MeshSurface::from_depth(&d2, &rgb2, w, h, &kk);
    for (s, p) in [
        (&other, MeshParams::default()),
        (&other, tight),
        (&surface, MeshParams::default()),
    ] {
        let fresh = render(s, &m, &kk, w, h, &p, &mut MeshScratch::default(), 0);
        let again = render(s, &m, &kk, w, h, &p, &mut reused, 0);
        assert!(fresh.rgb == again.rgb && fresh.mask == again.mask);
    }
    surface.fill_from_depth(&d2, &rgb2, w, h, &kk);
    let fresh = render(
        &other,
        &m,
        &kk,
        w,
        h,
        &tight,
        &mut MeshScratch::default(),
        0,
    );
    let again = render(&surface, &m, &kk, w, h, &tight, &mut reused, 0);
    assert!(fresh.rgb == again.rgb && fresh.mask == again.mask);
}

#[test]
fn a_quad_far_larger_than_its_clipped_box_takes_the_general_path() {
    // A row of full quads seen from 1.1 mm: each projects about 900 pixels wide. The view is
    // placed so that quad 5 (in the first 8-quad chunk) ends just right of and below sample
    // (0, 0): its box clipped to the image is that one sample, but its vertices are some 900
    // pixels away (edge functions relative to the box overflow i32), so every level must draw
    // it as the general path does.
    let src_k = Intrinsics {
        fx: 100.0,
        fy: 100.0,
        cx: 5.5,
        cy: 0.5,
        skew: 0.0,
    };
    let rgb: Vec<u8> = (0..72).map(|i| (i * 37 % 251) as u8).collect();
    let s = MeshSurface::from_depth(&[1.0; 24], &rgb, 12, 2, &src_k);
    let out_k = Intrinsics {
        cx: 0.3 - 454.5,
        cy: 0.2 - 454.5,
        ..src_k
    };
    let m = translation([0.0, 0.0, -0.9989]);
    let p = MeshParams::default();
    let mut general = MeshScratch {
        general_only: true,
        ..MeshScratch::default()
    };
    let reference = render(&s, &m, &out_k, 12, 2, &p, &mut general, 7);
    assert_eq!(reference.mask[0], 1);
    for level in simd::available() {
        let mut scratch = MeshScratch {
            level,
            ..MeshScratch::default()
        };
        let out = render(&s, &m, &out_k, 12, 2, &p, &mut scratch, 7);
        assert_eq!(out.mask, reference.mask, "level {level:?}");
        assert_eq!(out.rgb, reference.rgb, "level {level:?}");
    }
}

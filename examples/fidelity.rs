//! Fidelity benchmark of the point splat (`viewbank::splat`) against the mesh renderer
//! (`viewbank::mesh`) on an analytic scene, for scripts/bench/fidelity.sh (docs/FIDELITY.md).
//!
//! Scene: a textured table (a plane, finite) on a floor, with four boxes on it; the texture is a
//! function of the 3D surface point (a 3D checker times a smooth colour gradient). For each of
//! 8 frames (a camera looking down at the table from around it) the source RGB-D is ray-cast
//! at 320×240 (colour area-averaged over 4×4 rays per pixel, as a camera integrates; depth z at
//! the pixel centre). 6 views per frame are drawn with the crate's sampler
//! (`PerturbationBounds::default()`, `frame_rng(0, "frame{i}")`) and rendered by both
//! renderers at 0.4×, 0.7×, 1×, 1.25× and 2× of the source size (K scaled with
//! `Intrinsics::scaled`). The ground truth is ray-cast at each view's pose at the output size,
//! area-averaged over 4×4 rays per pixel at every size.
//!
//! Metrics per scale and renderer, summed over the 48 views:
//! - *visible*: GT pixels at least half of whose 16 rays hit a surface point that the source
//!   camera sees (re-projected into the source camera, it lands in the image and its depth is
//!   within 2 % of the source depth at that pixel);
//! - *empty* (crack fraction): visible pixels left empty / visible pixels;
//! - *interior cracks*: visible pixels whose 8 neighbours are visible too, left empty / such
//!   pixels;
//! - *unseen drawn*: drawn pixels that are not visible / all pixels;
//! - *PSNR*: colour PSNR (dB) over drawn ∩ visible pixels, all channels.
//!
//! usage: fidelity [--out DIR] [--rtol T] [--k K] [--frames N] [--sweep] [--no-figures]
//!
//! Prints a Markdown table, writes DIR/fidelity.json and one figure per scale
//! (DIR/scale_<s>.png: source | points | mesh | ground truth | |mesh − GT|×4).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use nalgebra::{Matrix3, Matrix4, Vector3, Vector4};
use rayon::prelude::*;
use std::path::PathBuf;
use viewbank::camera::Intrinsics;
use viewbank::mesh::{MeshParams, MeshScratch, MeshSurface, render_mesh_view, supersampling};
use viewbank::perturb::{PerturbationBounds, frame_rng};
use viewbank::splat::{PointCloud, SplatScratch, splat_view};
use viewbank::transform::rigid;

const SRC_W: u32 = 320;
const SRC_H: u32 = 240;
const FRAMES: usize = 8;
const VIEWS: usize = 6;
const SCALES: [(f64, u32, u32); 5] = [
    (0.4, 128, 96),
    (0.7, 224, 168),
    (1.0, 320, 240),
    (1.25, 400, 300),
    (2.0, 640, 480),
];
/// Rays per pixel per axis for area-averaged colour.
const AA: u32 = 4;
/// Relative depth tolerance of the visibility test.
const VIS_RTOL: f64 = 0.02;

// ---------------------------------------------------------------------------------------------
// Scene

struct Aabb {
    lo: Vector3<f64>,
    hi: Vector3<f64>,
    tint: [f64; 3],
}

struct Scene {
    boxes: Vec<Aabb>,
}

const TABLE_HALF: (f64, f64) = (0.6, 0.4);
const FLOOR_Z: f64 = -0.75;
const CHECKER_M: f64 = 0.012;

impl Scene {
    fn new() -> Self {
        let b = |cx: f64, cy: f64, sx: f64, sy: f64, h: f64, tint: [f64; 3]| Aabb {
            lo: Vector3::new(cx - sx / 2.0, cy - sy / 2.0, 0.0),
            hi: Vector3::new(cx + sx / 2.0, cy + sy / 2.0, h),
            tint,
        };
        Scene {
            boxes: vec![
                b(0.05, 0.02, 0.12, 0.08, 0.10, [0.9, 0.3, 0.25]),
                b(-0.15, 0.10, 0.08, 0.08, 0.18, [0.25, 0.5, 0.9]),
                b(0.17, -0.12, 0.15, 0.06, 0.05, [0.3, 0.85, 0.35]),
                b(-0.10, -0.15, 0.05, 0.05, 0.08, [0.9, 0.85, 0.2]),
            ],
        }
    }

    /// Nearest hit of the ray `o + t·d` (t > 0): (t, point, colour 0–255).
    fn cast(&self, o: &Vector3<f64>, d: &Vector3<f64>) -> Option<(f64, Vector3<f64>, [f64; 3])> {
        let mut best: Option<(f64, [f64; 3])> = None;
        let mut consider = |t: f64, tint: [f64; 3]| {
            if t > 1e-9 && best.is_none_or(|(bt, _)| t < bt) {
                best = Some((t, tint));
            }
        };
        // Table top (z = 0) and floor.
        if d.z.abs() > 1e-12 {
            let t = -o.z / d.z;
            let p = o + d * t;
            if p.x.abs() <= TABLE_HALF.0 && p.y.abs() <= TABLE_HALF.1 {
                consider(t, [0.85, 0.68, 0.5]);
            }
            consider((FLOOR_Z - o.z) / d.z, [0.45, 0.5, 0.55]);
        }
        for b in &self.boxes {
            let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
            for a in 0..3 {
                let inv = 1.0 / d[a];
                let (ta, tb) = ((b.lo[a] - o[a]) * inv, (b.hi[a] - o[a]) * inv);
                t0 = t0.max(ta.min(tb));
                t1 = t1.min(ta.max(tb));
            }
            if t0 <= t1 && t1 > 0.0 {
                consider(if t0 > 0.0 { t0 } else { t1 }, b.tint);
            }
        }
        best.map(|(t, tint)| {
            let p = o + d * t;
            (t, p, texture(&p, tint))
        })
    }
}

/// Colour (0–255 per channel) of the surface point `p` of a surface with this tint.
fn texture(p: &Vector3<f64>, tint: [f64; 3]) -> [f64; 3] {
    // Nudge against the cell boundaries of box faces (which lie on multiples of nothing in
    // particular, but keep it robust).
    let cell = |x: f64| (x / CHECKER_M + 1e-7).floor() as i64;
    let odd = (cell(p.x) + cell(p.y) + cell(p.z)).rem_euclid(2) == 1;
    let shade = if odd { 0.55 } else { 1.0 };
    let g = [
        0.75 + 0.25 * (7.0 * p.x + 3.0 * p.y).sin(),
        0.75 + 0.25 * (5.0 * p.y - 4.0 * p.z).cos(),
        0.75 + 0.25 * (6.0 * p.z + 4.0 * p.x).sin(),
    ];
    std::array::from_fn(|c| 255.0 * tint[c] * g[c] * shade)
}

// ---------------------------------------------------------------------------------------------
// Cameras and ray casting

/// A camera: `world_from_cam` and intrinsics.
struct Camera {
    world_from_cam: Matrix4<f64>,
    k: Intrinsics,
}

fn look_at(eye: Vector3<f64>, target: Vector3<f64>) -> Matrix4<f64> {
    let f = (target - eye).normalize();
    let right = f.cross(&Vector3::z()).normalize();
    let down = f.cross(&right);
    let r = Matrix3::from_columns(&[right, down, f]);
    rigid(&r, &eye)
}

fn source_k() -> Intrinsics {
    Intrinsics {
        fx: 300.0,
        fy: 300.0,
        cx: 159.5,
        cy: 119.5,
        skew: 0.0,
    }
}

fn source_camera(frame: usize) -> Camera {
    let a = frame as f64 / FRAMES as f64 * std::f64::consts::TAU + 0.3;
    let radius = 0.42 + 0.05 * (frame % 3) as f64;
    let height = 0.5 + 0.04 * (frame % 2) as f64;
    let eye = Vector3::new(radius * a.cos(), radius * a.sin(), height);
    let target = Vector3::new(0.02 * (frame as f64).sin(), 0.0, 0.03);
    Camera {
        world_from_cam: look_at(eye, target),
        k: source_k(),
    }
}

/// The hit points (None = missed) of one pixel's rays.
type Rays = Vec<Option<Vector3<f64>>>;

/// A ray-cast image.
struct Cast {
    width: u32,
    height: u32,
    /// Area-averaged colour.
    rgb: Vec<u8>,
    /// z (camera frame) of the centre ray's hit, 0 where it missed.
    depth: Vec<f32>,
    /// Per pixel, the world points of its AA×AA rays (None = missed).
    points: Vec<Rays>,
}

/// Ray-casts `cam` at `width × height`: colour area-averaged over `AA × AA` rays per pixel;
/// `keep_points` keeps the rays' hit points (for the visibility test).
fn cast(scene: &Scene, cam: &Camera, width: u32, height: u32, keep_points: bool) -> Cast {
    let r = cam.world_from_cam.fixed_view::<3, 3>(0, 0).into_owned();
    let o = cam.world_from_cam.fixed_view::<3, 1>(0, 3).into_owned();
    let k = cam.k;
    let ray = |u: f64, v: f64| {
        let p = k.unproject(u, v, 1.0);
        r * Vector3::new(p[0], p[1], p[2])
    };
    let rows: Vec<(Vec<u8>, Vec<f32>, Vec<Rays>)> = (0..height)
        .into_par_iter()
        .map(|row| {
            let mut rgb = Vec::with_capacity(3 * width as usize);
            let mut depth = Vec::with_capacity(width as usize);
            let mut points = Vec::new();
            for col in 0..width {
                let (u, v) = (f64::from(col), f64::from(row));
                depth.push(scene.cast(&o, &ray(u, v)).map_or(0.0, |(t, _, _)| t as f32));
                let mut sum = [0.0; 3];
                let mut pts = Vec::new();
                for j in 0..AA {
                    for i in 0..AA {
                        let du = (f64::from(i) + 0.5) / f64::from(AA) - 0.5;
                        let dv = (f64::from(j) + 0.5) / f64::from(AA) - 0.5;
                        let hit = scene.cast(&o, &ray(u + du, v + dv));
                        if let Some((_, _, c)) = hit {
                            for ch in 0..3 {
                                sum[ch] += c[ch];
                            }
                        }
                        if keep_points {
                            pts.push(hit.map(|(_, p, _)| p));
                        }
                    }
                }
                let n = f64::from(AA * AA);
                rgb.extend(sum.map(|s| (s / n).round().clamp(0.0, 255.0) as u8));
                points.push(pts);
            }
            (rgb, depth, points)
        })
        .collect();
    let mut out = Cast {
        width,
        height,
        rgb: Vec::new(),
        depth: Vec::new(),
        points: Vec::new(),
    };
    for (rgb, depth, points) in rows {
        out.rgb.extend(rgb);
        out.depth.extend(depth);
        out.points.extend(points);
    }
    out
}

/// Visibility of each GT pixel: at least half its rays hit points the source camera sees.
fn visible_mask(gt: &Cast, src: &Cast, src_cam: &Camera) -> Vec<bool> {
    let cam_from_world = viewbank::transform::rigid_inverse(&src_cam.world_from_cam);
    let k = src_cam.k;
    let seen = |p: &Vector3<f64>| {
        let q = cam_from_world * Vector4::new(p.x, p.y, p.z, 1.0);
        if q.z <= 1e-6 {
            return false;
        }
        let (u, v) = k.project([q.x, q.y, q.z]);
        let (c, r) = ((u + 0.5).floor(), (v + 0.5).floor());
        if c < 0.0 || r < 0.0 || c >= f64::from(src.width) || r >= f64::from(src.height) {
            return false;
        }
        let d = f64::from(src.depth[r as usize * src.width as usize + c as usize]);
        d > 0.0 && (d - q.z).abs() <= VIS_RTOL * q.z
    };
    gt.points
        .par_iter()
        .map(|pts| {
            let n = pts.iter().filter(|p| p.as_ref().is_some_and(seen)).count();
            2 * n >= pts.len()
        })
        .collect()
}

// ---------------------------------------------------------------------------------------------
// Metrics

#[derive(Clone, Copy, Default, Debug)]
struct Counts {
    pixels: u64,
    visible: u64,
    visible_empty: u64,
    interior: u64,
    interior_empty: u64,
    drawn_unseen: u64,
    compared: u64,
    sq_err: f64,
}

impl Counts {
    fn add(&mut self, o: &Counts) {
        self.pixels += o.pixels;
        self.visible += o.visible;
        self.visible_empty += o.visible_empty;
        self.interior += o.interior;
        self.interior_empty += o.interior_empty;
        self.drawn_unseen += o.drawn_unseen;
        self.compared += o.compared;
        self.sq_err += o.sq_err;
    }

    fn empty_frac(&self) -> f64 {
        self.visible_empty as f64 / self.visible.max(1) as f64
    }
    fn interior_frac(&self) -> f64 {
        self.interior_empty as f64 / self.interior.max(1) as f64
    }
    fn unseen_frac(&self) -> f64 {
        self.drawn_unseen as f64 / self.pixels.max(1) as f64
    }
    fn psnr(&self) -> f64 {
        let mse = self.sq_err / (3 * self.compared.max(1)) as f64;
        10.0 * (255.0f64 * 255.0 / mse.max(1e-12)).log10()
    }

    fn json(&self) -> serde_json::Value {
        serde_json::json!({
            "empty_frac": self.empty_frac(),
            "interior_crack_frac": self.interior_frac(),
            "drawn_unseen_frac": self.unseen_frac(),
            "psnr_db": self.psnr(),
            "counts": {
                "pixels": self.pixels, "visible": self.visible, "visible_empty": self.visible_empty,
                "interior": self.interior, "interior_empty": self.interior_empty,
                "drawn_unseen": self.drawn_unseen, "compared": self.compared,
            },
        })
    }
}

fn measure(rgb: &[u8], mask: &[u8], gt: &Cast, visible: &[bool]) -> Counts {
    let (w, h) = (gt.width as usize, gt.height as usize);
    let mut c = Counts {
        pixels: (w * h) as u64,
        ..Counts::default()
    };
    for row in 0..h {
        for col in 0..w {
            let i = row * w + col;
            let drawn = mask[i] == 1;
            if !visible[i] {
                c.drawn_unseen += u64::from(drawn);
                continue;
            }
            c.visible += 1;
            c.visible_empty += u64::from(!drawn);
            let inner = row > 0 && col > 0 && row + 1 < h && col + 1 < w && {
                let mut all = true;
                for dr in -1i64..=1 {
                    for dc in -1i64..=1 {
                        let j = (row as i64 + dr) as usize * w + (col as i64 + dc) as usize;
                        all &= visible[j];
                    }
                }
                all
            };
            if inner {
                c.interior += 1;
                c.interior_empty += u64::from(!drawn);
            }
            if drawn {
                c.compared += 1;
                for ch in 0..3 {
                    let d = f64::from(rgb[3 * i + ch]) - f64::from(gt.rgb[3 * i + ch]);
                    c.sq_err += d * d;
                }
            }
        }
    }
    c
}

// ---------------------------------------------------------------------------------------------
// Figures

type Img = image::RgbImage;

fn to_img(w: u32, h: u32, rgb: &[u8]) -> Img {
    Img::from_raw(w, h, rgb.to_vec()).expect("image size")
}

/// The error panel: |mesh − GT| × 4 (grey), visible-but-empty pixels red, drawn-but-unseen
/// pixels blue.
fn error_panel(rgb: &[u8], mask: &[u8], gt: &Cast, visible: &[bool]) -> Img {
    let mut out = Vec::with_capacity(rgb.len());
    for (i, &vis) in visible.iter().enumerate() {
        let drawn = mask[i] == 1;
        let px = match (vis, drawn) {
            (true, false) => [255, 0, 0],
            (false, true) => [0, 90, 255],
            (false, false) => [0, 0, 0],
            (true, true) => {
                let e = (0..3)
                    .map(|c| (i32::from(rgb[3 * i + c]) - i32::from(gt.rgb[3 * i + c])).abs())
                    .max()
                    .unwrap_or(0);
                let g = (4 * e).min(255) as u8;
                [g, g, g]
            }
        };
        out.extend(px);
    }
    to_img(gt.width, gt.height, &out)
}

/// One row: source | points | mesh | GT | error, each cropped to at most 200×150 around the
/// image centre (so magnified views show pixels, not a thumbnail).
fn figure(panels: &[Img], path: &std::path::Path) {
    let (cw, ch) = (panels[0].width().min(200), panels[0].height().min(150));
    let gap = 4;
    let mut fig = Img::from_pixel(
        panels.len() as u32 * (cw + gap) - gap,
        ch,
        image::Rgb([255, 255, 255]),
    );
    for (i, p) in panels.iter().enumerate() {
        let (x0, y0) = ((p.width() - cw) / 2, (p.height() - ch) / 2);
        let crop = image::imageops::crop_imm(p, x0, y0, cw, ch).to_image();
        image::imageops::replace(&mut fig, &crop, i64::from(i as u32 * (cw + gap)), 0);
    }
    fig.save(path).expect("write figure");
}

// ---------------------------------------------------------------------------------------------

struct Args {
    out: PathBuf,
    params: MeshParams,
    frames: usize,
    sweep: bool,
    figures: bool,
}

fn args() -> Args {
    let mut a = Args {
        out: PathBuf::from("target/fidelity"),
        params: MeshParams::default(),
        frames: FRAMES,
        sweep: false,
        figures: true,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().expect("flag needs a value");
        match flag.as_str() {
            "--out" => a.out = PathBuf::from(value()),
            "--rtol" => a.params.depth_rtol = value().parse().expect("--rtol"),
            "--k" => a.params.footprint_k = value().parse().expect("--k"),
            "--frames" => a.frames = value().parse().expect("--frames"),
            "--sweep" => a.sweep = true,
            "--no-figures" => a.figures = false,
            other => panic!(
                "unknown flag {other}; usage: fidelity [--out DIR] [--rtol T] [--k K] [--frames N] [--sweep] [--no-figures]"
            ),
        }
    }
    a
}

/// One frame's inputs and the GT of each view at each scale.
struct Frame {
    src: Cast,
    views: Vec<Matrix4<f64>>,
    /// `[view][scale]`: GT image and visibility.
    gt: Vec<Vec<(Cast, Vec<bool>)>>,
}

fn prepare(scene: &Scene, frame: usize) -> Frame {
    let cam = source_camera(frame);
    let src = cast(scene, &cam, SRC_W, SRC_H, false);
    let bounds = PerturbationBounds::default();
    let mut rng = frame_rng(0, &format!("frame{frame}"));
    let views: Vec<Matrix4<f64>> = (0..VIEWS).map(|_| bounds.sample(&mut rng)).collect();
    let gt = views
        .iter()
        .map(|cam_k_from_cam| {
            let world_from_cam_k =
                cam.world_from_cam * viewbank::transform::rigid_inverse(cam_k_from_cam);
            SCALES
                .iter()
                .map(|&(_, w, h)| {
                    let view_cam = Camera {
                        world_from_cam: world_from_cam_k,
                        k: cam.k.scaled(SRC_W, SRC_H, w, h),
                    };
                    let g = cast(scene, &view_cam, w, h, true);
                    let vis = visible_mask(&g, &src, &cam);
                    let g = Cast {
                        points: Vec::new(),
                        ..g
                    };
                    (g, vis)
                })
                .collect()
        })
        .collect();
    Frame { src, views, gt }
}

/// Renders every view of every frame at every scale with the splat and with the mesh
/// (`params`); returns per-scale counts (splat, mesh) and, if `figures`, writes them.
fn evaluate(frames: &[Frame], params: &MeshParams, fig_dir: Option<&PathBuf>) -> Vec<[Counts; 2]> {
    let k = source_k();
    let mut totals = vec![[Counts::default(); 2]; SCALES.len()];
    for (fi, f) in frames.iter().enumerate() {
        let cloud = PointCloud::from_depth(&f.src.depth, &f.src.rgb, SRC_W, SRC_H, &k);
        let surface = MeshSurface::from_depth(&f.src.depth, &f.src.rgb, SRC_W, SRC_H, &k);
        // The figure shows the view of frame 0 that moves the camera furthest.
        let fig_view = (0..f.views.len())
            .max_by(|&a, &b| {
                let t = |i: usize| f.views[i].fixed_view::<3, 1>(0, 3).norm();
                t(a).total_cmp(&t(b))
            })
            .unwrap_or(0);
        for (vi, m) in f.views.iter().enumerate() {
            for (si, &(scale, w, h)) in SCALES.iter().enumerate() {
                let ko = k.scaled(SRC_W, SRC_H, w, h);
                let n = (w * h) as usize;
                let (gt, vis) = &f.gt[vi][si];
                let mut srgb = vec![0u8; 3 * n];
                let mut smask = vec![0u8; n];
                splat_view(
                    &cloud,
                    m,
                    &ko,
                    w,
                    h,
                    &mut SplatScratch::default(),
                    &mut srgb,
                    &mut smask,
                );
                let mut mrgb = vec![0u8; 3 * n];
                let mut mmask = vec![0u8; n];
                render_mesh_view(
                    &surface,
                    m,
                    &ko,
                    w,
                    h,
                    params,
                    &mut MeshScratch::default(),
                    &mut mrgb,
                    &mut mmask,
                );
                totals[si][0].add(&measure(&srgb, &smask, gt, vis));
                totals[si][1].add(&measure(&mrgb, &mmask, gt, vis));
                if let Some(dir) = fig_dir.filter(|_| fi == 0 && vi == fig_view) {
                    let src_img = image::imageops::resize(
                        &to_img(SRC_W, SRC_H, &f.src.rgb),
                        w,
                        h,
                        image::imageops::FilterType::Triangle,
                    );
                    let panels = [
                        src_img,
                        to_img(w, h, &srgb),
                        to_img(w, h, &mrgb),
                        to_img(w, h, &gt.rgb),
                        error_panel(&mrgb, &mmask, gt, vis),
                    ];
                    figure(&panels, &dir.join(format!("scale_{scale}.png")));
                }
            }
        }
    }
    totals
}

fn table(totals: &[[Counts; 2]]) -> String {
    let mut s = String::from(
        "| scale | size | ss | renderer | visible empty % | interior cracks % | unseen drawn % | PSNR dB |\n|---|---|---|---|---|---|---|---|\n",
    );
    for (&(scale, w, h), t) in SCALES.iter().zip(totals) {
        let ss = supersampling(SRC_W, SRC_H, w, h);
        for (name, c) in [("points", &t[0]), ("mesh", &t[1])] {
            s += &format!(
                "| {scale}× | {w}×{h} | {}×{} | {name} | {:.3} | {:.3} | {:.3} | {:.2} |\n",
                ss.0,
                ss.1,
                100.0 * c.empty_frac(),
                100.0 * c.interior_frac(),
                100.0 * c.unseen_frac(),
                c.psnr()
            );
        }
    }
    s
}

fn main() {
    let a = args();
    std::fs::create_dir_all(&a.out).expect("create the output directory");
    let scene = Scene::new();
    let t0 = std::time::Instant::now();
    let frames: Vec<Frame> = (0..a.frames).map(|f| prepare(&scene, f)).collect();
    eprintln!(
        "ray-cast {} frames in {:.1} s",
        a.frames,
        t0.elapsed().as_secs_f64()
    );
    if a.sweep {
        println!(
            "| τ | k | scale | points empty % | mesh empty % | mesh interior % | points unseen % | mesh unseen % | points PSNR | mesh PSNR |"
        );
        println!("|---|---|---|---|---|---|---|---|---|---|");
        for rtol in [0.01f32, 0.02, 0.04, 0.08] {
            for kf in [2.0f32, 5.0, 10.0] {
                let p = MeshParams {
                    depth_rtol: rtol,
                    footprint_k: kf,
                };
                let totals = evaluate(&frames, &p, None);
                for (&(scale, _, _), t) in SCALES.iter().zip(&totals) {
                    println!(
                        "| {rtol} | {kf} | {scale} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.2} | {:.2} |",
                        100.0 * t[0].empty_frac(),
                        100.0 * t[1].empty_frac(),
                        100.0 * t[1].interior_frac(),
                        100.0 * t[0].unseen_frac(),
                        100.0 * t[1].unseen_frac(),
                        t[0].psnr(),
                        t[1].psnr()
                    );
                }
            }
        }
        return;
    }
    let totals = evaluate(&frames, &a.params, a.figures.then_some(&a.out));
    print!("{}", table(&totals));
    let json = serde_json::json!({
        "source": [SRC_W, SRC_H],
        "frames": a.frames,
        "views_per_frame": VIEWS,
        "mesh_params": a.params,
        "visibility_rtol": VIS_RTOL,
        "gt_rays_per_pixel": AA * AA,
        "scales": SCALES.iter().zip(&totals).map(|(&(scale, w, h), t)| serde_json::json!({
            "scale": scale,
            "size": [w, h],
            "supersampling": supersampling(SRC_W, SRC_H, w, h),
            "points": t[0].json(),
            "mesh": t[1].json(),
        })).collect::<Vec<_>>(),
    });
    std::fs::write(
        a.out.join("fidelity.json"),
        serde_json::to_string_pretty(&json).expect("json") + "\n",
    )
    .expect("write fidelity.json");
}

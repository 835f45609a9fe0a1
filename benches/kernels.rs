//! Kernel benchmarks: unproject, one view's splat and a 10-view splat (640×480 source), the
//! same 10 views through the mesh renderer,
//! coverage, resize and shard encode. Run: `cargo bench -p viewbank --bench kernels`.
//! Throughput is reported in points (or point-views, or pixels) per second; criterion prints
//! time per iteration, so ns per point = time / elements.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use criterion::{Criterion, Throughput, criterion_group};
use std::borrow::Cow;
use std::hint::black_box;
use viewbank::camera::Intrinsics;
use viewbank::imageio::{Rgb8, resize_rgb};
use viewbank::mesh::{MeshParams, MeshScratch, MeshSurface, render_mesh_view};
use viewbank::perturb::{PerturbationBounds, frame_rng};
use viewbank::schema::{ShardDims, shard_tensors};
use viewbank::splat::{PointCloud, SplatScratch, coverage, splat_view};

const W: u32 = 640;
const H: u32 = 480;

fn scene() -> (Vec<f32>, Vec<u8>, Intrinsics) {
    let k = Intrinsics {
        fx: 600.0,
        fy: 600.0,
        cx: 319.5,
        cy: 239.5,
        skew: 0.0,
    };
    let n = (W * H) as usize;
    // A tilted plane 0.8–1.6 m away with a few boxes' worth of depth steps.
    let depth: Vec<f32> = (0..n)
        .map(|i| {
            let (c, r) = ((i % W as usize) as f32, (i / W as usize) as f32);
            let step = if (c as u32 / 80 + r as u32 / 60).is_multiple_of(3) {
                -0.1
            } else {
                0.0
            };
            0.8 + 0.8 * r / H as f32 + step
        })
        .collect();
    let rgb: Vec<u8> = (0..3 * n).map(|i| (i * 7 % 251) as u8).collect();
    (depth, rgb, k)
}

fn benches(c: &mut Criterion) {
    let (depth, rgb, k) = scene();
    let n = (W * H) as u64;
    let mut g = c.benchmark_group("kernels");
    g.throughput(Throughput::Elements(n));
    // Into a reused cloud, as the pipeline does (a fresh one costs page faults on top).
    let mut reused = PointCloud::default();
    g.bench_function("unproject_640x480", |b| {
        b.iter(|| reused.fill_from_depth(black_box(&depth), &rgb, W, H, &k))
    });

    let cloud = PointCloud::from_depth(&depth, &rgb, W, H, &k);
    let bounds = PerturbationBounds::default();
    let mut rng = frame_rng(0, "bench");
    let views: Vec<_> = (0..10).map(|_| bounds.sample(&mut rng)).collect();
    let mut scratch = SplatScratch::default();
    let mut out = vec![0u8; 3 * n as usize];
    let mut mask = vec![0u8; n as usize];
    g.throughput(Throughput::Elements(cloud.len() as u64));
    g.bench_function("splat_one_view_640x480", |b| {
        b.iter(|| {
            splat_view(
                black_box(&cloud),
                &views[0],
                &k,
                W,
                H,
                &mut scratch,
                &mut out,
                &mut mask,
            )
        })
    });
    g.throughput(Throughput::Elements(10 * cloud.len() as u64));
    g.bench_function("splat_10_views_640x480_one_core", |b| {
        b.iter(|| {
            for v in &views {
                black_box(splat_view(
                    &cloud,
                    v,
                    &k,
                    W,
                    H,
                    &mut scratch,
                    &mut out,
                    &mut mask,
                ));
            }
        })
    });

    // The same 10 views through the mesh (same frame, same output size, one core).
    let surface = MeshSurface::from_depth(&depth, &rgb, W, H, &k);
    let params = MeshParams::default();
    let mut mesh_scratch = MeshScratch::default();
    g.bench_function("mesh_10_views_640x480_one_core", |b| {
        b.iter(|| {
            for v in &views {
                black_box(render_mesh_view(
                    &surface,
                    v,
                    &k,
                    W,
                    H,
                    &params,
                    &mut mesh_scratch,
                    &mut out,
                    &mut mask,
                ));
            }
        })
    });

    g.throughput(Throughput::Elements(n));
    g.bench_function("coverage_640x480", |b| {
        b.iter(|| {
            coverage(
                black_box(&mask).iter().filter(|&&m| m == 1).count() as u64,
                W,
                H,
            )
        })
    });

    let img = Rgb8 {
        width: W,
        height: H,
        data: rgb.clone(),
    };
    g.bench_function("resize_640x480_to_128x128", |b| {
        b.iter(|| resize_rgb(black_box(&img), 128, 128))
    });

    // Shard encode: 16 frames × 10 views at 128×128, written to a temp dir (with sha256, sync).
    let dims = ShardDims {
        frames: 16,
        views: 10,
        height: 128,
        width: 128,
        actions: Some((8, 8)),
        state: Some(8),
        action_valid: true,
        lerobot: false,
    };
    let specs = shard_tensors(&dims);
    let blobs: Vec<Vec<u8>> = specs.iter().map(|s| vec![0u8; s.bytes()]).collect();
    let total: usize = blobs.iter().map(Vec::len).sum();
    let dir = tempfile::tempdir().unwrap();
    let meta = std::collections::BTreeMap::from([("format".to_string(), "viewbank/1".to_string())]);
    g.throughput(Throughput::Bytes(total as u64));
    g.sample_size(10);
    g.bench_function("shard_encode_16x10x128x128", |b| {
        b.iter(|| {
            let tensors: Vec<_> = specs
                .iter()
                .zip(&blobs)
                .map(|(s, d)| viewbank::bank::TensorData {
                    spec: s.clone(),
                    chunks: vec![Cow::Borrowed(&d[..])],
                })
                .collect();
            viewbank::bank::write_shard(dir.path(), "bench.safetensors", &meta, tensors).unwrap()
        })
    });
    g.finish();
}

/// `KERNELS_ONCE=splat|mesh|setup`: builds the scene and runs the 10 views once (or not at
/// all, for `setup`; `views` prints them as JSON; `ratio` times splat and mesh in interleaved
/// rounds, `KERNELS_ROUNDS` of them, 40 by default) instead of the criterion benches, so an
/// instruction counter measures one pass: `KERNELS_ONCE=mesh valgrind --tool=cachegrind target/release/deps/kernels-…`, minus
/// the same with `setup`.
fn once(which: &str) {
    let (depth, rgb, k) = scene();
    let n = (W * H) as usize;
    let mut rng = frame_rng(0, "bench");
    let bounds = PerturbationBounds::default();
    let views: Vec<_> = (0..10).map(|_| bounds.sample(&mut rng)).collect();
    let (mut out, mut mask) = (vec![0u8; 3 * n], vec![0u8; n]);
    let cloud = PointCloud::from_depth(&depth, &rgb, W, H, &k);
    let surface = MeshSurface::from_depth(&depth, &rgb, W, H, &k);
    let (mut valid, mut digest) = (0u64, 0xcbf2_9ce4_8422_2325u64);
    // KERNELS_DIGEST=1: also a digest of every view's bytes (to check that a change keeps them).
    let digests = std::env::var_os("KERNELS_DIGEST").is_some();
    let mut fold = |out: &[u8], mask: &[u8]| {
        if !digests {
            return;
        }
        for &b in out.iter().chain(mask) {
            digest = (digest ^ u64::from(b)).wrapping_mul(0x100_0000_01b3);
        }
    };
    match which {
        "splat" => {
            let mut scratch = SplatScratch::default();
            let images = (&mut out[..], &mut mask[..]);
            valid += splat_views(&cloud, &views, &k, &mut scratch, images, &mut fold);
        }
        "mesh" => {
            let mut scratch = MeshScratch::default();
            let images = (&mut out[..], &mut mask[..]);
            valid += mesh_views(&surface, &views, &k, &mut scratch, images, &mut fold);
        }
        "setup" => {}
        "ratio" => {
            // Interleaved timing (a VM's speed drifts): each round times the 10 views through
            // the splat, then the mesh on a freshly filled surface (so the per-frame patch
            // preparation counts, as in a pipeline; the fills, like the cloud's, do not;
            // KERNELS_SAME_SURFACE=1 keeps one surface, as criterion's iterations do).
            let rounds: usize = std::env::var("KERNELS_ROUNDS")
                .ok()
                .and_then(|v| v.parse().ok())
                .unwrap_or(40);
            let mut splat_scratch = SplatScratch::default();
            let mut mesh_scratch = MeshScratch::default();
            let mut surface = surface;
            let (mut splat_ms, mut mesh_ms) = (Vec::new(), Vec::new());
            for round in 0..rounds + 2 {
                let t = std::time::Instant::now();
                let images = (&mut out[..], &mut mask[..]);
                valid += splat_views(&cloud, &views, &k, &mut splat_scratch, images, |_, _| {});
                let splat = t.elapsed().as_secs_f64() * 1e3;
                if std::env::var_os("KERNELS_SAME_SURFACE").is_none() {
                    surface.fill_from_depth(&depth, &rgb, W, H, &k);
                }
                let t = std::time::Instant::now();
                let images = (&mut out[..], &mut mask[..]);
                valid += mesh_views(&surface, &views, &k, &mut mesh_scratch, images, |_, _| {});
                let mesh = t.elapsed().as_secs_f64() * 1e3;
                // The first two rounds warm the buffers up.
                if round >= 2 {
                    splat_ms.push(splat);
                    mesh_ms.push(mesh);
                }
            }
            let median = |v: &mut Vec<f64>| {
                v.sort_by(f64::total_cmp);
                v[v.len() / 2]
            };
            let mut ratios: Vec<f64> = mesh_ms.iter().zip(&splat_ms).map(|(m, s)| m / s).collect();
            let (sm, mm, rm) = (
                median(&mut splat_ms),
                median(&mut mesh_ms),
                median(&mut ratios),
            );
            // Noise only ever adds time: the minimum is the estimate least disturbed by it.
            println!(
                "{rounds} interleaved rounds of 10 views 640x480, one core: splat min {:.2} ms (median {sm:.2}), mesh min {:.2} ms (median {mm:.2}); mesh/splat: of the minima {:.2}, median of the per-round ratios {rm:.2} ({valid} valid pixels in all)",
                splat_ms[0],
                mesh_ms[0],
                mesh_ms[0] / splat_ms[0]
            );
            return;
        }
        "views" => {
            // The 10 views and the intrinsics as JSON (scripts/bench/open3d.sh).
            let rows = |m: &nalgebra::Matrix4<f64>| {
                let r: Vec<String> = (0..4)
                    .map(|i| {
                        format!(
                            "[{}]",
                            (0..4)
                                .map(|j| format!("{:e}", m[(i, j)]))
                                .collect::<Vec<_>>()
                                .join(", ")
                        )
                    })
                    .collect();
                format!("[{}]", r.join(", "))
            };
            let v: Vec<String> = views.iter().map(rows).collect();
            println!(
                "{{\"width\": {W}, \"height\": {H}, \"fx\": {:e}, \"fy\": {:e}, \"cx\": {:e}, \"cy\": {:e}, \"cam_k_from_cam\": [{}]}}",
                k.fx,
                k.fy,
                k.cx,
                k.cy,
                v.join(", ")
            );
            return;
        }
        other => panic!("KERNELS_ONCE must be splat, mesh, setup, views or ratio, not {other}"),
    }
    println!("{which}: {valid} valid pixels over 10 views, FNV-1a of the outputs {digest:016x}");
}

/// The views through the splat into `images` (RGB, mask), `after` called on each view's
/// output; returns the valid pixels of all.
fn splat_views(
    cloud: &PointCloud,
    views: &[nalgebra::Matrix4<f64>],
    k: &Intrinsics,
    scratch: &mut SplatScratch,
    (out, mask): (&mut [u8], &mut [u8]),
    mut after: impl FnMut(&[u8], &[u8]),
) -> u64 {
    let mut valid = 0;
    for v in views {
        valid += splat_view(cloud, v, k, W, H, scratch, out, mask);
        after(out, mask);
    }
    valid
}

/// [`splat_views`] through the mesh renderer (default parameters).
fn mesh_views(
    surface: &MeshSurface,
    views: &[nalgebra::Matrix4<f64>],
    k: &Intrinsics,
    scratch: &mut MeshScratch,
    (out, mask): (&mut [u8], &mut [u8]),
    mut after: impl FnMut(&[u8], &[u8]),
) -> u64 {
    let params = MeshParams::default();
    let mut valid = 0;
    for v in views {
        valid += render_mesh_view(surface, v, k, W, H, &params, scratch, out, mask);
        after(out, mask);
    }
    valid
}

criterion_group!(kernels, benches);

fn main() {
    if let Ok(which) = std::env::var("KERNELS_ONCE") {
        once(&which);
        return;
    }
    kernels();
    Criterion::default().configure_from_args().final_summary();
}

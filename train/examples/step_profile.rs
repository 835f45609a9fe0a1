//! Where a training step's time goes (issue #16's profile), at the evidence shapes: batch 32,
//! 64×48, the reference policy's three convolutions, their bias + SiLU, the whole policy (the
//! default network and the FiLM + coordinate-channel one), one linear and a parameter pass.
//! Times each piece forward and forward + backward, median of `REPS`, on the CPU.
//!
//!     cargo run --release -p viewbank-train --example step_profile [BATCH]
#![allow(clippy::unwrap_used, clippy::expect_used)]

use candle_core::{DType, Device, Tensor, Var};
use std::time::Instant;
use viewbank_train::conv::{Act, bias_act, conv2d};
use viewbank_train::model::{Params, PolicyConfig, Pool, forward};

const REPS: usize = 15;

/// The binary's allocator (train/src/main.rs), so the pieces are timed as they run there.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn median_ms(mut f: impl FnMut()) -> f64 {
    f(); // warm-up
    let mut t: Vec<f64> = (0..REPS)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[REPS / 2]
}

fn main() {
    let b: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(32);
    let dev = Device::Cpu;
    let (h, w) = (48, 64);
    // The three convolutions as the policy runs them: (in, out, kernel, pad, input size, does
    // the input need a gradient). conv1's input is the image: no gradient.
    let layers = [
        ("conv1 3->16 k5", 3, 16, 5, 2, (h, w), false),
        ("conv2 16->32 k3", 16, 32, 3, 1, (h / 2, w / 2), true),
        ("conv3 32->64 k3", 32, 64, 3, 1, (h / 4, w / 4), true),
    ];
    println!("batch {b}, {w}x{h}, CPU, {} threads", rayon_threads());
    println!("| piece | forward (ms) | forward + backward (ms) |");
    println!("|---|---|---|");
    for (name, cin, cout, k, pad, (ih, iw), grad_in) in layers {
        let x0 = Tensor::rand(-1f32, 1f32, (b, cin, ih, iw), &dev).unwrap();
        let xv = Var::from_tensor(&x0).unwrap();
        let x = if grad_in { xv.as_tensor().clone() } else { x0 };
        let wt = Var::from_tensor(&Tensor::rand(-0.1f32, 0.1f32, (cout, cin, k, k), &dev).unwrap())
            .unwrap();
        let bias = Var::from_tensor(&Tensor::rand(-0.1f32, 0.1f32, cout, &dev).unwrap()).unwrap();
        let bias4 = bias.as_tensor().reshape((1, cout, 1, 1)).unwrap();
        let candle_fwd = || x.conv2d(wt.as_tensor(), pad, 2, 1, 1).unwrap();
        let ours_fwd = || conv2d(&x, wt.as_tensor(), pad, 2).unwrap();
        let fwd = median_ms(|| {
            candle_fwd();
        });
        let both = median_ms(|| {
            candle_fwd()
                .sum_all()
                .unwrap()
                .backward()
                .map(drop)
                .unwrap()
        });
        println!("| {name}, candle conv2d | {fwd:.2} | {both:.2} |");
        let fwd = median_ms(|| {
            ours_fwd();
        });
        let both = median_ms(|| ours_fwd().sum_all().unwrap().backward().map(drop).unwrap());
        println!("| {name}, im2col + matmul | {fwd:.2} | {both:.2} |");
        let z = ours_fwd();
        let zv = Var::from_tensor(&z).unwrap();
        let candle_act = || {
            zv.as_tensor()
                .broadcast_add(&bias4)
                .unwrap()
                .silu()
                .unwrap()
        };
        let ours_act = || bias_act(zv.as_tensor(), bias.as_tensor(), Act::Silu).unwrap();
        let both_c = median_ms(|| {
            candle_act()
                .sum_all()
                .unwrap()
                .backward()
                .map(drop)
                .unwrap()
        });
        let both_o = median_ms(|| ours_act().sum_all().unwrap().backward().map(drop).unwrap());
        println!(
            "| {name} bias + SiLU: candle broadcast_add + silu / bias_act | – | {both_c:.2} / {both_o:.2} |"
        );
    }
    for (label, film, coords, batch) in [
        ("default network", false, false, b),
        ("default network, paired views (2B)", false, false, 2 * b),
        ("FiLM + coordinate channels", true, true, b),
    ] {
        let cfg = PolicyConfig {
            pool: Pool::SpatialSoftmax,
            film,
            coord_channels: coords,
            ..PolicyConfig::new(h, w, 8, 8)
        };
        let params = Params::init(&cfg, 0, &dev).unwrap();
        let image = Tensor::rand(0f32, 1f32, (batch, 3, h, w), &dev).unwrap();
        let state = Tensor::rand(-1f32, 1f32, (batch, 8), &dev).unwrap();
        let time = Tensor::rand(0f32, 1f32, batch, &dev).unwrap();
        let noisy = Tensor::rand(-1f32, 1f32, (batch, 8, 8), &dev).unwrap();
        let run = || forward(&params, &cfg, &image, Some(&state), &time, &noisy).unwrap();
        let fwd = median_ms(|| {
            run();
        });
        let both = median_ms(|| {
            run()
                .sqr()
                .unwrap()
                .mean_all()
                .unwrap()
                .backward()
                .map(drop)
                .unwrap()
        });
        println!("| policy: {label}, spatial softmax | {fwd:.2} | {both:.2} |");
    }
    let head = Tensor::rand(-1f32, 1f32, (b, 128 + 64 + 8 + 64), &dev).unwrap();
    let w1 = Var::from_tensor(&Tensor::rand(-0.1f32, 0.1f32, (256, 264), &dev).unwrap()).unwrap();
    let mlp = median_ms(|| {
        let y = head.matmul(&w1.as_tensor().t().unwrap()).unwrap();
        y.sum_all().unwrap().backward().map(drop).unwrap();
    });
    println!("| head fc1 (one linear) | - | {mlp:.2} |");
    let cfg = PolicyConfig::new(h, w, 8, 8);
    let params = Params::init(&cfg, 0, &dev).unwrap();
    let n: usize = params.count();
    let upd = median_ms(|| {
        for v in params.vars.values() {
            let t = v.as_tensor();
            let next = (t.affine(0.999, 0.0).unwrap() + t.affine(0.001, 0.0).unwrap()).unwrap();
            v.set(&next.to_dtype(DType::F32).unwrap()).unwrap();
        }
    });
    println!("| an AdamW-sized pass over the {n} parameters (2 affines + set) | - | {upd:.2} |");
}

fn rayon_threads() -> usize {
    std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

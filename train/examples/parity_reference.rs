//! Writes the Rust side of the Python package's parity tests (`python/tests/test_parity.py`):
//! for a bank and a fixed seed, the sampled pairs, each view's targets (raw and normalized, f64),
//! the normalizers, raw ChaCha8 words, and one equivariance loss with its gradient (f32 and f64).
//!
//!     cargo run -p viewbank-train --example parity_reference -- BANK OUT.json
//!
//! Uses only the public API of `viewbank_train::{bank, data, sampler, actions, objectives}`.

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};
use std::path::PathBuf;
use viewbank_train::actions::{ACTION_DIM, ActionRepr};
use viewbank_train::bank::Bank;
use viewbank_train::data::{Normalizer, Split, TargetFrame, TargetSpec, valid_mask};
use viewbank_train::objectives::{EquivarianceConfig, equivariance_terms, scalar};
use viewbank_train::sampler::{EpochCache, Item, Sampler};

const SEED: u64 = 7;
const BATCH: usize = 4;
const BATCHES: u64 = 6;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [bank_dir, out] = args.as_slice() else {
        anyhow::bail!("usage: parity_reference BANK OUT.json");
    };
    let bank = Bank::open(&PathBuf::from(bank_dir))?;
    let split = Split::new(&bank, 0.2)?;
    let all: Vec<usize> = (0..bank.len()).collect();

    let sampler_json = |frames: &[usize], batch: usize, seed: u64| -> anyhow::Result<Value> {
        let s = Sampler::new(frames.to_vec(), batch, bank.views(), seed)?;
        let mut cache = EpochCache::default();
        let batches: Vec<Vec<[usize; 2]>> = (0..BATCHES * 2)
            .map(|b| {
                s.batch(b, &mut cache)
                    .iter()
                    .map(|it| [it.frame, it.view])
                    .collect()
            })
            .collect();
        Ok(json!({"frames": frames, "batch": batch, "seed": seed, "batches": batches}))
    };

    let specs = [
        (
            TargetFrame::Camera,
            ActionRepr::Absolute,
            TargetFrame::Camera,
        ),
        (TargetFrame::Camera, ActionRepr::Delta, TargetFrame::Robot),
        (TargetFrame::Robot, ActionRepr::Absolute, TargetFrame::Robot),
    ];
    let sampler = Sampler::new(split.train.clone(), BATCH, bank.views(), SEED)?;
    let mut spec_json = vec![];
    for (frame, repr, state_frame) in specs {
        let spec = TargetSpec {
            frame,
            repr,
            state_frame,
        };
        let norm = Normalizer::fit(&bank, &split.train, &spec)?;
        let mut cache = EpochCache::default();
        let mut items = vec![];
        for b in 0..BATCHES {
            for it in sampler.batch(b, &mut cache) {
                items.push(item_json(&bank, &spec, &norm, it)?);
            }
        }
        let kind = match repr {
            ActionRepr::Absolute => "absolute",
            ActionRepr::Delta => "delta",
        };
        spec_json.push(json!({
            "action_frame": frame_name(frame),
            "kind": kind,
            "state_frame": frame_name(state_frame),
            "normalizer": serde_json::to_value(&norm)?,
            "items": items,
        }));
    }

    // Raw ChaCha8 words (rand_chacha's seed_from_u64) and rand's f64 / range draws.
    let mut chacha = vec![];
    for state in [0u64, 1, 0x0123_4567_89ab_cdef, u64::MAX] {
        let mut r = ChaCha8Rng::seed_from_u64(state);
        let words: Vec<u32> = (0..40).map(|_| r.next_u32()).collect();
        let mut r = ChaCha8Rng::seed_from_u64(state);
        let f: Vec<f64> = (0..5).map(|_| r.random::<f64>()).collect();
        let mut r = ChaCha8Rng::seed_from_u64(state);
        let ranges: Vec<usize> = [1usize, 2, 3, 7, 10, 1000, 3_000_000_000]
            .iter()
            .map(|&n| r.random_range(0..n))
            .collect();
        chacha.push(json!({"state": state.to_string(), "u32": words, "f64": f, "ranges": ranges}));
    }

    let out_json = json!({
        "bank_len": bank.len(),
        "views": bank.views(),
        "seed": SEED,
        "split": {"holdout": 0.2, "train": split.train, "heldout": split.heldout},
        "samplers": [
            sampler_json(&split.train, BATCH, SEED)?,
            sampler_json(&all, 5, 0)?,
            sampler_json(&all, 3, u64::MAX)?,
        ],
        "specs": spec_json,
        "chacha8": chacha,
        "equivariance": [equivariance_json(&bank, &split, DType::F32)?,
                         equivariance_json(&bank, &split, DType::F64)?],
    });
    std::fs::write(out, serde_json::to_string(&out_json)?)?;
    Ok(())
}

fn frame_name(f: TargetFrame) -> &'static str {
    match f {
        TargetFrame::Camera => "camera",
        TargetFrame::Robot => "robot",
    }
}

/// One sampled item: each view's targets (raw f64, normalized f64 and the f32 Rust feeds the
/// model), states and validity.
fn item_json(bank: &Bank, spec: &TargetSpec, norm: &Normalizer, it: Item) -> anyhow::Result<Value> {
    let chunk = spec.robot_chunk(bank, it.frame)?;
    let state = bank.state(it.frame);
    let mut views = vec![];
    for m in [
        bank.cam_from_robot(it.frame),
        bank.cam_k_from_robot(it.frame, it.view),
    ] {
        let targets = spec.targets(&chunk, &m);
        let normalized: Vec<Vec<f64>> = targets
            .iter()
            .map(|a| {
                (0..ACTION_DIM)
                    .map(|j| (a[j] - norm.action_mean[j]) / norm.action_std[j])
                    .collect()
            })
            .collect();
        let normalized_f32: Vec<[f32; ACTION_DIM]> =
            targets.iter().map(|a| norm.normalize(a)).collect();
        let view_state = state.as_ref().map(|s| spec.view_state(s, &m));
        let state_norm = view_state.as_ref().map(|s| norm.normalize_state(s));
        views.push(json!({
            "view_matrix": spec.view_matrix(&m),
            "targets": targets,
            "normalized": normalized,
            "normalized_f32": normalized_f32,
            "state": view_state,
            "state_normalized_f32": state_norm,
        }));
    }
    Ok(json!({
        "frame": it.frame,
        "view": it.view,
        "robot_chunk": chunk,
        "valid": valid_mask(bank, it.frame),
        "orig": views[0],
        "synth": views[1],
    }))
}

/// Ψ exactly as the trainer applies it (`viewbank_train::trainer::psi`): un-normalize, unit
/// quaternion, camera → robot.
fn psi(chunk: &Tensor, norm: &Normalizer, mats: &[[f64; 16]]) -> anyhow::Result<Tensor> {
    let flat: Vec<f64> = mats.iter().flatten().copied().collect();
    Ok(viewbank_train::trainer::psi(
        chunk,
        norm,
        &flat,
        ActionRepr::Absolute,
    )?)
}

/// L_eq of batch 0 (camera-frame absolute targets) with perturbed "predictions", and its
/// gradient with respect to both normalized predictions (the original branch's must be 0).
fn equivariance_json(bank: &Bank, split: &Split, dt: DType) -> anyhow::Result<Value> {
    let spec = TargetSpec {
        frame: TargetFrame::Camera,
        repr: ActionRepr::Absolute,
        state_frame: TargetFrame::Camera,
    };
    let norm = Normalizer::fit(bank, &split.train, &spec)?;
    let sampler = Sampler::new(split.train.clone(), BATCH, bank.views(), SEED)?;
    let items = sampler.batch(0, &mut EpochCache::default());
    let t = bank.horizon;
    let mut r = ChaCha8Rng::seed_from_u64(99);
    let mut gauss = || {
        // Box–Muller; any fixed numbers would do, they are written out.
        let u1: f64 = 1.0 - r.random::<f64>();
        let u2: f64 = r.random();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    };
    let (mut pred_c, mut pred_s, mut mats_c, mut mats_s, mut valid) =
        (vec![], vec![], vec![], vec![], vec![]);
    for (b, it) in items.iter().enumerate() {
        let chunk = spec.robot_chunk(bank, it.frame)?;
        // Item 0 gets large differences (past the κ caps), the others small and medium ones.
        let scale = [3.0, 0.3, 0.05, 0.01][b % 4];
        for (m, pred, mats) in [
            (bank.cam_from_robot(it.frame), &mut pred_c, &mut mats_c),
            (
                bank.cam_k_from_robot(it.frame, it.view),
                &mut pred_s,
                &mut mats_s,
            ),
        ] {
            for a in spec.targets(&chunk, &m) {
                let n = norm.normalize(&a);
                pred.extend(n.iter().map(|&x| x as f64 + scale * gauss()));
            }
            mats.push(m);
        }
        let mut v = valid_mask(bank, it.frame);
        if b == 1 {
            let n = v.len();
            v[n - 2] = 0.0;
            v[n - 1] = 0.0;
        }
        valid.extend(v);
    }
    let b = items.len();
    let dev = Device::Cpu;
    // The inputs are rounded to the dtype first and written as such.
    let var_c =
        Var::from_tensor(&Tensor::from_vec(pred_c, (b, t, ACTION_DIM), &dev)?.to_dtype(dt)?)?;
    let var_s =
        Var::from_tensor(&Tensor::from_vec(pred_s, (b, t, ACTION_DIM), &dev)?.to_dtype(dt)?)?;
    let valid_t = Tensor::from_vec(valid.clone(), (b, t), &dev)?.to_dtype(dt)?;
    let robot_c = psi(var_c.as_tensor(), &norm, &mats_c)?;
    let robot_s = psi(var_s.as_tensor(), &norm, &mats_s)?;
    let terms = equivariance_terms(&robot_c, &robot_s, &valid_t, &EquivarianceConfig::default())?;
    let grads = terms.total.backward()?;
    let grad = |v: &Var| -> anyhow::Result<Vec<Vec<Vec<f64>>>> {
        Ok(match grads.get(v.as_tensor()) {
            Some(g) => g.to_dtype(DType::F64)?.to_vec3::<f64>()?,
            None => vec![vec![vec![0.0; ACTION_DIM]; t]; b],
        })
    };
    let v3 = |x: &Tensor| -> anyhow::Result<Vec<Vec<Vec<f64>>>> {
        Ok(x.to_dtype(DType::F64)?.to_vec3::<f64>()?)
    };
    Ok(json!({
        "dtype": format!("{dt:?}").to_lowercase(),
        "items": items.iter().map(|it| [it.frame, it.view]).collect::<Vec<_>>(),
        "normalizer": serde_json::to_value(&norm)?,
        "pred_c": v3(var_c.as_tensor())?,
        "pred_s": v3(var_s.as_tensor())?,
        "cam_from_robot_c": mats_c,
        "cam_from_robot_s": mats_s,
        "valid": valid,
        "robot_c": v3(&robot_c)?,
        "robot_s": v3(&robot_s)?,
        "loss": scalar(&terms.total)?,
        "p": scalar(&terms.p)?,
        "r": scalar(&terms.r)?,
        "g": scalar(&terms.g)?,
        "grad_c": grad(&var_c)?,
        "grad_s": grad(&var_s)?,
    }))
}

//! `eval --diagnose`: is the policy using the image? The clean estimates from pure noise
//! against the mean predictor, and the spread and correlation of the samples already scored
//! (see [`Diagnosis`]).

use super::frame::FrameEval;
use super::report::{Diagnosis, NoiseProbe};
use super::stats::{ErrorSums, pearson, pose_errors, spread_cm};
use crate::actions::ACTION_DIM;
use crate::config::Generator;
use crate::data::valid_mask;
use crate::error::Result;
use crate::model::forward;
use crate::rng::{self, normals, rng_for};
use candle_core::Tensor;

/// The [`Diagnosis`] over `frames`, with the original views' samples in `orig`.
pub(super) fn diagnose(
    ctx: &FrameEval,
    frames: &[usize],
    seed: u64,
    orig: &ErrorSums,
) -> Result<Diagnosis> {
    let probes: Vec<(String, f64)> = match ctx.sampler.generator {
        Generator::Ddpm => {
            let t = ctx.sampler.ddpm.steps();
            [t / 2, (7 * t) / 10, t - 1]
                .iter()
                .map(|&k| (format!("t = {k}"), k as f64))
                .collect()
        }
        Generator::Flow => [0.5, 0.3, 0.0]
            .iter()
            .map(|&tau| (format!("tau = {tau}"), tau))
            .collect(),
    };
    let mut errors = vec![0.0; probes.len()];
    let mut truths = Vec::new();
    for &i in frames {
        let (estimates, truth) = probe(ctx, i, seed, &probes)?;
        for (e, p) in errors.iter_mut().zip(&estimates) {
            *e += pose_errors(p, &truth).0;
        }
        truths.push(truth);
    }
    let n = frames.len().max(1) as f64;
    let mean: [f64; ACTION_DIM] =
        std::array::from_fn(|j| truths.iter().map(|t| t[j]).sum::<f64>() / n);
    let mean_predictor_cm = truths.iter().map(|t| pose_errors(&mean, t).0).sum::<f64>() / n;
    let pos = |v: &[f64; ACTION_DIM]| [v[0], v[1], v[2]];
    let sampled: Vec<[f64; 3]> = orig.finals.iter().map(|(p, _)| pos(p)).collect();
    let expert: Vec<[f64; 3]> = orig.finals.iter().map(|(_, t)| pos(t)).collect();
    let correlation = std::array::from_fn(|k| {
        let j = if k == 3 { 7 } else { k };
        let a: Vec<f64> = orig.finals.iter().map(|(p, _)| p[j]).collect();
        let b: Vec<f64> = orig.finals.iter().map(|(_, t)| t[j]).collect();
        pearson(&a, &b)
    });
    Ok(Diagnosis {
        probes: probes
            .into_iter()
            .zip(errors)
            .map(|((time, _), e)| NoiseProbe {
                time,
                estimate_cm: e / n,
            })
            .collect(),
        mean_predictor_cm,
        sample_spread_cm: spread_cm(&sampled),
        target_spread_cm: spread_cm(&expert),
        correlation,
    })
}

/// Frame `i`'s original view: the robot-frame final position of the clean estimate from
/// one pure-noise draw at each probe time, and the expert's final target.
fn probe(
    ctx: &FrameEval,
    i: usize,
    seed: u64,
    probes: &[(String, f64)],
) -> Result<(Vec<[f64; ACTION_DIM]>, [f64; ACTION_DIM])> {
    let FrameEval {
        bank,
        sampler,
        device,
        ..
    } = *ctx;
    let (mats, image, state) = ctx.inputs(i, false)?;
    let shape = (1, bank.horizon, ACTION_DIM);
    let mut r = rng_for(seed, rng::DIAGNOSE, i as u64);
    let x = Tensor::from_vec(normals(&mut r, bank.horizon * ACTION_DIM), shape, device)?;
    let valid = valid_mask(bank, i);
    let last = valid.iter().rposition(|&ok| ok > 0.0).unwrap_or(0);
    let mut out = Vec::new();
    for (_, time) in probes {
        let clean = match sampler.generator {
            Generator::Ddpm => {
                let t = *time as usize;
                let tt = Tensor::from_vec(vec![t as f32 / sampler.ddpm.steps() as f32], 1, device)?;
                let eps = forward(
                    sampler.params,
                    sampler.policy,
                    &image,
                    state.as_ref(),
                    &tt,
                    &x,
                )?;
                let (a, s) = sampler.ddpm.alpha_sigma(t);
                ((&x - (eps * s)?)? / a)?
            }
            Generator::Flow => {
                let tt = Tensor::from_vec(vec![*time as f32], 1, device)?;
                let u = forward(
                    sampler.params,
                    sampler.policy,
                    &image,
                    state.as_ref(),
                    &tt,
                    &x,
                )?;
                (&x + (u * (1.0 - time))?)?
            }
        };
        let pred = &ctx.robot_positions(i, &clean, &mats)?[0];
        out.push(pred[last.min(pred.len() - 1)]);
    }
    let truth = bank.actions(i)[last];
    Ok((out, truth))
}

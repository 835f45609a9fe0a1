use super::*;
use candle_core::{Device, Var};

/// Pose rows: [x, y, z, qx, qy, qz, qw, g].
fn chunk(rows: &[[f64; 8]], b: usize, t: usize) -> Tensor {
    let flat: Vec<f64> = rows.iter().flatten().copied().collect();
    Tensor::from_vec(flat, (b, t, 8), &Device::Cpu).unwrap_or_else(|e| panic!("{e}"))
}

fn about(axis: usize, theta: f64) -> [f64; 4] {
    let mut q = [0.0, 0.0, 0.0, (theta / 2.0).cos()];
    q[axis] = (theta / 2.0).sin();
    q
}

fn row(p: [f64; 3], q: [f64; 4], g: f64) -> [f64; 8] {
    [p[0], p[1], p[2], q[0], q[1], q[2], q[3], g]
}

/// The hand-computed example: position A in every quadratic branch, B in every linear branch
/// below the caps, C at both caps, D invalid (garbage, excluded). See each comment.
fn example() -> (Vec<[f64; 8]>, Vec<[f64; 8]>, Tensor, f64) {
    let id = [0.0, 0.0, 0.0, 1.0];
    let orig = vec![
        row([0.0; 3], id, 1.0),
        row([0.0; 3], id, 1.0),
        row([0.0; 3], id, 0.0),
        row([0.0; 3], id, 0.0),
    ];
    let synth = vec![
        // A: ρ_.01(0.005) = 0.5·0.005²/0.01 = 1.25e-3, mean 4.1667e-4; θ = 0.04:
        //    ρ_.05 = 0.5·0.04²/0.05 = 0.016; Δg = 0.5: ρ_1 = 0.125.
        //    λ-weighted: 4.16667e-4 + 0.2·0.016 + 0.1·0.125 = 0.0161166667
        row([0.005, 0.0, 0.0], about(2, 0.04), 0.5),
        // B: ρ(0.1) = 0.095, ρ(−0.2) = 0.195, mean 0.0966667 (< κ_p); θ = 0.3: 0.275 (< κ_R);
        //    Δg = 2: 1.5. Weighted: 0.0966667 + 0.055 + 0.15 = 0.3016666667
        row([0.1, -0.2, 0.0], about(0, 0.3), -1.0),
        // C: mean ρ = 1.995 → κ_p 0.5; θ = 1: ρ = 0.975 → κ_R 0.5; Δg = 0. Weighted: 0.6
        row([2.0, 2.0, 2.0], about(1, 1.0), 0.0),
        // D: invalid.
        row([50.0, 9.0, -3.0], about(0, 2.5), 7.0),
    ];
    let valid =
        Tensor::new(&[[1.0f32, 1.0], [1.0, 0.0]], &Device::Cpu).unwrap_or_else(|e| panic!("{e}"));
    let want = (0.016_116_666_666_7 + 0.301_666_666_666_7 + 0.6) / 3.0;
    (orig, synth, valid, want)
}

#[test]
fn smooth_l1_matches_pytorch_branches() -> Result<()> {
    // torch.nn.functional.smooth_l1_loss(x, 0, beta, reduction='none'), by hand.
    let x = Tensor::new(&[0.5f64, -2.0, 0.0, -0.005, 0.01], &Device::Cpu)?;
    assert_eq!(
        smooth_l1(&x, 1.0)?.to_vec1::<f64>()?[..3],
        [0.125, 1.5, 0.0]
    );
    let small = smooth_l1(&x, 0.01)?.to_vec1::<f64>()?;
    assert!((small[3] - 1.25e-3).abs() < 1e-15);
    assert!((small[4] - 0.005).abs() < 1e-15); // |x| = β takes the linear branch: 0.01 − 0.005
    Ok(())
}

#[test]
fn identical_inputs_give_only_the_clip_floor() -> Result<()> {
    // Exact unit quaternion (0.5, 0.5, 0.5, 0.5): |dot| = 1 is clipped to 1 − 2⁻²³ (f32), so
    // θ = 2·acos(1 − 2⁻²³) = 2·2⁻¹¹(1 + 2⁻²³/12 + …) ≈ 2⁻¹⁰ and L = λ_R·0.5·θ²/β_R = 0.2·10·2⁻²⁰
    // = 2⁻¹⁹ ≈ 1.9073e-6; the translation and gripper terms are exactly 0.
    let a = chunk(&[row([0.3, -0.1, 0.2], [0.5; 4], 1.0); 4], 2, 2).to_dtype(DType::F32)?;
    let valid = Tensor::ones((2, 2), DType::F32, &Device::Cpu)?;
    let terms = equivariance_terms(&a, &a, &valid, &EquivarianceConfig::default())?;
    assert_eq!(scalar(&terms.p)?, 0.0);
    assert_eq!(scalar(&terms.g)?, 0.0);
    let floor = 2f64.powi(-19);
    assert!(
        (scalar(&terms.total)? - floor).abs() < 1e-3 * floor,
        "{}",
        scalar(&terms.total)?
    );
    Ok(())
}

#[test]
fn hand_computed_example_branches_caps_and_mask() -> Result<()> {
    let (orig, synth, valid, want) = example();
    let cfg = EquivarianceConfig::default();
    let o = chunk(&orig, 2, 2).to_dtype(DType::F32)?;
    let s = chunk(&synth, 2, 2).to_dtype(DType::F32)?;
    let got = scalar(&equivariance_loss(&o, &s, &valid, &cfg)?)?;
    assert!((got - want).abs() < 2e-6, "{got} vs {want}");
    // In f64 the same code agrees to 1e-12.
    let got64 = scalar(&equivariance_loss(
        &chunk(&orig, 2, 2),
        &chunk(&synth, 2, 2),
        &valid,
        &cfg,
    )?)?;
    assert!((got64 - want).abs() < 1e-12, "{got64} vs {want}");
    Ok(())
}

#[test]
fn invariant_to_quaternion_sign_and_scale() -> Result<()> {
    let (orig, synth, valid, want) = example();
    let flip = |rows: &[[f64; 8]], s: f64| -> Vec<[f64; 8]> {
        rows.iter()
            .map(|r| {
                let mut r = *r;
                r[3..7].iter_mut().for_each(|v| *v *= s);
                r
            })
            .collect()
    };
    let cfg = EquivarianceConfig::default();
    for (so, ss) in [(-1.0, 1.0), (1.0, -1.0), (-1.0, -2.5), (3.0, 0.5)] {
        let o = chunk(&flip(&orig, so), 2, 2);
        let s = chunk(&flip(&synth, ss), 2, 2);
        let got = scalar(&equivariance_loss(&o, &s, &valid, &cfg)?)?;
        assert!(
            (got - want).abs() < 1e-12,
            "signs {so} {ss}: {got} vs {want}"
        );
    }
    Ok(())
}

#[test]
fn gradient_flows_only_through_the_synthesized_input() -> Result<()> {
    // Positions A and B are away from every branch boundary and cap, C is capped (zero gradient
    // in p and θ), D invalid (zero). Central differences of the loss, h = 1e-6, in f64.
    let (orig, synth, valid, _) = example();
    let cfg = EquivarianceConfig::default();
    let o = Var::from_tensor(&chunk(&orig, 2, 2))?;
    let s = Var::from_tensor(&chunk(&synth, 2, 2))?;
    let loss = equivariance_loss(o.as_tensor(), s.as_tensor(), &valid, &cfg)?;
    let grads = loss.backward()?;
    if let Some(g) = grads.get(o.as_tensor()) {
        assert!(g.abs()?.sum_all()?.to_scalar::<f64>()? == 0.0);
    }
    let g = grads
        .get(s.as_tensor())
        .ok_or_else(|| candle_core::Error::Msg("no gradient for the synthesized input".into()))?
        .flatten_all()?
        .to_vec1::<f64>()?;
    let base: Vec<f64> = synth.iter().flatten().copied().collect();
    let f = |x: &[f64]| -> Result<f64> {
        let t = Tensor::from_vec(x.to_vec(), (2, 2, 8), &Device::Cpu)?;
        scalar(&equivariance_loss(&chunk(&orig, 2, 2), &t, &valid, &cfg)?)
    };
    let h = 1e-6;
    for i in 0..base.len() {
        let (mut xp, mut xm) = (base.clone(), base.clone());
        xp[i] += h;
        xm[i] -= h;
        let fd = (f(&xp)? - f(&xm)?) / (2.0 * h);
        assert!(
            (g[i] - fd).abs() < 1e-6 * fd.abs().max(1.0),
            "element {i}: {} vs {fd}",
            g[i]
        );
    }
    // The capped position's translation and quaternion entries, and all of D, get nothing.
    assert!(g[16..].iter().all(|v| *v == 0.0));
    Ok(())
}

#[test]
fn recoveries_invert_the_forward_processes() -> Result<()> {
    let dev = Device::Cpu;
    // By hand: α = 0.6, σ = 0.8, A = 1, ε = 0.5 → x = 1.0, (1.0 − 0.8·0.5)/0.6 = 1.
    // Flow: τ = 0.25, Z = 2, A = −1 → x = 0.75·2 − 0.25 = 1.25, U = −3, 1.25 + 0.75·(−3) = −1.
    let one = |v: f64| Tensor::new(&[[[v]]], &dev);
    let x = noise_ddpm(
        &one(1.0)?,
        &one(0.5)?,
        &Tensor::new(&[0.6], &dev)?,
        &Tensor::new(&[0.8], &dev)?,
    )?;
    assert!((scalar(&x.flatten_all()?.sum_all()?)? - 1.0).abs() < 1e-15);
    let r = recover_clean_ddpm(
        &x,
        &one(0.5)?,
        &Tensor::new(&[0.6], &dev)?,
        &Tensor::new(&[0.8], &dev)?,
    )?;
    assert!((scalar(&r.sum_all()?)? - 1.0).abs() < 1e-15);
    let tau = Tensor::new(&[0.25], &dev)?;
    let x = noise_flow(&one(-1.0)?, &one(2.0)?, &tau)?;
    assert_eq!(scalar(&x.sum_all()?)?, 1.25);
    let r = recover_clean_flow(&x, &one(-3.0)?, &tau)?;
    assert_eq!(scalar(&r.sum_all()?)?, -1.0);
    // Random batches, per-sample coefficients: recovery with the true noise / velocity is exact
    // up to f64 rounding.
    let a = Tensor::randn(0.0, 1.0, (3, 4, 8), &dev)?;
    let e = Tensor::randn(0.0, 1.0, (3, 4, 8), &dev)?;
    let ab = Tensor::new(&[0.9f64, 0.5, 0.02], &dev)?;
    let (alpha, sigma) = (ab.sqrt()?, ab.neg()?.affine(1.0, 1.0)?.sqrt()?);
    let x = noise_ddpm(&a, &e, &alpha, &sigma)?;
    let err = (recover_clean_ddpm(&x, &e, &alpha, &sigma)? - &a)?
        .abs()?
        .max_all()?;
    assert!(scalar(&err)? < 1e-12);
    let tau = Tensor::new(&[0.0f64, 0.3, 1.0], &dev)?;
    let x = noise_flow(&a, &e, &tau)?;
    let u = (&a - &e)?;
    let err = (recover_clean_flow(&x, &u, &tau)? - &a)?.abs()?.max_all()?;
    assert!(scalar(&err)? < 1e-12);
    Ok(())
}

#[test]
fn masked_mse_ignores_invalid_positions() -> Result<()> {
    let dev = Device::Cpu;
    let p = Tensor::new(&[[[1.0f32, 1.0], [5.0, 5.0]]], &dev)?;
    let t = Tensor::zeros((1, 2, 2), DType::F32, &dev)?;
    let v = Tensor::new(&[[1.0f32, 0.0]], &dev)?;
    assert_eq!(scalar(&masked_mse(&p, &t, &v)?)?, 1.0);
    Ok(())
}

//! The perturbation distribution of docs/FORMAT.md ("Conventions"), beyond the inline tests of src/perturb.rs
//! (which check the bounds and the default set, min = 0): with minimum bounds the translation is
//! uniform in the shell's volume and the angle has density ∝ 1 − cos θ on [θmin, θmax]; the
//! translation direction and the rotation axis are uniform on the sphere (z uniform on [−1, 1],
//! not only a zero mean); min = max gives exactly that norm and angle.
//!
//! Each probability is checked against its closed form within 5 standard errors of n samples.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use nalgebra::Vector3;
use viewbank::perturb::{PerturbationBounds, frame_rng};
use viewbank::transform::{rotation_angle_deg, rotation_of, translation_of};

const N: usize = 40_000;

/// `(t, angle_rad, axis)` of n draws.
fn draws(b: &PerturbationBounds, seed: u64) -> Vec<(Vector3<f64>, f64, Vector3<f64>)> {
    let mut rng = frame_rng(seed, "sampling-test");
    (0..N)
        .map(|_| {
            let m = b.sample(&mut rng);
            let r = rotation_of(&m);
            let angle = rotation_angle_deg(&r).to_radians();
            let axis = Vector3::new(
                r[(2, 1)] - r[(1, 2)],
                r[(0, 2)] - r[(2, 0)],
                r[(1, 0)] - r[(0, 1)],
            )
            .normalize();
            (translation_of(&m), angle, axis)
        })
        .collect()
}

fn assert_probability(what: &str, hits: usize, p: f64) {
    let got = hits as f64 / N as f64;
    let tol = 5.0 * (p * (1.0 - p) / N as f64).sqrt();
    assert!(
        (got - p).abs() < tol,
        "{what}: P = {got:.4}, expected {p:.4} ± {tol:.4}"
    );
}

#[test]
fn shell_radius_is_volume_uniform() {
    let b = PerturbationBounds {
        min_translation_m: 0.05,
        max_translation_m: 0.15,
        min_rotation_deg: 0.0,
        max_rotation_deg: 10.0,
    };
    let d = draws(&b, 1);
    let (t0, t1) = (b.min_translation_m, b.max_translation_m);
    for x in [0.07, 0.1, 0.13] {
        let p = (x * x * x - t0 * t0 * t0) / (t1 * t1 * t1 - t0 * t0 * t0);
        let hits = d.iter().filter(|(t, _, _)| t.norm() <= x).count();
        assert_probability(&format!("‖t‖ ≤ {x}"), hits, p);
    }
}

#[test]
fn angle_density_is_one_minus_cos_on_the_interval() {
    let b = PerturbationBounds {
        min_translation_m: 0.0,
        max_translation_m: 0.15,
        min_rotation_deg: 5.0,
        max_rotation_deg: 30.0,
    };
    let d = draws(&b, 2);
    let f = |x: f64| x - x.sin();
    let (a, bb) = (5f64.to_radians(), 30f64.to_radians());
    for deg in [10.0, 17.5, 25.0] {
        let x = f64::to_radians(deg);
        let p = (f(x) - f(a)) / (f(bb) - f(a));
        let hits = d.iter().filter(|(_, th, _)| *th <= x).count();
        assert_probability(&format!("θ ≤ {deg}°"), hits, p);
    }
}

#[test]
fn directions_and_axes_are_uniform_on_the_sphere() {
    let b = PerturbationBounds::default();
    let d = draws(&b, 3);
    // On the unit sphere each coordinate is uniform on [-1, 1]: P(|c| ≤ 0.5) = 0.5 and
    // P(c ≤ -0.6) = 0.2, for each axis.
    for i in 0..3 {
        let dir = |t: &Vector3<f64>| t[i] / t.norm();
        assert_probability(
            &format!("|t̂[{i}]| ≤ 0.5"),
            d.iter().filter(|(t, _, _)| dir(t).abs() <= 0.5).count(),
            0.5,
        );
        assert_probability(
            &format!("t̂[{i}] ≤ -0.6"),
            d.iter().filter(|(t, _, _)| dir(t) <= -0.6).count(),
            0.2,
        );
        assert_probability(
            &format!("|axis[{i}]| ≤ 0.5"),
            d.iter().filter(|(_, _, a)| a[i].abs() <= 0.5).count(),
            0.5,
        );
        assert_probability(
            &format!("axis[{i}] ≤ -0.6"),
            d.iter().filter(|(_, _, a)| a[i] <= -0.6).count(),
            0.2,
        );
    }
}

#[test]
fn equal_bounds_give_exactly_that_norm_and_angle() {
    let b = PerturbationBounds {
        min_translation_m: 0.1,
        max_translation_m: 0.1,
        min_rotation_deg: 5.0,
        max_rotation_deg: 5.0,
    };
    let mut rng = frame_rng(4, "equal");
    for _ in 0..1000 {
        let m = b.sample(&mut rng);
        assert!((translation_of(&m).norm() - 0.1).abs() < 1e-12);
        assert!((rotation_angle_deg(&rotation_of(&m)) - 5.0).abs() < 1e-7);
    }
    // Zero bounds: the identity.
    let zero = PerturbationBounds {
        min_translation_m: 0.0,
        max_translation_m: 0.0,
        min_rotation_deg: 0.0,
        max_rotation_deg: 0.0,
    };
    let m = zero.sample(&mut rng);
    assert_eq!(m, nalgebra::Matrix4::identity());
}

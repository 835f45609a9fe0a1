//! Sampling of bounded camera perturbations `cam_k_from_cam = [R | t]`.
//!
//! The default distribution is uniform over the set `{‖t‖ ∈ [t_min, t_max], angle(R) ∈ [θ_min, θ_max]}`:
//! `t` uniform in the (shell of the) ball's volume — radius `(t_min³ + u·(t_max³ − t_min³))^(1/3)`,
//! direction uniform on the sphere — and `R` Haar-uniform restricted to the angle ball: axis uniform
//! on the sphere, angle density ∝ `1 − cos θ`. `‖t‖` equals the camera-centre displacement.
//!
//! Per-frame randomness comes only from (global seed, frame id), see [`frame_rng`]; with
//! `--perturb-per episode` a view slot's randomness comes only from (global seed, episode id,
//! slot), see [`episode_rng`].

use nalgebra::{Matrix4, Rotation3, Unit, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::SeedableRng;
use sha2::{Digest, Sha256};

/// What one sampled ΔT is shared by (`--perturb-per`).
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum PerturbPer {
    /// Each frame draws its own views (the default).
    #[default]
    Frame,
    /// View slot k of every frame of an episode has one ΔT: a camera moved for the whole
    /// recording.
    Episode,
}

impl PerturbPer {
    /// Whether this is the default (the bank config then leaves the key out, so banks keep
    /// the bytes they had before the flag existed).
    pub fn is_frame(&self) -> bool {
        *self == PerturbPer::Frame
    }

    /// The flag's spelling.
    pub fn name(self) -> &'static str {
        match self {
            PerturbPer::Frame => "frame",
            PerturbPer::Episode => "episode",
        }
    }
}

/// Bounds of the perturbation set (metres and degrees).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PerturbationBounds {
    /// Smallest translation norm ‖t‖, metres (default 0).
    pub min_translation_m: f64,
    /// Largest translation norm ‖t‖ (the camera-centre displacement), metres.
    pub max_translation_m: f64,
    /// Smallest rotation angle of R, degrees (default 0).
    pub min_rotation_deg: f64,
    /// Largest rotation angle of R, degrees (at most 180).
    pub max_rotation_deg: f64,
}

/// Default maximum camera translation, metres (the paper's 15 cm).
pub const DEFAULT_MAX_TRANSLATION_M: f64 = 0.15;
/// Default maximum camera rotation angle, degrees (the paper's 10°).
pub const DEFAULT_MAX_ROTATION_DEG: f64 = 10.0;

impl Default for PerturbationBounds {
    fn default() -> Self {
        PerturbationBounds {
            min_translation_m: 0.0,
            max_translation_m: DEFAULT_MAX_TRANSLATION_M,
            min_rotation_deg: 0.0,
            max_rotation_deg: DEFAULT_MAX_ROTATION_DEG,
        }
    }
}

impl PerturbationBounds {
    /// Checks `0 ≤ min ≤ max`, finite, and `max_rotation_deg ≤ 180`.
    pub fn validate(&self) -> Result<(), String> {
        let t = (self.min_translation_m, self.max_translation_m);
        let r = (self.min_rotation_deg, self.max_rotation_deg);
        for (name, v) in [
            ("--min-translation", t.0),
            ("--max-translation", t.1),
            ("--min-rotation", r.0),
            ("--max-rotation", r.1),
        ] {
            if !v.is_finite() || v < 0.0 {
                return Err(format!("{name} must be a finite number ≥ 0, got {v}"));
            }
        }
        if t.0 > t.1 {
            return Err(format!(
                "--min-translation {} exceeds --max-translation {}",
                t.0, t.1
            ));
        }
        if r.0 > r.1 {
            return Err(format!(
                "--min-rotation {} exceeds --max-rotation {}",
                r.0, r.1
            ));
        }
        if r.1 > 180.0 {
            return Err(format!("--max-rotation must be ≤ 180 degrees, got {}", r.1));
        }
        Ok(())
    }

    /// Draws one `cam_k_from_cam`.
    pub fn sample(&self, rng: &mut impl Rng) -> Matrix4<f64> {
        let (t0, t1) = (self.min_translation_m, self.max_translation_m);
        let u: f64 = rng.random();
        let radius = (t0.powi(3) + u * (t1.powi(3) - t0.powi(3))).cbrt();
        let t = unit_vector(rng) * radius;
        let angle = sample_haar_angle(
            self.min_rotation_deg.to_radians(),
            self.max_rotation_deg.to_radians(),
            rng.random(),
        );
        let axis = Unit::new_unchecked(unit_vector(rng));
        let r = Rotation3::from_axis_angle(&axis, angle);
        crate::transform::rigid(r.matrix(), &t)
    }
}

/// A direction uniform on the unit sphere.
fn unit_vector(rng: &mut impl Rng) -> Vector3<f64> {
    let z: f64 = 2.0 * rng.random::<f64>() - 1.0;
    let phi: f64 = std::f64::consts::TAU * rng.random::<f64>();
    let s = (1.0 - z * z).max(0.0).sqrt();
    Vector3::new(s * phi.cos(), s * phi.sin(), z)
}

/// Inverse-CDF sample of the angle density ∝ 1 − cos θ on [a, b]: solves
/// `θ − sin θ = F(a) + u·(F(b) − F(a))` by bisection (monotone; 60 halvings reach f64 precision).
fn sample_haar_angle(a: f64, b: f64, u: f64) -> f64 {
    if b <= a {
        return a;
    }
    let f = |x: f64| x - x.sin();
    let target = f(a) + u * (f(b) - f(a));
    let (mut lo, mut hi) = (a, b);
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if f(mid) < target {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// The random generator of one frame: ChaCha8 seeded with
/// `sha256("viewbank/frame-rng/1" ‖ seed as u64 LE ‖ frame id UTF-8)`. It depends on nothing else,
/// so output never depends on thread count, partitioning or frame order.
pub fn frame_rng(seed: u64, frame_id: &str) -> ChaCha8Rng {
    let mut h = Sha256::new();
    h.update(b"viewbank/frame-rng/1");
    h.update(seed.to_le_bytes());
    h.update(frame_id.as_bytes());
    ChaCha8Rng::from_seed(h.finalize().into())
}

/// The random generator of view slot `slot` of an episode (`--perturb-per episode`): ChaCha8
/// seeded with `sha256("viewbank/episode-rng/1" ‖ seed as u64 LE ‖ slot as u32 LE ‖ episode id
/// UTF-8)`. Its n-th draw is the slot's attempt n, so the choice depends on (seed, episode id,
/// slot) and the episode's own frames only.
pub fn episode_rng(seed: u64, episode: &str, slot: u32) -> ChaCha8Rng {
    let mut h = Sha256::new();
    h.update(b"viewbank/episode-rng/1");
    h.update(seed.to_le_bytes());
    h.update(slot.to_le_bytes());
    h.update(episode.as_bytes());
    ChaCha8Rng::from_seed(h.finalize().into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::transform::{rotation_angle_deg, rotation_of, translation_of};
    use proptest::prelude::{any, prop_assert, proptest};

    proptest! {
        #[test]
        fn samples_stay_in_bounds(seed in any::<u64>(), t0 in 0.0f64..0.1, dt in 0.0f64..0.3, r0 in 0.0f64..20.0, dr in 0.0f64..60.0) {
            let b = PerturbationBounds { min_translation_m: t0, max_translation_m: t0 + dt, min_rotation_deg: r0, max_rotation_deg: r0 + dr };
            let mut rng = frame_rng(seed, "f");
            for _ in 0..20 {
                let m = b.sample(&mut rng);
                let t = translation_of(&m).norm();
                let a = rotation_angle_deg(&rotation_of(&m));
                prop_assert!(t <= b.max_translation_m + 1e-12 && t >= b.min_translation_m - 1e-12);
                prop_assert!(a <= b.max_rotation_deg + 1e-7 && a >= b.min_rotation_deg - 1e-7);
                let (err, det) = crate::transform::orthonormality_error(&rotation_of(&m));
                prop_assert!(err < 1e-12 && det > 0.0);
            }
        }
    }

    #[test]
    fn distribution_is_uniform_in_the_ball_and_haar_in_angle() {
        // Volume-uniform radius: P(r ≤ r_max·q) = q³. Haar angle: P(θ ≤ x) = (x − sin x)/(b − sin b).
        let b = PerturbationBounds::default();
        let mut rng = frame_rng(7, "dist");
        let n = 20_000;
        let (mut r_half, mut a_half, mut mean_dir) = (0usize, 0usize, Vector3::zeros());
        let half_angle = b.max_rotation_deg.to_radians() / 2.0;
        for _ in 0..n {
            let m = b.sample(&mut rng);
            let t = translation_of(&m);
            if t.norm() <= b.max_translation_m / 2.0 {
                r_half += 1;
            }
            mean_dir += t.normalize();
            if rotation_angle_deg(&rotation_of(&m)).to_radians() <= half_angle {
                a_half += 1;
            }
        }
        let bmax = b.max_rotation_deg.to_radians();
        let expected_a = (half_angle - half_angle.sin()) / (bmax - bmax.sin());
        let p_r = r_half as f64 / n as f64;
        let p_a = a_half as f64 / n as f64;
        // 5 standard errors.
        let tol = |p: f64| 5.0 * (p * (1.0 - p) / n as f64).sqrt();
        assert!((p_r - 0.125).abs() < tol(0.125), "radius P(r<=R/2) = {p_r}");
        assert!(
            (p_a - expected_a).abs() < tol(expected_a),
            "angle P = {p_a} vs {expected_a}"
        );
        assert!(
            (mean_dir / n as f64).norm() < 0.03,
            "directions not isotropic"
        );
    }

    #[test]
    fn frame_rng_depends_on_seed_and_id_only() {
        let a: u64 = frame_rng(1, "ep0/000").random();
        let b: u64 = frame_rng(1, "ep0/000").random();
        let c: u64 = frame_rng(2, "ep0/000").random();
        let d: u64 = frame_rng(1, "ep0/001").random();
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_ne!(a, d);
    }

    #[test]
    fn episode_rng_depends_on_seed_episode_and_slot_only() {
        let a: u64 = episode_rng(1, "ep0", 0).random();
        assert_eq!(a, episode_rng(1, "ep0", 0).random::<u64>());
        for other in [
            episode_rng(2, "ep0", 0),
            episode_rng(1, "ep1", 0),
            episode_rng(1, "ep0", 1),
        ] {
            let mut other = other;
            assert_ne!(a, other.random::<u64>());
        }
        // Not a frame generator of the same name.
        assert_ne!(a, frame_rng(1, "ep0").random::<u64>());
    }
}

use super::*;
use crate::pose::{quat_normalize, rot_from_quat};
use candle_core::Device;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A random rigid transform as a row-major 4×4 (rotation from a random unit quaternion).
fn random_matrix(rng: &mut ChaCha8Rng) -> [f64; 16] {
    let q = quat_normalize(&std::array::from_fn(|_| rng.random_range(-1.0..1.0)));
    let r = rot_from_quat(&q);
    let t: [f64; 3] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
    let mut m = [0.0; 16];
    for i in 0..3 {
        m[4 * i..4 * i + 3].copy_from_slice(&r[i]);
        m[4 * i + 3] = t[i];
    }
    m[15] = 1.0;
    m
}

fn random_chunk(rng: &mut ChaCha8Rng, t: usize) -> Vec<[f64; 8]> {
    (0..t)
        .map(|_| {
            let mut q: [f64; 4] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
            q[3] = q[3].abs() + 0.1; // clearly w > 0, so canonicalization is unambiguous
            let q = quat_normalize(&q);
            [
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(0.0..1.0),
                q[0],
                q[1],
                q[2],
                q[3],
                rng.random_range(0.0..1.0),
            ]
        })
        .collect()
}

/// 4×4 `[R(q) | p]` of a pose.
fn pose_matrix(a: &[f64; 8]) -> [[f64; 4]; 4] {
    let r = rot_from_quat(&quat_normalize(&[a[3], a[4], a[5], a[6]]));
    let mut m = [[0.0; 4]; 4];
    for i in 0..3 {
        m[i][..3].copy_from_slice(&r[i]);
        m[i][3] = a[i];
    }
    m[3][3] = 1.0;
    m
}

fn mat4_mul(a: &[[f64; 4]; 4], b: &[[f64; 4]; 4]) -> [[f64; 4]; 4] {
    std::array::from_fn(|i| std::array::from_fn(|j| (0..4).map(|k| a[i][k] * b[k][j]).sum()))
}

fn mat4(m: &[f64; 16]) -> [[f64; 4]; 4] {
    std::array::from_fn(|i| std::array::from_fn(|j| m[4 * i + j]))
}

fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
    a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
}

#[test]
fn round_trip_is_identity_absolute_and_delta() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for repr in [ActionRepr::Absolute, ActionRepr::Delta] {
        for _ in 0..20 {
            let m = random_matrix(&mut rng);
            let chunk = random_chunk(&mut rng, 8);
            let cam = FrameChange::robot_to_camera(&m, repr).apply_chunk(&chunk);
            let back = FrameChange::camera_to_robot(&m, repr).apply_chunk(&cam);
            for (a, b) in chunk.iter().zip(&back) {
                assert!(close(a, b, 1e-12), "{repr:?}: {a:?} vs {b:?}");
            }
        }
    }
}

#[test]
fn absolute_matches_direct_4x4_math() {
    // cam_from_ee = cam_from_robot · robot_from_ee: its translation is p_c, its rotation R(q_c).
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    for _ in 0..20 {
        let m = random_matrix(&mut rng);
        let a = random_chunk(&mut rng, 1)[0];
        let c = FrameChange::robot_to_camera(&m, ActionRepr::Absolute).apply(&a);
        let want = mat4_mul(&mat4(&m), &pose_matrix(&a));
        let got = pose_matrix(&c);
        for i in 0..3 {
            assert!(close(&got[i], &want[i], 1e-12), "{got:?} vs {want:?}");
        }
        assert!(c[6] >= 0.0);
        assert_eq!(c[7], a[7]);
    }
}

#[test]
fn delta_matches_conjugated_rotation() {
    // Δp_c = R Δp and ΔR_c = R ΔR Rᵀ, checked with matrices.
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for _ in 0..20 {
        let m = random_matrix(&mut rng);
        let d = random_chunk(&mut rng, 1)[0];
        let c = FrameChange::robot_to_camera(&m, ActionRepr::Delta).apply(&d);
        let mut rot = mat4(&m);
        for row in rot.iter_mut().take(3) {
            row[3] = 0.0;
        }
        let mut rot_t = rot;
        for i in 0..3 {
            for j in 0..3 {
                rot_t[i][j] = rot[j][i];
            }
        }
        let want = mat4_mul(&mat4_mul(&rot, &pose_matrix(&d)), &rot_t);
        let got = pose_matrix(&c);
        for i in 0..3 {
            assert!(close(&got[i], &want[i], 1e-12), "{got:?} vs {want:?}");
        }
    }
}

#[test]
fn delta_of_camera_targets_equals_camera_of_deltas() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let m = random_matrix(&mut rng);
    let chunk = random_chunk(&mut rng, 6);
    let state = random_chunk(&mut rng, 1)[0];
    let abs_c = FrameChange::robot_to_camera(&m, ActionRepr::Absolute);
    let via_abs = absolute_to_delta(&abs_c.apply_chunk(&chunk), &abs_c.apply(&state));
    let via_delta = FrameChange::robot_to_camera(&m, ActionRepr::Delta)
        .apply_chunk(&absolute_to_delta(&chunk, &state));
    for (a, b) in via_abs.iter().zip(&via_delta) {
        assert!(close(a, b, 1e-12), "{a:?} vs {b:?}");
    }
    let back = delta_to_absolute(&absolute_to_delta(&chunk, &state), &state);
    for (a, b) in chunk.iter().zip(&back) {
        assert!(close(a, b, 1e-12));
    }
}

#[test]
fn tensor_transforms_match_host_and_invert() -> Result<()> {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let (b, t) = (3, 4);
    let mats: Vec<[f64; 16]> = (0..b).map(|_| random_matrix(&mut rng)).collect();
    let chunks: Vec<Vec<[f64; 8]>> = (0..b).map(|_| random_chunk(&mut rng, t)).collect();
    let dev = Device::Cpu;
    let flat: Vec<f64> = chunks.iter().flatten().flatten().copied().collect();
    let x = Tensor::from_vec(flat, (b, t, 8), &dev)?;
    let m = Tensor::from_vec(mats.concat(), (b, 4, 4), &dev)?;
    for repr in [ActionRepr::Absolute, ActionRepr::Delta] {
        let c = robot_to_camera(&x, &m, repr)?;
        let got = c.flatten_all()?.to_vec1::<f64>()?;
        let want: Vec<f64> = (0..b)
            .flat_map(|i| FrameChange::robot_to_camera(&mats[i], repr).apply_chunk(&chunks[i]))
            .flatten()
            .collect();
        assert!(close(&got, &want, 1e-12));
        let back = camera_to_robot(&c, &m, repr)?
            .flatten_all()?
            .to_vec1::<f64>()?;
        assert!(close(&back, &x.flatten_all()?.to_vec1::<f64>()?, 1e-12));
        // f32 chunks with f64 transforms work too.
        let c32 = robot_to_camera(&x.to_dtype(DType::F32)?, &m, repr)?;
        assert_eq!(c32.dtype(), DType::F32);
    }
    Ok(())
}

#[test]
fn fixture_quaternions_with_w_zero_round_trip_up_to_sign() {
    // The fixture's grasp orientation is [1, 0, 0, 0] (w = 0): after a round trip w may come
    // back as ±1e-17, and canonicalization may flip the sign; q and −q are the same rotation.
    let m = random_matrix(&mut ChaCha8Rng::seed_from_u64(6));
    let a = [0.3754, 0.0315, 0.0478, 1.0, 0.0, 0.0, 0.0, 0.0];
    let c = FrameChange::robot_to_camera(&m, ActionRepr::Absolute).apply(&a);
    let back = FrameChange::camera_to_robot(&m, ActionRepr::Absolute).apply(&c);
    assert!(close(&back[..3], &a[..3], 1e-12));
    let dot: f64 = (3..7).map(|i| back[i] * a[i]).sum();
    assert!((dot.abs() - 1.0).abs() < 1e-12);
}

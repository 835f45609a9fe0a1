//! Action chunks and their frame changes (OC-VLA).
//!
//! A chunk is `[T, 8]` per sample: `[x, y, z, qx, qy, qz, qw, gripper]` (metres, unit quaternion
//! `xyzw`, gripper scalar). With `R, t` from `cam_from_robot` (the original view) or
//! `cam_k_from_robot` (a synthesized view):
//! - absolute targets: `p_c = R p + t`, `q_c = q(R) ⊗ q`;
//! - delta (motion per step): `Δp_c = R Δp`, `ΔR_c = R ΔR Rᵀ`, i.e. `Δq_c = q(R) ⊗ Δq ⊗ q(R)*`;
//! - the gripper is unchanged; quaternions are sign-canonicalized (`w ≥ 0`) after transforming.
//!
//! Each direction is an affine map of the positions and a linear map of the quaternions
//! ([`FrameChange`]), built once in f64 from the 4×4 matrix and applied either on the host (the
//! loader's targets) or as differentiable tensor ops (Ψ in the training step).

use crate::pose::{self, Quat, Rigid};
use candle_core::{DType, Result, Tensor};
use serde::{Deserialize, Serialize};

/// Entries per chunk position: `[x, y, z, qx, qy, qz, qw, gripper]`.
pub const ACTION_DIM: usize = 8;

/// How a chunk encodes motion.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActionRepr {
    /// End-effector targets (what the banks store).
    #[default]
    Absolute,
    /// Motion per step: `Δp_i = p_i − p_{i−1}`, `Δq_i = q_i ⊗ q_{i−1}*`, with `p_{−1}, q_{−1}` the
    /// state's pose; the gripper stays absolute.
    Delta,
}

crate::named_by_serde!(ActionRepr => "action representation");

/// `p ↦ pos · p + offset`, `q ↦ quat · q` (then canonicalized), gripper unchanged.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrameChange {
    /// Linear part applied to positions (R).
    pub pos: pose::Mat3,
    /// Offset added to absolute positions, metres (t; zero for deltas).
    pub offset: [f64; 3],
    /// 4×4 matrix applied to `xyzw` quaternions: `q(R) ⊗ q`, or `q(R) ⊗ Δq ⊗ q(R)*` for deltas.
    pub quat: [[f64; 4]; 4],
}

impl FrameChange {
    /// Robot frame → camera frame for a camera with this row-major 4×4 `cam_from_robot`.
    pub fn robot_to_camera(cam_from_robot: &[f64; 16], repr: ActionRepr) -> FrameChange {
        Self::from_rigid(&Rigid::from_matrix(cam_from_robot), repr)
    }

    /// Camera frame → robot frame (the inverse of [`FrameChange::robot_to_camera`]).
    pub fn camera_to_robot(cam_from_robot: &[f64; 16], repr: ActionRepr) -> FrameChange {
        Self::from_rigid(&Rigid::from_matrix(cam_from_robot).inverse(), repr)
    }

    /// The identity (robot-frame targets).
    pub fn identity() -> FrameChange {
        Self::from_rigid(
            &Rigid {
                rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                translation: [0.0; 3],
            },
            ActionRepr::Absolute,
        )
    }

    fn from_rigid(b_from_a: &Rigid, repr: ActionRepr) -> FrameChange {
        let q: Quat = pose::quat_from_rot(&b_from_a.rotation);
        match repr {
            ActionRepr::Absolute => FrameChange {
                pos: b_from_a.rotation,
                offset: b_from_a.translation,
                quat: pose::quat_left_matrix(&q),
            },
            ActionRepr::Delta => FrameChange {
                pos: b_from_a.rotation,
                offset: [0.0; 3],
                quat: pose::quat_conjugation_matrix(&q),
            },
        }
    }

    /// Applies the change to one position `[x, y, z, qx, qy, qz, qw, g]`.
    pub fn apply(&self, a: &[f64; ACTION_DIM]) -> [f64; ACTION_DIM] {
        let p = pose::mat_vec(&self.pos, &[a[0], a[1], a[2]]);
        let q: Quat = [0, 1, 2, 3].map(|i| (0..4).map(|j| self.quat[i][j] * a[3 + j]).sum());
        let q = pose::quat_canonical(&q);
        [
            p[0] + self.offset[0],
            p[1] + self.offset[1],
            p[2] + self.offset[2],
            q[0],
            q[1],
            q[2],
            q[3],
            a[7],
        ]
    }

    /// Applies the change to every position of a host chunk.
    pub fn apply_chunk(&self, chunk: &[[f64; ACTION_DIM]]) -> Vec<[f64; ACTION_DIM]> {
        chunk.iter().map(|a| self.apply(a)).collect()
    }
}

/// Robot-frame chunks `[B, T, 8]` → the frames of the cameras `cam_from_robot` `[B, 4, 4]`
/// (f32 or f64; constants, no gradient). Differentiable in `chunk`.
pub fn robot_to_camera(
    chunk: &Tensor,
    cam_from_robot: &Tensor,
    repr: ActionRepr,
) -> Result<Tensor> {
    let changes: Vec<FrameChange> = host_matrices(cam_from_robot)?
        .iter()
        .map(|m| FrameChange::robot_to_camera(m, repr))
        .collect();
    apply_changes(chunk, &changes)
}

/// Camera-frame chunks `[B, T, 8]` → the robot frame, for cameras `cam_from_robot` `[B, 4, 4]`.
/// Differentiable in `chunk`.
pub fn camera_to_robot(
    chunk: &Tensor,
    cam_from_robot: &Tensor,
    repr: ActionRepr,
) -> Result<Tensor> {
    let changes: Vec<FrameChange> = host_matrices(cam_from_robot)?
        .iter()
        .map(|m| FrameChange::camera_to_robot(m, repr))
        .collect();
    apply_changes(chunk, &changes)
}

/// Reads `[B, 4, 4]` matrices to the host, row-major.
pub fn host_matrices(m: &Tensor) -> Result<Vec<[f64; 16]>> {
    let (b, r, c) = m.dims3()?;
    if (r, c) != (4, 4) {
        return Err(candle_core::Error::Msg(format!(
            "expected [B, 4, 4] transforms, got {:?}",
            m.dims()
        )));
    }
    let flat = m.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?;
    Ok((0..b)
        .map(|i| std::array::from_fn(|j| flat[16 * i + j]))
        .collect())
}

/// Applies one [`FrameChange`] per sample to `[B, T, 8]` chunks with tensor ops.
pub fn apply_changes(chunk: &Tensor, changes: &[FrameChange]) -> Result<Tensor> {
    let (b, _t, d) = chunk.dims3()?;
    if d != ACTION_DIM || changes.len() != b {
        return Err(candle_core::Error::Msg(format!(
            "chunks {:?} need [B, T, {ACTION_DIM}] with one transform per sample ({} given)",
            chunk.dims(),
            changes.len()
        )));
    }
    let (dev, dt) = (chunk.device(), chunk.dtype());
    // Transposed maps, so that row vectors multiply on the left: p · posᵀ.
    let pos_t: Vec<f64> = changes
        .iter()
        .flat_map(|c| (0..9).map(|k| c.pos[k % 3][k / 3]))
        .collect();
    let off: Vec<f64> = changes.iter().flat_map(|c| c.offset).collect();
    let quat_t: Vec<f64> = changes
        .iter()
        .flat_map(|c| (0..16).map(|k| c.quat[k % 4][k / 4]))
        .collect();
    let pos_t = Tensor::from_vec(pos_t, (b, 3, 3), dev)?.to_dtype(dt)?;
    let off = Tensor::from_vec(off, (b, 1, 3), dev)?.to_dtype(dt)?;
    let quat_t = Tensor::from_vec(quat_t, (b, 4, 4), dev)?.to_dtype(dt)?;
    let p = chunk
        .narrow(2, 0, 3)?
        .contiguous()?
        .matmul(&pos_t)?
        .broadcast_add(&off)?;
    let q = canonicalize_quat(&chunk.narrow(2, 3, 4)?.contiguous()?.matmul(&quat_t)?)?;
    let g = chunk.narrow(2, 7, 1)?;
    Tensor::cat(&[&p, &q, &g], 2)
}

/// `q` or `−q` per position so that `w ≥ 0` (`[..., 4]` xyzw). The sign is a constant.
pub fn canonicalize_quat(q: &Tensor) -> Result<Tensor> {
    let last = q.rank() - 1;
    let w = q.narrow(last, 3, 1)?;
    let sign = w.ge(0.0)?.to_dtype(q.dtype())?.affine(2.0, -1.0)?;
    q.broadcast_mul(&sign)
}

/// Absolute chunk → delta chunk (see [`ActionRepr::Delta`]), from the state's pose.
pub fn absolute_to_delta(
    chunk: &[[f64; ACTION_DIM]],
    state: &[f64; ACTION_DIM],
) -> Vec<[f64; ACTION_DIM]> {
    let mut prev = *state;
    chunk
        .iter()
        .map(|a| {
            let q = pose::quat_normalize(&[a[3], a[4], a[5], a[6]]);
            let qp = pose::quat_normalize(&[prev[3], prev[4], prev[5], prev[6]]);
            let dq = pose::quat_canonical(&pose::quat_mul(&q, &pose::quat_conj(&qp)));
            let d = [
                a[0] - prev[0],
                a[1] - prev[1],
                a[2] - prev[2],
                dq[0],
                dq[1],
                dq[2],
                dq[3],
                a[7],
            ];
            prev = *a;
            d
        })
        .collect()
}

/// Delta chunk → absolute chunk, integrating from the state's pose.
pub fn delta_to_absolute(
    chunk: &[[f64; ACTION_DIM]],
    state: &[f64; ACTION_DIM],
) -> Vec<[f64; ACTION_DIM]> {
    let mut prev = *state;
    chunk
        .iter()
        .map(|d| {
            let dq = pose::quat_normalize(&[d[3], d[4], d[5], d[6]]);
            let qp = pose::quat_normalize(&[prev[3], prev[4], prev[5], prev[6]]);
            let q = pose::quat_canonical(&pose::quat_mul(&dq, &qp));
            let a = [
                prev[0] + d[0],
                prev[1] + d[1],
                prev[2] + d[2],
                q[0],
                q[1],
                q[2],
                q[3],
                d[7],
            ];
            prev = a;
            a
        })
        .collect()
}

#[cfg(test)]
#[path = "actions_tests.rs"]
mod tests;

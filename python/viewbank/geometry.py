"""Frame changes of action chunks (OC-VLA), in numpy (float64), as ``viewbank_train::actions``.

A chunk is ``[..., T, 8]``: ``[x, y, z, qx, qy, qz, qw, gripper]`` (metres, unit quaternion
``xyzw``, gripper scalar). ``cam_from_robot`` is ``[..., 4, 4]`` (row-major, maps robot-frame
points into the camera; for a synthesized view pass its ``cam_k_from_robot``). With R, t from
``cam_from_robot``:

- ``kind="absolute"`` (end-effector targets): ``p_c = R p + t``, ``q_c = q(R) ⊗ q``;
- ``kind="delta"`` (motion per step, see :func:`absolute_to_delta`): ``Δp_c = R Δp``,
  ``Δq_c = q(R) ⊗ Δq ⊗ q(R)*``;
- the gripper is unchanged and quaternions are sign-canonicalized (``w ≥ 0``) after transforming.

The delta frame change needs no state: the state enters only when an absolute chunk is turned
into deltas (:func:`absolute_to_delta`, ``p_{-1}, q_{-1}`` = the state's pose), which must be done
in the frame the deltas are wanted in or before the change — both give the same result.
"""

from __future__ import annotations

import numpy as np

ACTION_DIM = 8
KINDS = ("absolute", "delta")


# -- quaternions (xyzw) -----------------------------------------------------------------------


def quat_mul(a, b):
    """Hamilton product ``a ⊗ b`` (rotation b first, then a), ``[..., 4]`` xyzw."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def quat_conj(q):
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([-1.0, -1.0, -1.0, 1.0])


def quat_normalize(q):
    """``q / ‖q‖`` (a zero quaternion is returned unchanged)."""
    q = np.asarray(q, dtype=np.float64)
    n = np.sqrt(np.sum(q * q, axis=-1, keepdims=True))
    return np.where(n > 0, q / np.where(n > 0, n, 1.0), q)


def quat_canonical(q):
    """Sign canonicalization: ``q`` or ``−q``, whichever has ``w ≥ 0``."""
    q = np.asarray(q, dtype=np.float64)
    return np.where(q[..., 3:4] < 0, -q, q)


def rot_from_quat(q):
    """Rotation matrices ``[..., 3, 3]`` of unit quaternions ``[..., 4]``."""
    q = np.asarray(q, dtype=np.float64)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def _quat_from_rot_one(m):
    tr = m[0][0] + m[1][1] + m[2][2]
    if tr > 0.0:
        s = np.sqrt(tr + 1.0) * 2.0
        q = [(m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s, 0.25 * s]
    elif m[0][0] > m[1][1] and m[0][0] > m[2][2]:
        s = np.sqrt(1.0 + m[0][0] - m[1][1] - m[2][2]) * 2.0
        q = [0.25 * s, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s, (m[2][1] - m[1][2]) / s]
    elif m[1][1] > m[2][2]:
        s = np.sqrt(1.0 + m[1][1] - m[0][0] - m[2][2]) * 2.0
        q = [(m[0][1] + m[1][0]) / s, 0.25 * s, (m[1][2] + m[2][1]) / s, (m[0][2] - m[2][0]) / s]
    else:
        s = np.sqrt(1.0 + m[2][2] - m[0][0] - m[1][1]) * 2.0
        q = [(m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, 0.25 * s, (m[1][0] - m[0][1]) / s]
    return q


def quat_from_rot(m):
    """Unit quaternions ``[..., 4]`` of rotation matrices ``[..., 3, 3]`` (Shepperd's method,
    the same branches as ``viewbank_train::pose::quat_from_rot``), canonicalized to ``w ≥ 0``."""
    m = np.asarray(m, dtype=np.float64)
    flat = m.reshape(-1, 3, 3)
    q = np.array([_quat_from_rot_one(r.tolist()) for r in flat], dtype=np.float64)
    return quat_canonical(quat_normalize(q.reshape(m.shape[:-2] + (4,))))


def quat_left_matrix(a):
    """``L(a)`` with ``L(a) · b = a ⊗ b`` (``[..., 4, 4]``)."""
    eye = np.eye(4)
    a = np.asarray(a, dtype=np.float64)[..., None, :]
    return np.swapaxes(quat_mul(a, eye), -1, -2)


def quat_conjugation_matrix(a):
    """``S(a)`` with ``S(a) · b = a ⊗ b ⊗ a*`` (``[..., 4, 4]``)."""
    eye = np.eye(4)
    a = np.asarray(a, dtype=np.float64)[..., None, :]
    return np.swapaxes(quat_mul(quat_mul(a, eye), quat_conj(a)), -1, -2)


def quat_angle(a, b):
    """Geodesic angle ``2·acos(|⟨a, b⟩|)`` (radians) between unit quaternions."""
    d = np.abs(np.sum(quat_normalize(a) * quat_normalize(b), axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


# -- frame changes ----------------------------------------------------------------------------


def invert_rigid(m):
    """``[Rᵀ | −Rᵀ t]`` of rigid ``[..., 4, 4]`` matrices."""
    m = np.asarray(m, dtype=np.float64)
    r = m[..., :3, :3]
    t = m[..., :3, 3]
    rt = np.swapaxes(r, -1, -2)
    out = np.zeros(m.shape, dtype=np.float64)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, t)
    out[..., 3, 3] = 1.0
    return out


def frame_change(b_from_a, kind: str = "absolute"):
    """``(pos [..., 3, 3], offset [..., 3], quat [..., 4, 4])`` of the change into frame b
    (``FrameChange`` in Rust): ``p ↦ pos·p + offset``, ``q ↦ quat·q``."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    m = np.asarray(b_from_a, dtype=np.float64)
    if m.shape[-2:] != (4, 4):
        raise ValueError(f"expected [..., 4, 4] transforms, got {m.shape}")
    r = m[..., :3, :3]
    q = quat_from_rot(r)
    if kind == "absolute":
        return r, m[..., :3, 3], quat_left_matrix(q)
    return r, np.zeros(m.shape[:-2] + (3,)), quat_conjugation_matrix(q)


def apply_frame_change(actions, change):
    """Applies ``(pos, offset, quat)`` to chunks ``[..., T, 8]`` (broadcast over ``...``)."""
    a = np.asarray(actions, dtype=np.float64)
    if a.shape[-1] != ACTION_DIM or a.ndim < 2:
        raise ValueError(f"chunks must be [..., T, {ACTION_DIM}], got {a.shape}")
    pos, off, quat = change
    lead = np.broadcast_shapes(a.shape[:-2], pos.shape[:-2])
    a = np.broadcast_to(a, lead + a.shape[-2:])
    # Row vectors times transposed maps, as the Rust tensor path does.
    p = a[..., 0:3] @ np.swapaxes(pos, -1, -2) + off[..., None, :]
    q = quat_canonical(a[..., 3:7] @ np.swapaxes(quat, -1, -2))
    return np.concatenate([p, q, a[..., 7:8]], axis=-1)


def robot_to_camera(actions, cam_from_robot, kind: str = "absolute"):
    """Robot-frame chunks ``[..., T, 8]`` → the frame of the camera ``cam_from_robot``
    ``[..., 4, 4]`` (float64 out)."""
    return apply_frame_change(actions, frame_change(cam_from_robot, kind))


def camera_to_robot(actions, cam_from_robot, kind: str = "absolute"):
    """Camera-frame chunks ``[..., T, 8]`` → the robot frame (inverse of
    :func:`robot_to_camera`)."""
    return apply_frame_change(actions, frame_change(invert_rigid(cam_from_robot), kind))


def absolute_to_delta(actions, state):
    """Absolute chunks ``[..., T, 8]`` → deltas: ``Δp_i = p_i − p_{i−1}``,
    ``Δq_i = q_i ⊗ q_{i−1}*`` (normalized, ``w ≥ 0``), gripper absolute; ``p_{−1}, q_{−1}`` from
    the pose state ``[..., 8]`` (``viewbank_train::actions::absolute_to_delta``)."""
    a = np.asarray(actions, dtype=np.float64)
    s = np.asarray(state, dtype=np.float64)
    if s.shape[-1] != ACTION_DIM:
        raise ValueError(f"delta actions need an 8-value pose state, got {s.shape}")
    prev = np.concatenate([s[..., None, :], a[..., :-1, :]], axis=-2)
    dq = quat_canonical(quat_mul(quat_normalize(a[..., 3:7]),
                                 quat_conj(quat_normalize(prev[..., 3:7]))))
    return np.concatenate([a[..., 0:3] - prev[..., 0:3], dq, a[..., 7:8]], axis=-1)


def delta_to_absolute(actions, state):
    """Delta chunks ``[..., T, 8]`` → absolute, integrating from the pose state ``[..., 8]``."""
    d = np.asarray(actions, dtype=np.float64)
    prev = np.asarray(state, dtype=np.float64)
    out = []
    for i in range(d.shape[-2]):
        di = d[..., i, :]
        q = quat_canonical(quat_mul(quat_normalize(di[..., 3:7]), quat_normalize(prev[..., 3:7])))
        a = np.concatenate([prev[..., 0:3] + di[..., 0:3], q, di[..., 7:8]], axis=-1)
        out.append(a)
        prev = a
    return np.stack(out, axis=-2)


def state_to_camera(state, cam_from_robot):
    """An 8-value pose state ``[..., 8]`` seen from a camera: position and quaternion as an
    absolute target, gripper unchanged (``TargetSpec::view_state``)."""
    s = np.asarray(state, dtype=np.float64)
    return robot_to_camera(s[..., None, :], cam_from_robot)[..., 0, :]

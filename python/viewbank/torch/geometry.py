"""Differentiable frame changes of action chunks for torch tensors (``viewbank_train::actions``).

Same conventions and results as :mod:`viewbank.geometry`: chunks ``[..., T, 8]``
(``[x, y, z, qx, qy, qz, qw, g]``), ``cam_from_robot`` ``[..., 4, 4]``. The frame-change
matrices are built once in float64 from ``cam_from_robot`` (a constant: no gradient flows into
it, as in Rust) and cast to the chunk's dtype and device; the chunk side is differentiable.
Sign canonicalization (``w ≥ 0``) multiplies by a constant ±1.
"""

from __future__ import annotations

import numpy as np
import torch

from .. import geometry as _np_geometry

ACTION_DIM = 8
KINDS = _np_geometry.KINDS


def _as_numpy64(m) -> np.ndarray:
    if isinstance(m, torch.Tensor):
        return m.detach().to("cpu", torch.float64).numpy()
    return np.asarray(m, dtype=np.float64)


def frame_change(b_from_a, kind: str, like: torch.Tensor):
    """``(posᵀ, offset, quatᵀ)`` tensors of the change into frame b, in ``like``'s dtype and
    device (transposed, so that row vectors multiply on the left)."""
    pos, off, quat = _np_geometry.frame_change(_as_numpy64(b_from_a), kind)
    cast = lambda x: torch.as_tensor(np.ascontiguousarray(x), dtype=like.dtype,  # noqa: E731
                                     device=like.device)
    return cast(np.swapaxes(pos, -1, -2)), cast(off), cast(np.swapaxes(quat, -1, -2))


def canonicalize_quat(q: torch.Tensor) -> torch.Tensor:
    """``q`` or ``−q`` per quaternion (``[..., 4]`` xyzw) so that ``w ≥ 0``; the sign is a
    constant."""
    sign = torch.where(q[..., 3:4] >= 0, 1.0, -1.0).to(q.dtype).detach()
    return q * sign


def unit_quat(q: torch.Tensor) -> torch.Tensor:
    """``q / max(‖q‖, 1e-12)`` along the last axis."""
    return q / q.square().sum(-1, keepdim=True).sqrt().clamp_min(1e-12)


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a ⊗ b`` (xyzw)."""
    ax, ay, az, aw = a.unbind(-1)
    bx, by, bz, bw = b.unbind(-1)
    return torch.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        dim=-1,
    )


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    return torch.cat([-q[..., :3], q[..., 3:]], dim=-1)


def apply_frame_change(actions: torch.Tensor, change) -> torch.Tensor:
    if actions.shape[-1] != ACTION_DIM or actions.dim() < 2:
        raise ValueError(f"chunks must be [..., T, {ACTION_DIM}], got {tuple(actions.shape)}")
    pos_t, off, quat_t = change
    lead = torch.broadcast_shapes(actions.shape[:-2], pos_t.shape[:-2])
    actions = actions.expand(lead + actions.shape[-2:])
    p = actions[..., 0:3] @ pos_t + off.unsqueeze(-2)
    q = canonicalize_quat(actions[..., 3:7] @ quat_t)
    return torch.cat([p, q, actions[..., 7:8]], dim=-1)


def robot_to_camera(actions: torch.Tensor, cam_from_robot, kind: str = "absolute"):
    """Robot-frame chunks ``[..., T, 8]`` → the camera's frame; differentiable in ``actions``."""
    return apply_frame_change(actions, frame_change(cam_from_robot, kind, actions))


def camera_to_robot(actions: torch.Tensor, cam_from_robot, kind: str = "absolute"):
    """Camera-frame chunks ``[..., T, 8]`` → the robot frame; differentiable in ``actions``."""
    inv = _np_geometry.invert_rigid(_as_numpy64(cam_from_robot))
    return apply_frame_change(actions, frame_change(inv, kind, actions))


def absolute_to_delta(actions: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
    """As :func:`viewbank.geometry.absolute_to_delta`, differentiable."""
    prev = torch.cat([state.unsqueeze(-2), actions[..., :-1, :]], dim=-2)
    dq = canonicalize_quat(quat_mul(unit_quat(actions[..., 3:7]),
                                    quat_conj(unit_quat(prev[..., 3:7]))))
    return torch.cat([actions[..., 0:3] - prev[..., 0:3], dq, actions[..., 7:8]], dim=-1)


def delta_to_absolute(actions: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
    """As :func:`viewbank.geometry.delta_to_absolute`, differentiable."""
    prev = state
    out = []
    for i in range(actions.shape[-2]):
        d = actions[..., i, :]
        q = canonicalize_quat(quat_mul(unit_quat(d[..., 3:7]), unit_quat(prev[..., 3:7])))
        a = torch.cat([prev[..., 0:3] + d[..., 0:3], q, d[..., 7:8]], dim=-1)
        out.append(a)
        prev = a
    return torch.stack(out, dim=-2)

"""Training targets from a bank frame and their normalization, as ``viewbank_train::data``.

``TargetSpec(action_frame, kind, state_frame)`` says how a frame's stored robot-frame absolute
chunk becomes a view's targets: in the observing camera's frame (``"camera"``, OC-VLA) or the
robot's (``"robot"``), as absolute targets or deltas (``kind="delta"``, from the frame's 8-value
pose state). :class:`Normalizer` fits per-dimension ``(x − mean) / std`` over the targets of the
original and all synthesized views of the given frames (std floored at 1e-3), like Rust's
``Normalizer::fit``; its ``to_dict``/``from_dict`` use the layout of a Rust checkpoint's
``normalizer`` (``checkpoint.json``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from . import geometry

FRAMES = ("camera", "robot")
#: Standard deviations below this are raised to it (``data::STD_FLOOR``).
STD_FLOOR = 1e-3
IDENTITY = np.eye(4)


def _check(name, value, allowed):
    if value not in allowed:
        raise ValueError(f"{name} must be one of {allowed}, got {value!r}")


@dataclass(frozen=True)
class TargetSpec:
    """How targets and the state are made (``data::TargetSpec``). ``state_frame=None`` means
    the target frame (Rust's ``--state-frame auto``)."""

    action_frame: str = "camera"
    kind: str = "absolute"
    state_frame: Optional[str] = None

    def __post_init__(self):
        _check("action_frame", self.action_frame, FRAMES)
        _check("kind", self.kind, geometry.KINDS)
        if self.state_frame is None:
            object.__setattr__(self, "state_frame", self.action_frame)
        _check("state_frame", self.state_frame, FRAMES)

    def view_matrix(self, cam_from_robot):
        """The matrix Ψ and the targets use: the view's own for camera-frame targets, the
        identity for robot-frame ones."""
        m = np.asarray(cam_from_robot, dtype=np.float64)
        if self.action_frame == "robot":
            return np.broadcast_to(IDENTITY, m.shape).copy()
        return m

    def check_state(self, state_dim: Optional[int]) -> None:
        if self.state_frame == "camera" and state_dim is not None and state_dim != 8:
            raise ValueError(
                f"a camera-frame state needs an 8-value pose state per frame; the bank has "
                f"{state_dim} values (use state_frame='robot')"
            )
        if self.kind == "delta" and state_dim != 8:
            raise ValueError(f"delta actions need an 8-value pose state; the bank has "
                             f"{'none' if state_dim is None else f'{state_dim} values'}")

    def robot_chunk(self, actions, state=None):
        """The robot-frame chunk in this representation (float64 ``[T, 8]``)."""
        a = np.asarray(actions, dtype=np.float64)
        if self.kind == "absolute":
            return a
        if state is None:
            raise ValueError("delta actions need an 8-value pose state")
        return geometry.absolute_to_delta(a, np.asarray(state, dtype=np.float64))

    def targets(self, robot_chunk, cam_from_robot):
        """The (un-normalized) targets seen from the camera ``cam_from_robot`` (float64)."""
        return geometry.robot_to_camera(robot_chunk, self.view_matrix(cam_from_robot), self.kind)

    def view_state(self, state, cam_from_robot):
        """The state as the policy sees it from that camera (float32, like Rust): unchanged for
        a robot-frame state; an 8-value pose state has its pose mapped into the camera."""
        s = np.asarray(state, dtype=np.float32)
        if self.state_frame == "camera" and s.shape[-1] == 8:
            return geometry.state_to_camera(s.astype(np.float64), cam_from_robot).astype(
                np.float32)
        return s


def frame_targets(bank, i: int, spec: TargetSpec, views: Optional[Sequence[int]] = None):
    """Targets ``[1 + len(views), T, 8]`` (float64) of frame ``i``: the original view first,
    then the synthesized ``views`` (default all K)."""
    state = bank.state(i)
    chunk = spec.robot_chunk(bank.actions(i), state)
    k_all = bank.cam_k_from_robot(i)
    ks = range(bank.views) if views is None else views
    mats = np.stack([bank.cam_from_robot(i)] + [k_all[k] for k in ks])
    return spec.targets(chunk[None], mats)


class Normalizer:
    """Per-dimension ``(x − mean) / std`` of the targets and the state."""

    def __init__(self, action_mean, action_std, state_mean=(), state_std=()):
        self.action_mean = np.asarray(action_mean, dtype=np.float64)
        self.action_std = np.asarray(action_std, dtype=np.float64)
        self.state_mean = np.asarray(state_mean, dtype=np.float64)
        self.state_std = np.asarray(state_std, dtype=np.float64)

    @staticmethod
    def _moments(rows: np.ndarray, dim: int):
        if rows.shape[0] == 0:
            return np.zeros(dim), np.ones(dim)
        n = float(rows.shape[0])
        mean = rows.sum(axis=0) / n
        sq = (rows * rows).sum(axis=0)
        std = np.maximum(np.sqrt(np.maximum(sq / n - mean * mean, 0.0)), STD_FLOOR)
        return mean, std

    @classmethod
    def fit(cls, bank, frames: Optional[Sequence[int]] = None,
            spec: Optional[TargetSpec] = None) -> "Normalizer":
        """Fits over ``frames`` (default all) of ``bank`` (``Normalizer::fit``): targets of the
        original and every synthesized view at valid positions; the state over the same views
        when it is in the camera frame, else once per frame."""
        spec = spec or TargetSpec()
        frames = range(len(bank)) if frames is None else frames
        spec.check_state(bank.state_dim)
        acts, states = [], []
        for i in frames:
            tg = frame_targets(bank, i, spec)  # [1+K, T, 8]
            valid = bank.action_valid(i)
            acts.append(tg[:, valid].reshape(-1, 8))
            s = bank.state(i)
            if s is not None:
                if spec.state_frame == "robot":
                    states.append(s.astype(np.float64)[None])
                else:
                    mats = np.concatenate([bank.cam_from_robot(i)[None], bank.cam_k_from_robot(i)])
                    states.append(spec.view_state(np.broadcast_to(s, (len(mats), len(s))),
                                                  mats).astype(np.float64))
        am, asd = cls._moments(np.concatenate(acts) if acts else np.zeros((0, 8)), 8)
        sd = bank.state_dim or 0
        sm, ssd = cls._moments(np.concatenate(states) if states else np.zeros((0, sd)), sd)
        return cls(am, asd, sm, ssd)

    def normalize(self, a):
        """Normalizes targets ``[..., 8]`` (float64 out)."""
        return (np.asarray(a, dtype=np.float64) - self.action_mean) / self.action_std

    def unnormalize(self, a):
        return np.asarray(a, dtype=np.float64) * self.action_std + self.action_mean

    def normalize_state(self, s):
        """Normalizes a state ``[..., S]``; values past the fitted size pass through."""
        s = np.asarray(s, dtype=np.float64)
        out = s.copy()
        d = min(s.shape[-1], len(self.state_mean))
        out[..., :d] = (s[..., :d] - self.state_mean[:d]) / self.state_std[:d]
        return out

    def to_dict(self) -> dict:
        return {
            "action_mean": self.action_mean.tolist(),
            "action_std": self.action_std.tolist(),
            "state_mean": self.state_mean.tolist(),
            "state_std": self.state_std.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Normalizer":
        """From a Rust checkpoint's ``normalizer`` object (or :meth:`to_dict`)."""
        return cls(d["action_mean"], d["action_std"], d.get("state_mean", ()),
                   d.get("state_std", ()))

    def __repr__(self) -> str:
        return f"Normalizer(action_mean={self.action_mean}, action_std={self.action_std})"

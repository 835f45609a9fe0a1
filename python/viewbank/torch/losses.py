"""The OC-VLA++ objectives for PyTorch (``viewbank_train::objectives``), differentiable, float32
and float64: clean-action recovery for DDPM and flow matching, Ψ (un-normalize and map back to
the robot frame), the smooth-L1 ρ_β, the cross-view action-equivariance loss and the masked
generative MSE. Defaults are the paper's (docs/TRAINING.md)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Optional, Sequence

import numpy as np
import torch

from . import geometry

#: |⟨q, q′⟩| is clipped to [0, 1 − DOT_CLIP_EPS] before acos (finite value and gradient). In
#: float32 the bound rounds to 1 − 2⁻²³, so identical inputs give L_eq = 2⁻¹⁹ with the
#: default weights, not 0 (docs/TRAINING.md).
DOT_CLIP_EPS = 1e-7
DDPM_STEPS = 100
#: τ ~ Beta(1.5, 1) for flow matching.
FLOW_BETA_A = 1.5


@dataclass(frozen=True)
class EquivarianceConfig:
    """λ, β and κ of the equivariance loss (defaults: the paper's)."""

    lambda_p: float = 1.0
    lambda_r: float = 0.2
    lambda_g: float = 0.1
    beta_p: float = 0.01
    beta_r: float = 0.05
    beta_g: float = 1.0
    kappa_p: float = 0.5
    kappa_r: float = 0.5


class EquivarianceTerms(NamedTuple):
    """The λ-weighted averaged components and their sum ``total = p + r + g`` (scalars)."""

    total: torch.Tensor
    p: torch.Tensor
    r: torch.Tensor
    g: torch.Tensor


def smooth_l1(x: torch.Tensor, beta: float) -> torch.Tensor:
    """``0.5·x²/β`` where ``|x| < β``, else ``|x| − 0.5·β`` (``smooth_l1_loss(..., beta,
    reduction='none')`` against 0)."""
    ax = x.abs()
    return torch.where(ax < beta, x * x * (0.5 / beta), ax - 0.5 * beta)


def equivariance_terms(a_robot_orig: torch.Tensor, a_robot_synth: torch.Tensor,
                       valid: torch.Tensor,
                       config: Optional[EquivarianceConfig] = None) -> EquivarianceTerms:
    """:func:`equivariance_loss` with its components."""
    cfg = config or EquivarianceConfig()
    orig = a_robot_orig.detach()
    synth = a_robot_synth
    if orig.shape != synth.shape or synth.dim() != 3 or synth.shape[-1] != 8 \
            or tuple(valid.shape) != tuple(synth.shape[:2]):
        raise ValueError(f"equivariance_loss: chunks {tuple(orig.shape)} and "
                         f"{tuple(synth.shape)} must be [B, T, 8] and valid "
                         f"{tuple(valid.shape)} [B, T]")
    valid = valid.to(synth.dtype)
    dp = smooth_l1(orig[..., 0:3] - synth[..., 0:3], cfg.beta_p).mean(-1).clamp(max=cfg.kappa_p)
    qo = geometry.unit_quat(orig[..., 3:7])
    qs = geometry.unit_quat(synth[..., 3:7])
    dot = (qo * qs).sum(-1).abs().clamp(0.0, 1.0 - DOT_CLIP_EPS)
    theta = 2.0 * torch.acos(dot)
    dr = smooth_l1(theta, cfg.beta_r).clamp(max=cfg.kappa_r)
    dg = smooth_l1(orig[..., 7] - synth[..., 7], cfg.beta_g)
    count = valid.sum().clamp(min=1.0)

    def avg(x, w):
        return (x * valid).sum() / count * w

    p, r, g = avg(dp, cfg.lambda_p), avg(dr, cfg.lambda_r), avg(dg, cfg.lambda_g)
    return EquivarianceTerms(p + r + g, p, r, g)


def equivariance_loss(a_robot_orig: torch.Tensor, a_robot_synth: torch.Tensor,
                      valid: torch.Tensor,
                      config: Optional[EquivarianceConfig] = None) -> torch.Tensor:
    """L_eq over robot-frame, un-normalized chunks ``[B, T, 8]`` with ``valid`` ``[B, T]``
    (0/1 or bool). Quaternions are normalized here. The original branch is detached
    (stop-gradient): gradients reach only ``a_robot_synth``. ``config=None``: the paper's
    weights. Returns a scalar (0 when nothing is valid)."""
    return equivariance_terms(a_robot_orig, a_robot_synth, valid, config).total


def masked_mse(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean over the last axis of ``(pred − target)²``, averaged over valid positions."""
    valid = valid.to(pred.dtype)
    per_pos = (pred - target).square().mean(-1)
    return (per_pos * valid).sum() / valid.sum().clamp(min=1.0)


# -- generators -------------------------------------------------------------------------------


def ddpm_alphas_cumprod(steps: int = DDPM_STEPS, schedule: str = "cosine") -> np.ndarray:
    """ᾱ_t of the DDPM (``schedule::Ddpm::new``): cosine (β_i = min(1 − ᾱ((i+1)/T)/ᾱ(i/T),
    0.999), ᾱ(s) = cos²((s + 0.008)/1.008 · π/2)) or linear (β from 1e-4 to 0.02)."""
    n = max(steps, 1)
    if schedule == "cosine":
        f = lambda s: math.cos((s + 0.008) / 1.008 * (math.pi / 2)) ** 2  # noqa: E731
        betas = [min(1.0 - f((i + 1) / n) / f(i / n), 0.999) for i in range(n)]
    elif schedule == "linear":
        betas = [1e-4 + (i / (n - 1) if n > 1 else 0.0) * (0.02 - 1e-4) for i in range(n)]
    else:
        raise ValueError(f"unknown beta schedule {schedule!r} (cosine, linear)")
    acc, out = 1.0, []
    for b in betas:
        acc *= 1.0 - b
        out.append(acc)
    return np.array(out)


def ddpm_alpha_sigma(t, steps: int = DDPM_STEPS, schedule: str = "cosine"):
    """``(α_t, σ_t) = (√ᾱ_t, √(1 − ᾱ_t))`` for integer timesteps ``t`` (float64 tensors)."""
    ab = torch.as_tensor(ddpm_alphas_cumprod(steps, schedule))
    t = torch.as_tensor(t, dtype=torch.long).clamp(max=len(ab) - 1)
    a = ab[t.cpu()]
    return a.sqrt(), (1.0 - a).sqrt()


def _per_sample(c, x: torch.Tensor) -> torch.Tensor:
    c = torch.as_tensor(c, dtype=x.dtype, device=x.device)
    return c.reshape((-1,) + (1,) * (x.dim() - 1))


def noise_ddpm(a, eps, alpha, sigma):
    """``x_t = α_t A + σ_t ε`` with per-sample ``alpha``, ``sigma`` ``[B]``."""
    return a * _per_sample(alpha, a) + eps * _per_sample(sigma, a)


def recover_clean_ddpm(x_t: torch.Tensor, eps_hat: torch.Tensor, t=None, *, alpha=None,
                       sigma=None, steps: int = DDPM_STEPS, schedule: str = "cosine"):
    """``Â = (x_t − σ_t ε̂) / α_t``; give the timesteps ``t`` ``[B]`` (the paper's 100-step
    cosine schedule unless ``steps``/``schedule`` say otherwise) or ``alpha`` and ``sigma``."""
    if alpha is None or sigma is None:
        if t is None:
            raise ValueError("recover_clean_ddpm needs t or alpha and sigma")
        alpha, sigma = ddpm_alpha_sigma(t, steps, schedule)
    return (x_t - eps_hat * _per_sample(sigma, x_t)) / _per_sample(alpha, x_t)


def noise_flow(a, z, tau):
    """``x_τ = (1 − τ) Z + τ A``; the target velocity is ``U = A − Z``."""
    t = _per_sample(tau, a)
    return z * (1.0 - t) + a * t


def recover_clean_flow(x_t: torch.Tensor, u_hat: torch.Tensor, tau) -> torch.Tensor:
    """``Â = x_τ + (1 − τ) Û`` with per-sample ``tau`` ``[B]``."""
    return x_t + u_hat * (1.0 - _per_sample(tau, x_t))


def flow_tau_from_uniform(u):
    """τ ~ Beta(1.5, 1) by inversion: ``τ = u^(1/1.5)``."""
    return torch.as_tensor(u) ** (1.0 / FLOW_BETA_A)


# -- Ψ ------------------------------------------------------------------------------------------


def _stats(normalizer, x):
    if isinstance(normalizer, (tuple, list)):
        mean, std = normalizer
    else:
        mean, std = normalizer.action_mean, normalizer.action_std
    cast = lambda v: torch.as_tensor(np.asarray(v, dtype=np.float64), dtype=x.dtype,  # noqa
                                     device=x.device)
    return cast(mean), cast(std)


def psi(a_hat: torch.Tensor, cam_from_robot, normalizer, kind: str = "absolute"):
    """Ψ_v: un-normalize (``a·std + mean``), renormalize the quaternion to unit length, map back
    to the robot frame with the view's ``cam_from_robot`` ``[B, 4, 4]`` (pass identities for
    robot-frame targets). ``normalizer``: a :class:`viewbank.Normalizer` or ``(mean, std)``.
    Differentiable in ``a_hat`` ``[B, T, 8]``."""
    mean, std = _stats(normalizer, a_hat)
    un = a_hat * std + mean
    un = torch.cat([un[..., 0:3], geometry.unit_quat(un[..., 3:7]), un[..., 7:8]], dim=-1)
    return geometry.camera_to_robot(un, cam_from_robot, kind)

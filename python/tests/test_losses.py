"""The OC-VLA++ objectives in torch: the equivariance loss's documented properties, the
recoveries, Ψ, in float32 and float64."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from viewbank import Normalizer, geometry
from viewbank.torch import losses as L
from viewbank.torch.losses import EquivarianceConfig, equivariance_loss, equivariance_terms

from test_geometry import random_chunks, random_rigid

DTYPES = [torch.float32, torch.float64]


def chunks(b=6, t=8, seed=0, dtype=torch.float64):
    return torch.tensor(random_chunks(b, t, np.random.default_rng(seed)), dtype=dtype)


def theta_floor(dtype):
    """2·acos of the clip bound 1 − 1e-7 rounded to the dtype."""
    bound = torch.tensor(1.0 - L.DOT_CLIP_EPS, dtype=dtype)
    return 2.0 * torch.acos(bound).item()


@pytest.mark.parametrize("dtype", DTYPES)
def test_identical_inputs_give_only_the_clip_floor(dtype):
    a = chunks(dtype=dtype)
    synth = a.clone().requires_grad_(True)
    valid = torch.ones(a.shape[:2], dtype=dtype)
    terms = equivariance_terms(a, synth, valid)
    assert terms.p.item() == 0 and terms.g.item() == 0
    want = 0.2 * 0.5 * theta_floor(dtype) ** 2 / 0.05
    assert terms.r.item() == pytest.approx(want, rel=1e-4)
    if dtype == torch.float32:
        assert terms.total.item() == pytest.approx(2.0 ** -19, rel=1e-3)  # docs/TRAINING.md
    else:
        assert terms.total.item() < 2e-6
    terms.total.backward()
    assert torch.all(synth.grad == 0)  # the clipped region has zero gradient


@pytest.mark.parametrize("dtype", DTYPES)
def test_gradient_never_reaches_the_original_branch(dtype):
    orig = chunks(seed=1, dtype=dtype).requires_grad_(True)
    synth = chunks(seed=2, dtype=dtype).requires_grad_(True)
    loss = equivariance_loss(orig, synth, torch.ones(orig.shape[:2]))
    loss.backward()
    assert orig.grad is None
    assert synth.grad is not None and synth.grad.abs().sum() > 0
    assert loss.dtype == dtype


def test_capped_by_kappa():
    cfg = EquivarianceConfig()
    orig = chunks(seed=3)
    far = orig.clone()
    far[..., :3] += 10.0  # 10 m away: d_p = κ_p
    # 180° about x composed with each rotation: θ = π, d_R = κ_R.
    far[..., 3:7] = torch.tensor(
        geometry.quat_mul(np.array([1.0, 0.0, 0.0, 0.0]), orig[..., 3:7].numpy()))
    far[..., 7] = orig[..., 7]  # the gripper term has no cap; keep it 0
    valid = torch.ones(orig.shape[:2])
    terms = equivariance_terms(orig, far, valid)
    assert terms.p.item() == pytest.approx(cfg.lambda_p * cfg.kappa_p, rel=1e-12)
    assert terms.r.item() == pytest.approx(cfg.lambda_r * cfg.kappa_r, rel=1e-12)
    assert terms.g.item() == 0
    # Any inputs: p and r never exceed their caps.
    for seed in range(20):
        t = equivariance_terms(chunks(seed=seed), 5 * chunks(seed=seed + 100), valid)
        assert t.p.item() <= cfg.lambda_p * cfg.kappa_p + 1e-12
        assert t.r.item() <= cfg.lambda_r * cfg.kappa_r + 1e-12


def test_matches_a_direct_formula_and_masks():
    """Against a per-position numpy evaluation of docs/TRAINING.md's definition, with a mask and
    non-default weights."""
    cfg = EquivarianceConfig(lambda_p=0.7, lambda_r=0.3, lambda_g=0.2, beta_p=0.05, beta_r=0.1,
                             beta_g=0.5, kappa_p=0.2, kappa_r=0.4)
    orig = chunks(4, 5, seed=7)
    synth = orig + 0.08 * torch.tensor(np.random.default_rng(8).normal(size=orig.shape))
    valid = torch.tensor(np.random.default_rng(9).uniform(size=(4, 5)) > 0.3, dtype=torch.float64)

    def rho(x, beta):
        return 0.5 * x * x / beta if abs(x) < beta else abs(x) - 0.5 * beta

    o, s, v = orig.numpy(), synth.numpy(), valid.numpy()
    total = 0.0
    for b in range(4):
        for i in range(5):
            if not v[b, i]:
                continue
            dp = min(np.mean([rho(o[b, i, j] - s[b, i, j], cfg.beta_p) for j in range(3)]),
                     cfg.kappa_p)
            qo = o[b, i, 3:7] / np.linalg.norm(o[b, i, 3:7])
            qs = s[b, i, 3:7] / np.linalg.norm(s[b, i, 3:7])
            th = 2 * math.acos(min(abs(qo @ qs), 1 - 1e-7))
            dr = min(rho(th, cfg.beta_r), cfg.kappa_r)
            dg = rho(o[b, i, 7] - s[b, i, 7], cfg.beta_g)
            total += cfg.lambda_p * dp + cfg.lambda_r * dr + cfg.lambda_g * dg
    want = total / v.sum()
    got = equivariance_loss(orig, synth, valid, cfg).item()
    assert got == pytest.approx(want, rel=1e-12)
    assert equivariance_loss(orig, synth, torch.zeros(4, 5)).item() == 0.0
    # bool masks work the same
    assert equivariance_loss(orig, synth, valid > 0, cfg).item() == pytest.approx(want, rel=1e-12)


def test_smooth_l1_is_torchs():
    x = torch.linspace(-0.3, 0.3, 61, dtype=torch.float64)
    for beta in (0.01, 0.05, 1.0):
        want = F.smooth_l1_loss(x, torch.zeros_like(x), beta=beta, reduction="none")
        torch.testing.assert_close(L.smooth_l1(x, beta), want, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("dtype", DTYPES)
def test_recoveries_invert_the_forward_processes(dtype):
    a = chunks(dtype=dtype)
    noise = torch.randn(a.shape, dtype=dtype, generator=torch.Generator().manual_seed(0))
    t = torch.tensor([0, 10, 50, 90, 99, 42])
    alpha, sigma = L.ddpm_alpha_sigma(t)
    x = L.noise_ddpm(a, noise, alpha, sigma)
    tol = 1e-9 if dtype == torch.float64 else 5e-3  # 1/α_99 ≈ 2000 amplifies f32 rounding
    torch.testing.assert_close(L.recover_clean_ddpm(x, noise, t), a, rtol=0, atol=tol)
    tau = torch.tensor([0.0, 0.1, 0.5, 0.9, 1.0, 0.3])
    x = L.noise_flow(a, noise, tau)
    torch.testing.assert_close(L.recover_clean_flow(x, a - noise, tau), a, rtol=0,
                               atol=1e-12 if dtype == torch.float64 else 1e-5)
    assert L.recover_clean_flow(x, a - noise, tau).dtype == dtype


def test_ddpm_schedules():
    ab = L.ddpm_alphas_cumprod()
    assert len(ab) == 100 and np.all(np.diff(ab) < 0) and 0 < ab[-1] < 1e-4
    f = lambda s: math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
    assert ab[0] == pytest.approx(f(0.01) / f(0.0), rel=1e-12)
    lin = L.ddpm_alphas_cumprod(schedule="linear")
    assert lin[0] == pytest.approx(1 - 1e-4) and lin[1] == pytest.approx((1 - 1e-4) * (1 - (1e-4 + (0.02 - 1e-4) / 99)))
    assert float(L.flow_tau_from_uniform(0.25)) == pytest.approx(0.25 ** (1 / 1.5))


@pytest.mark.parametrize("dtype", DTYPES)
def test_psi_inverts_normalized_camera_targets(dtype):
    a = random_chunks(5)
    m = random_rigid(5)
    norm = Normalizer(np.linspace(-1, 1, 8), np.linspace(0.1, 2, 8))
    cam = norm.normalize(geometry.robot_to_camera(a, m))
    back = L.psi(torch.tensor(cam, dtype=dtype, requires_grad=True), torch.tensor(m), norm)
    assert back.dtype == dtype
    np.testing.assert_allclose(back.detach().double().numpy()[..., :3], a[..., :3],
                               atol=1e-10 if dtype == torch.float64 else 1e-5)
    back.sum().backward()  # differentiable

"""Frame changes: properties on random cases (numpy and torch), torch = numpy, gradients."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from viewbank import geometry as g
from viewbank.torch import geometry as tg

RNG = np.random.default_rng(20240601)


def random_quat(n, rng=RNG):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def random_rigid(n, rng=RNG):
    m = np.zeros((n, 4, 4))
    m[:, :3, :3] = g.rot_from_quat(random_quat(n, rng))
    m[:, :3, 3] = rng.normal(scale=2.0, size=(n, 3))
    m[:, 3, 3] = 1.0
    return m


def random_chunks(n, t=8, rng=RNG):
    a = np.empty((n, t, 8))
    a[..., :3] = rng.normal(scale=0.5, size=(n, t, 3))
    a[..., 3:7] = random_quat(n * t, rng).reshape(n, t, 4)
    a[..., 7] = rng.uniform(size=(n, t))
    return a


def same_rotation(q1, q2, atol=1e-12):
    return np.allclose(np.abs(np.sum(q1 * q2, axis=-1)), 1.0, atol=atol)


def test_quat_helpers():
    q = random_quat(200)
    r = g.rot_from_quat(q)
    assert np.allclose(r @ np.swapaxes(r, -1, -2), np.eye(3), atol=1e-12)
    back = g.quat_from_rot(r)
    assert np.all(back[..., 3] >= 0) and same_rotation(back, q)
    np.testing.assert_allclose(g.quat_canonical(q), np.where(q[:, 3:] < 0, -q, q))
    a, b = random_quat(50), random_quat(50)
    np.testing.assert_allclose(g.rot_from_quat(g.quat_mul(a, b)),
                               g.rot_from_quat(a) @ g.rot_from_quat(b), atol=1e-12)
    l = g.quat_left_matrix(a)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", l, b), g.quat_mul(a, b), atol=1e-15)
    # 180° about x: the trace ≤ 0 branches.
    np.testing.assert_allclose(g.quat_from_rot(np.diag([1.0, -1.0, -1.0])), [1, 0, 0, 0])
    np.testing.assert_allclose(g.quat_from_rot(np.diag([-1.0, 1.0, -1.0])), [0, 1, 0, 0])
    np.testing.assert_allclose(g.quat_from_rot(np.diag([-1.0, -1.0, 1.0])), [0, 0, 1, 0])


def test_absolute_change_is_the_rigid_transform():
    m, a = random_rigid(64), random_chunks(64)
    c = g.robot_to_camera(a, m)
    np.testing.assert_allclose(c[..., :3], np.einsum("nij,ntj->nti", m[:, :3, :3], a[..., :3])
                               + m[:, None, :3, 3], atol=1e-12)
    np.testing.assert_allclose(g.rot_from_quat(c[..., 3:7]),
                               m[:, None, :3, :3] @ g.rot_from_quat(a[..., 3:7]), atol=1e-12)
    assert np.all(c[..., 6] >= 0)
    np.testing.assert_array_equal(c[..., 7], a[..., 7])


@pytest.mark.parametrize("kind", ["absolute", "delta"])
def test_robot_camera_robot_is_identity(kind):
    m, a = random_rigid(128), random_chunks(128)
    back = g.camera_to_robot(g.robot_to_camera(a, m, kind), m, kind)
    np.testing.assert_allclose(back[..., :3], a[..., :3], atol=1e-12)
    np.testing.assert_allclose(back[..., 3:7], g.quat_canonical(a[..., 3:7]), atol=1e-12)
    np.testing.assert_array_equal(back[..., 7], a[..., 7])
    # Broadcasting: one camera for a batch of chunks.
    one = g.robot_to_camera(a, m[0], kind)
    np.testing.assert_allclose(one, g.robot_to_camera(a, np.broadcast_to(m[0], m.shape), kind))


def test_delta_commutes_with_the_frame_change():
    """robot abs → robot deltas → camera deltas == robot abs → camera abs → camera deltas."""
    m, a = random_rigid(64), random_chunks(64)
    state = random_chunks(64, t=1)[:, 0]
    d_then_c = g.robot_to_camera(g.absolute_to_delta(a, state), m, "delta")
    c_then_d = g.absolute_to_delta(g.robot_to_camera(a, m), g.state_to_camera(state, m))
    np.testing.assert_allclose(d_then_c, c_then_d, atol=1e-12)
    # ΔR_c = R ΔR Rᵀ
    r = m[:, None, :3, :3]
    np.testing.assert_allclose(g.rot_from_quat(d_then_c[..., 3:7]),
                               r @ g.rot_from_quat(g.absolute_to_delta(a, state)[..., 3:7])
                               @ np.swapaxes(r, -1, -2), atol=1e-12)
    back = g.delta_to_absolute(g.absolute_to_delta(a, state), state)
    np.testing.assert_allclose(back[..., :3], a[..., :3], atol=1e-12)
    assert same_rotation(back[..., 3:7], a[..., 3:7])


@pytest.mark.parametrize("kind", ["absolute", "delta"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_torch_matches_numpy(kind, dtype):
    m, a = random_rigid(32), random_chunks(32)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    for np_fn, t_fn in ((g.robot_to_camera, tg.robot_to_camera),
                        (g.camera_to_robot, tg.camera_to_robot)):
        want = np_fn(a, m, kind)
        got = t_fn(torch.tensor(a, dtype=dtype), torch.tensor(m), kind)
        assert got.dtype == dtype
        np.testing.assert_allclose(got.double().numpy(), want, atol=tol)
    state = random_chunks(32, t=1)[:, 0]
    np.testing.assert_allclose(
        tg.absolute_to_delta(torch.tensor(a, dtype=dtype), torch.tensor(state, dtype=dtype))
        .double().numpy(), g.absolute_to_delta(a, state), atol=tol)
    np.testing.assert_allclose(
        tg.delta_to_absolute(torch.tensor(a, dtype=dtype), torch.tensor(state, dtype=dtype))
        .double().numpy(), g.delta_to_absolute(a, state), atol=tol)


@pytest.mark.parametrize("kind", ["absolute", "delta"])
def test_torch_frame_change_is_differentiable(kind):
    m = torch.tensor(random_rigid(3))
    a = torch.tensor(random_chunks(3, t=4), requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: tg.camera_to_robot(x, m, kind), (a,))
    assert torch.autograd.gradcheck(lambda x: tg.robot_to_camera(x, m, kind), (a,))
    out = tg.robot_to_camera(a, m, kind)
    out.sum().backward()
    assert a.grad is not None and torch.isfinite(a.grad).all()


def test_bad_shapes_and_kinds():
    with pytest.raises(ValueError):
        g.robot_to_camera(np.zeros((2, 8, 7)), np.eye(4))
    with pytest.raises(ValueError):
        g.robot_to_camera(np.zeros((2, 8, 8)), np.eye(4), kind="relative")
    with pytest.raises(ValueError):
        g.robot_to_camera(np.zeros((2, 8, 8)), np.eye(3))

"""Parity with viewbank-train (train/examples/parity_reference.rs) on the same bank and seed:
targets and normalization (float64, ≤ 1e-9 relative), states, pairs, and the equivariance loss
through Ψ with its gradient (float32: Ψ ≤ 1e-6, loss terms ≤ 1e-5 relative, gradients ≤ 1e-5
absolute)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import viewbank
from viewbank import Bank, Normalizer, TargetSpec
from viewbank.torch import ViewBankDataset
from viewbank.torch.losses import equivariance_terms, psi

RTOL = 1e-9
ATOL = 1e-12  # for entries that are 0 up to rounding (relative error is meaningless there)


def close(got, want, rtol=RTOL, atol=ATOL, what=""):
    np.testing.assert_allclose(np.asarray(got, dtype=np.float64),
                               np.asarray(want, dtype=np.float64), rtol=rtol, atol=atol,
                               err_msg=what)


@pytest.fixture(scope="module")
def bank(bank_dir):
    return Bank(bank_dir)


def spec_of(ref):
    return TargetSpec(ref["action_frame"], ref["kind"], ref["state_frame"])


@pytest.mark.parametrize("s", [0, 1, 2])
def test_normalizer_matches(parity, bank, s):
    ref = parity["specs"][s]
    norm = Normalizer.fit(bank, parity["split"]["train"], spec_of(ref))
    for key in ("action_mean", "action_std", "state_mean", "state_std"):
        close(getattr(norm, key), ref["normalizer"][key], what=key)


@pytest.mark.parametrize("s", [0, 1, 2])
def test_targets_and_states_match(parity, bank, s):
    ref = parity["specs"][s]
    spec = spec_of(ref)
    norm = Normalizer.from_dict(ref["normalizer"])
    assert len(ref["items"]) == 24
    for it in ref["items"]:
        f, k = it["frame"], it["view"]
        chunk = spec.robot_chunk(bank.actions(f), bank.state(f))
        close(chunk, it["robot_chunk"], what="robot chunk")
        for name, m in (("orig", bank.cam_from_robot(f)), ("synth", bank.cam_k_from_robot(f, k))):
            r = it[name]
            close(spec.view_matrix(m).reshape(16), r["view_matrix"], rtol=0, atol=0)
            targets = spec.targets(chunk, m)
            close(targets, r["targets"], what=f"{name} targets frame {f} view {k}")
            close(norm.normalize(targets), r["normalized"], what="normalized")
            np.testing.assert_array_equal(norm.normalize(targets).astype(np.float32),
                                          np.asarray(r["normalized_f32"], dtype=np.float32))
            state = spec.view_state(bank.state(f), m)
            np.testing.assert_array_equal(state, np.asarray(r["state"], dtype=np.float32))
            np.testing.assert_array_equal(
                norm.normalize_state(state).astype(np.float32),
                np.asarray(r["state_normalized_f32"], dtype=np.float32))
        np.testing.assert_array_equal(bank.action_valid(f), np.asarray(it["valid"]) > 0)


def test_dataset_items_match_rust_batches(parity, bank):
    """ViewBankDataset over the training split with a fitted normalizer, float64, in the
    sampler's order: the Rust loader's pairs, targets and states."""
    ref = parity["specs"][0]
    train = parity["split"]["train"]
    ds = ViewBankDataset(bank, frames=train, seed=parity["seed"], normalizer="fit",
                         dtype=torch.float64)
    n = len(train)
    for pos, it in enumerate(ref["items"]):
        epoch, j = divmod(pos, n)
        i = ds.order(epoch)[j]
        assert ds.frames[i] == it["frame"]
        item = ds[(epoch, i)]
        assert int(item["observation.synth.view_index"]) == it["view"]
        close(item["action"].numpy(), it["orig"]["normalized"], what="action")
        close(item["action.synth"].numpy(), it["synth"]["normalized"], what="action.synth")
        close(item["observation.state"].numpy(), it["orig"]["state_normalized_f32"], rtol=1e-6,
              atol=1e-6)
        np.testing.assert_array_equal(item["observation.synth.cam_from_robot"].numpy(),
                                      bank.cam_k_from_robot(it["frame"], it["view"]))


@pytest.mark.parametrize("which", [0, 1])
def test_equivariance_loss_and_gradient_match(parity, which):
    ref = parity["equivariance"][which]
    dtype = {"f32": torch.float32, "f64": torch.float64}[ref["dtype"]]
    norm = Normalizer.from_dict(ref["normalizer"])
    pred_c = torch.tensor(ref["pred_c"], dtype=dtype, requires_grad=True)
    pred_s = torch.tensor(ref["pred_s"], dtype=dtype, requires_grad=True)
    b, t, _ = pred_c.shape
    m_c = np.asarray(ref["cam_from_robot_c"]).reshape(b, 4, 4)
    m_s = np.asarray(ref["cam_from_robot_s"]).reshape(b, 4, 4)
    valid = torch.tensor(ref["valid"], dtype=dtype).reshape(b, t)
    assert 0 < valid.sum() < valid.numel()  # some positions are masked
    robot_c, robot_s = psi(pred_c, m_c, norm), psi(pred_s, m_s, norm)
    tol = 1e-6 if dtype == torch.float32 else 1e-12
    close(robot_c.detach().numpy(), ref["robot_c"], rtol=tol, atol=tol, what="psi orig")
    close(robot_s.detach().numpy(), ref["robot_s"], rtol=tol, atol=tol, what="psi synth")
    # The loss on Rust's Ψ outputs: value and every term.
    rc_rust = torch.tensor(ref["robot_c"], dtype=dtype)
    rs_rust = torch.tensor(ref["robot_s"], dtype=dtype)
    iso = equivariance_terms(rc_rust, rs_rust, valid)
    # A loss term is a float32 mean over the masked positions: torch and candle sum in different
    # orders (and SIMD widths differ between CPUs), so the bound is N·ε (ε = 6e-8, N ≈ 100
    # terms) ≈ 1e-5, not Ψ's 1e-6; seen: 1.85e-6 on an AMD EPYC. A wrong formula is off by ≫ 1e-3.
    sum_tol = 1e-5 if dtype == torch.float32 else 1e-12
    # The rotation term also goes through acos, whose float32 implementations (torch's
    # vectorized one, Rust's libm) differ by an ulp that θ = 2·acos(dot) amplifies near 0
    # (below): 1.3e-5 relative seen on the same Ψ outputs.
    for key, value in (("loss", iso.total), ("p", iso.p), ("r", iso.r), ("g", iso.g)):
        rtol = 10 * sum_tol if key == "r" else sum_tol
        close(value.item(), ref[key], rtol=rtol, atol=0, what=key)
    # End to end through Python's Ψ. In float32 θ = 2·acos(dot) is ill-conditioned for small
    # angles (dθ ≈ 2·δ/θ for a one-ulp change δ of the dot product), so the rotation term alone
    # moves by a few 1e-6 relative when Ψ's matmuls round differently from candle's; the total
    # stays within the sums' bound above (5.6e-7 seen), the other terms too.
    terms = equivariance_terms(robot_c, robot_s, valid)
    for key in ("p", "g"):
        close(getattr(terms, key).item(), ref[key], rtol=sum_tol, atol=0, what=key)
    close(terms.r.item(), ref["r"], rtol=10 * sum_tol, atol=0, what="r")
    close(terms.total.item(), ref["loss"], rtol=sum_tol, atol=0, what="loss")
    assert ref["loss"] > 0.01  # a real value, with capped and uncapped terms
    terms.total.backward()
    assert pred_c.grad is None  # stop-gradient on the original branch
    assert not np.any(ref["grad_c"])
    grad_tol = 1e-5 if dtype == torch.float32 else 1e-10
    close(pred_s.grad.numpy(), ref["grad_s"], rtol=0, atol=grad_tol, what="grad")
    assert np.abs(ref["grad_s"]).max() > 1e-3  # a gradient that the comparison can miss

"""The Rust trainer's randomness, reimplemented: ChaCha against RFC 7539 / rand_chacha's test
vectors and against raw words from the Rust reference; the sampler's pairs against Rust's."""

from __future__ import annotations

import pytest

import viewbank
from viewbank import rng, sampler


def test_chacha20_rfc_vectors():
    # rand_chacha's `test_chacha_true_values_a` (zero key, zero nonce, ChaCha20).
    r = rng.ChaChaRng(bytes(32), rounds=20)
    words = [r.next_u32() for _ in range(32)]
    assert words[:4] == [0xADE0B876, 0x903DF1A0, 0xE56A5D40, 0x28BD8653]
    assert words[12:16] == [0xF4B8436A, 0x1CA11815, 0x69B687C3, 0x8665EEB2]
    assert words[16:20] == [0xBEE7079F, 0x7A385155, 0x7C97BA98, 0x0D082D73]  # block 1


def test_chacha8_words_and_draws_match_rust(parity):
    for case in parity["chacha8"]:
        state = int(case["state"])
        r = rng.ChaChaRng.seed_from_u64(state)
        assert [r.next_u32() for _ in range(len(case["u32"]))] == case["u32"], state
        r = rng.ChaChaRng.seed_from_u64(state)
        assert [r.random_f64() for _ in range(len(case["f64"]))] == case["f64"], state
        r = rng.ChaChaRng.seed_from_u64(state)
        ns = [1, 2, 3, 7, 10, 1000, 3_000_000_000]
        assert [r.random_range(n) for n in ns] == case["ranges"], state


def test_sampler_batches_match_rust(parity):
    """Same pairing from the same seed: every batch of three Rust samplers (several epochs)."""
    assert len(parity["samplers"]) == 3
    for ref in parity["samplers"]:
        s = viewbank.Sampler(ref["frames"], ref["batch"], parity["views"], ref["seed"])
        got = [[list(it) for it in s.batch(b)] for b in range(len(ref["batches"]))]
        assert got == ref["batches"], ref["seed"]
        # More than one view and every frame appear (the comparison is not vacuous).
        flat = [tuple(it) for b in got for it in b]
        assert len({v for _, v in flat}) > 1 and {f for f, _ in flat} == set(ref["frames"])


def test_split_matches_rust(parity, bank_dir):
    train, held = viewbank.split(viewbank.Bank(bank_dir), parity["split"]["holdout"])
    assert (train, held) == (parity["split"]["train"], parity["split"]["heldout"])


def test_sampler_properties():
    s = viewbank.Sampler(list(range(10, 17)), 3, 10, 42)
    first_epoch = [s.item(n)[0] for n in range(7)]
    assert sorted(first_epoch) == list(range(10, 17))
    assert s.batch(4) == viewbank.Sampler(list(range(10, 17)), 3, 10, 42).batch(4)
    assert s.batch(0) != viewbank.Sampler(list(range(10, 17)), 3, 10, 43).batch(0)
    assert s.steps_per_epoch() == 3
    assert sampler.permutation([5], 0, 0) == [5]
    with pytest.raises(ValueError):
        viewbank.Sampler([], 1, 1)

"""The seeded pair sampler of ``viewbank_train::sampler``, reimplemented exactly.

Item ``n`` of the stream belongs to epoch ``e = n // N`` (N training frames) and is entry
``n % N`` of that epoch's permutation (Fisher–Yates driven by stream ``(seed, PERMUTATION, e)``);
its synthesized view is ``random_range(0..K)`` of stream ``(seed, VIEW, n)``. Batch ``b`` holds
items ``b·B .. (b+1)·B``. Same seed, same pairs — in Rust and here.
"""

from __future__ import annotations

from typing import List, Sequence, Tuple

from . import rng as _rng


def permutation(items: Sequence[int], seed: int, epoch: int) -> List[int]:
    """Epoch ``epoch``'s permutation of ``items`` (``Sampler::permutation`` in Rust)."""
    p = list(items)
    r = _rng.rng_for(seed, _rng.PERMUTATION, epoch)
    for i in range(len(p) - 1, 0, -1):
        j = r.random_range_inclusive(i)
        p[i], p[j] = p[j], p[i]
    return p


def view_for_item(seed: int, n: int, views: int) -> int:
    """The synthesized view of stream item ``n`` (``rng_for(seed, VIEW, n).random_range(0..K)``)."""
    return _rng.rng_for(seed, _rng.VIEW, n).random_range(views)


class Sampler:
    """``viewbank_train::sampler::Sampler``: ``frames`` (bank indices), ``batch`` items per batch,
    ``views`` synthesized views per frame, ``seed``."""

    def __init__(self, frames: Sequence[int], batch: int, views: int, seed: int = 0):
        if len(frames) == 0:
            raise ValueError("no training frames")
        if batch < 1 or views < 1:
            raise ValueError(f"batch ({batch}) and views ({views}) must be at least 1")
        self.frames = list(frames)
        self.batch_size = batch
        self.views = views
        self.seed = seed
        self._epoch = None
        self._perm: List[int] = []

    def steps_per_epoch(self) -> int:
        return -(-len(self.frames) // self.batch_size)

    def permutation(self, epoch: int) -> List[int]:
        if self._epoch != epoch:
            self._perm = permutation(self.frames, self.seed, epoch)
            self._epoch = epoch
        return self._perm

    def item(self, n: int) -> Tuple[int, int]:
        """Stream item ``n`` as ``(frame, view)``."""
        n_frames = len(self.frames)
        frame = self.permutation(n // n_frames)[n % n_frames]
        return frame, view_for_item(self.seed, n, self.views)

    def batch(self, b: int) -> List[Tuple[int, int]]:
        """The items ``(frame, view)`` of batch ``b``."""
        return [self.item(b * self.batch_size + j) for j in range(self.batch_size)]

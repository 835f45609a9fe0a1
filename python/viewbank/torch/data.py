"""PyTorch datasets over a bank: pairs of the original view and one synthesized view.

:class:`ViewBankDataset` is map-style: item ``i`` is frame ``frames[i]`` with the synthesized view
the Rust sampler pairs it with in the current epoch (see :mod:`viewbank.sampler`): with ``N``
frames, frame ``i`` sits at position ``j`` of epoch ``e``'s permutation, and its view is drawn
from stream ``(seed, VIEW, e·N + j)`` — reproducible, different every epoch
(:meth:`ViewBankDataset.set_epoch`), the same pairs as ``viewbank-train`` with that seed and
those frames. :class:`ViewBankSampler` yields the Rust order of an epoch. :class:`ViewBankIterable`
splits by shard over ``torch.distributed`` ranks and DataLoader workers.

Keys follow LeRobot's naming; docs/PYTHON.md lists them with shapes, dtypes and frames.
"""

from __future__ import annotations

from typing import Any, Callable, Dict, List, Optional, Sequence, Union

import numpy as np
import torch
import torch.utils.data

from .. import sampler as _sampler
from ..bank import Bank
from ..targets import Normalizer, TargetSpec


def _image(hwc: np.ndarray) -> torch.Tensor:
    """RGB8 ``[H, W, 3]`` → float32 ``[3, H, W]`` in [0, 1] (as the Rust loader's ``push_chw``)."""
    return torch.from_numpy(np.ascontiguousarray(hwc)).permute(2, 0, 1).to(torch.float32) / 255.0


class ViewBankDataset(torch.utils.data.Dataset):
    """Map-style dataset of (original view, synthesized view) pairs.

    Args:
        bank: a :class:`viewbank.Bank` or a bank directory.
        pairs: with False, items hold the original view only (no ``*.synth`` keys).
        action_frame: ``"camera"`` (targets in the observing camera's frame, OC-VLA) or
            ``"robot"``.
        state_frame: ``"camera"``, ``"robot"`` or None (= ``action_frame``, Rust's ``auto``).
        kind: ``"absolute"`` or ``"delta"`` targets (delta needs an 8-value pose state).
        seed: the sampler seed (``viewbank-train --seed``).
        transform: called on each item dict; returns the dict to use.
        frames: bank indices to serve (default all; Rust trains on ``viewbank.split(bank)[0]``).
        normalizer: None (raw targets and state), ``"fit"`` (fit over ``frames`` as Rust does)
            or a :class:`viewbank.Normalizer`.
        camera: the name in ``observation.images.<camera>`` (banks store no camera names).
        dtype: dtype of ``action``, ``action.synth`` and ``observation.state*``.
    """

    def __init__(self, bank: Union[Bank, str], *, pairs: bool = True,
                 action_frame: str = "camera", state_frame: Optional[str] = None,
                 kind: str = "absolute", seed: int = 0,
                 transform: Optional[Callable[[Dict[str, Any]], Dict[str, Any]]] = None,
                 frames: Optional[Sequence[int]] = None,
                 normalizer: Union[None, str, Normalizer] = None, camera: str = "cam",
                 dtype: torch.dtype = torch.float32):
        self.bank = bank if isinstance(bank, Bank) else Bank(bank)
        if self.bank.horizon is None:
            raise ValueError(f"{self.bank.path}: the bank has no `actions` to train on")
        if self.bank.action_dim != 8:
            raise ValueError(f"actions must be [T, 8], the bank's are [T, {self.bank.action_dim}]")
        self.spec = TargetSpec(action_frame, kind, state_frame)
        self.spec.check_state(self.bank.state_dim)
        self.pairs = pairs
        self.seed = int(seed)
        self.transform = transform
        self.frames: List[int] = list(range(len(self.bank)) if frames is None else frames)
        if not self.frames:
            raise ValueError("no frames")
        if len(set(self.frames)) != len(self.frames):
            raise ValueError("frames must be distinct")
        for f in self.frames:
            self.bank._index(f)
        if isinstance(normalizer, str):
            if normalizer != "fit":
                raise ValueError("normalizer must be None, 'fit' or a Normalizer")
            normalizer = Normalizer.fit(self.bank, self.frames, self.spec)
        self.normalizer: Optional[Normalizer] = normalizer
        self.camera = camera
        self.dtype = dtype
        self.epoch = 0
        groups = self.bank.groups()
        names = {g: n for n, g in enumerate(sorted(set(groups)))}
        self._episode_index = [names[g] for g in groups]
        self._cache_epoch: Optional[int] = None
        self._perm: List[int] = []
        self._inv: List[int] = []

    # -- epochs and pairs -------------------------------------------------------------------------

    def set_epoch(self, epoch: int) -> None:
        """Selects the epoch whose pairs ``dataset[i]`` returns (call it before each epoch; with
        ``persistent_workers=True`` use :class:`ViewBankSampler` instead, which passes it)."""
        self.epoch = int(epoch)

    def _epoch_perm(self, epoch: int):
        if self._cache_epoch != epoch:
            self._perm = _sampler.permutation(range(len(self.frames)), self.seed, epoch)
            inv = [0] * len(self._perm)
            for j, i in enumerate(self._perm):
                inv[i] = j
            self._inv = inv
            self._cache_epoch = epoch
        return self._perm, self._inv

    def order(self, epoch: Optional[int] = None) -> List[int]:
        """Dataset indices in the Rust sampler's order for ``epoch`` (default the current)."""
        return list(self._epoch_perm(self.epoch if epoch is None else epoch)[0])

    def view_for(self, i: int, epoch: Optional[int] = None) -> int:
        """The synthesized view paired with item ``i`` in ``epoch``."""
        e = self.epoch if epoch is None else int(epoch)
        _, inv = self._epoch_perm(e)
        n = e * len(self.frames) + inv[i]
        return _sampler.view_for_item(self.seed, n, self.bank.views)

    def pairs_for_epoch(self, epoch: Optional[int] = None) -> List[tuple]:
        """``(bank frame, view)`` of every item in the Rust order of ``epoch`` — the first N items
        of ``viewbank_train::sampler::Sampler`` over the same frames and seed."""
        e = self.epoch if epoch is None else int(epoch)
        perm, _ = self._epoch_perm(e)
        n0 = e * len(self.frames)
        return [(self.frames[i], _sampler.view_for_item(self.seed, n0 + j, self.bank.views))
                for j, i in enumerate(perm)]

    # -- items ------------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, key) -> Dict[str, Any]:
        if isinstance(key, tuple):
            epoch, i = key
        else:
            epoch, i = self.epoch, key
        i = int(i)
        if i < 0:
            i += len(self.frames)
        if not 0 <= i < len(self.frames):
            raise IndexError(f"item {key} out of range for {len(self.frames)} items")
        item = self.item(i, epoch)
        return self.transform(item) if self.transform is not None else item

    def _tensor(self, x) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x, dtype=np.float64), dtype=self.dtype)

    def _targets(self, chunk, m):
        t = self.spec.targets(chunk, m)
        return self.normalizer.normalize(t) if self.normalizer is not None else t

    def _state(self, s, m):
        v = self.spec.view_state(s, m)
        return self.normalizer.normalize_state(v) if self.normalizer is not None else v

    def item(self, i: int, epoch: Optional[int] = None) -> Dict[str, Any]:
        """Item ``i`` of ``epoch`` (without ``transform``)."""
        bank, f, cam = self.bank, self.frames[i], self.camera
        state = bank.state(f)
        chunk = self.spec.robot_chunk(bank.actions(f), state)
        m_c = bank.cam_from_robot(f)
        valid = bank.action_valid(f)
        out: Dict[str, Any] = {
            f"observation.images.{cam}": _image(bank.read(f, "source_image")),
            "observation.cam_from_robot": torch.from_numpy(m_c),
            "observation.intrinsics": torch.from_numpy(bank.read(f, "intrinsics")),
            "action": self._tensor(self._targets(chunk, m_c)),
            "action_is_pad": torch.from_numpy(~valid),
            "episode_index": torch.tensor(self._episode_index[f], dtype=torch.int64),
            "frame_index": torch.from_numpy(np.asarray(bank.read(f, "frame_index"))),
            "index": torch.tensor(f, dtype=torch.int64),
            "frame_id": bank.frame_ids[f],
        }
        if state is not None:
            out["observation.state"] = self._tensor(self._state(state, m_c))
        if bank.has_instructions:
            out["task"] = bank.instructions[f] or ""
        if self.pairs:
            k = self.view_for(i, epoch)
            m_s = bank.cam_k_from_robot(f, k)
            out[f"observation.images.{cam}.synth"] = _image(bank.read(f, "views", view=k))
            out[f"observation.images.{cam}.synth_mask"] = torch.from_numpy(
                np.ascontiguousarray(bank.read(f, "masks", view=k)))
            out["observation.synth.cam_from_robot"] = torch.from_numpy(m_s)
            out["observation.synth.view_index"] = torch.tensor(k, dtype=torch.int64)
            out["action.synth"] = self._tensor(self._targets(chunk, m_s))
            if state is not None:
                out["observation.state.synth"] = self._tensor(self._state(state, m_s))
        return out


class ViewBankSampler(torch.utils.data.Sampler):
    """Yields ``(epoch, i)`` keys of a :class:`ViewBankDataset` in the Rust sampler's order of
    the epoch (``shuffle=True``) or in index order. The epoch travels with each key, so pairs
    are right with ``persistent_workers=True`` too. Call :meth:`set_epoch` before each epoch."""

    def __init__(self, dataset: ViewBankDataset, shuffle: bool = True, epoch: int = 0):
        self.dataset = dataset
        self.shuffle = shuffle
        self.epoch = int(epoch)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.dataset)

    def __iter__(self):
        order = self.dataset.order(self.epoch) if self.shuffle else range(len(self.dataset))
        for i in order:
            yield (self.epoch, i)


def _rank_world(rank, world_size):
    if rank is not None and world_size is not None:
        return int(rank), int(world_size)
    import torch.distributed as dist  # noqa: PLC0415

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


class ViewBankIterable(torch.utils.data.IterableDataset):
    """Iterable pairs, split by shard: with R ranks (``torch.distributed``, or ``rank`` and
    ``world_size``) and W DataLoader workers, worker w of rank r reads the shards
    ``s ≡ r·W + w (mod R·W)`` — each shard is opened by one reader only. Items and pairs are
    those of :class:`ViewBankDataset` with the same arguments (same seed, same pairs); with
    ``shuffle=True`` each reader yields its frames in the epoch's Rust order. Fewer shards than
    readers leave some readers idle. Takes every :class:`ViewBankDataset` keyword argument."""

    def __init__(self, bank: Union[Bank, str], *, shuffle: bool = True,
                 rank: Optional[int] = None, world_size: Optional[int] = None, **kwargs):
        self.dataset = ViewBankDataset(bank, **kwargs)
        self.shuffle = shuffle
        self.rank, self.world_size = rank, world_size
        self.epoch = 0

    @property
    def bank(self) -> Bank:
        return self.dataset.bank

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def reader_items(self, slot: int, readers: int) -> List[int]:
        """Dataset indices reader ``slot`` of ``readers`` yields this epoch, in order."""
        ds = self.dataset
        mine = set()
        for s in range(ds.bank.num_shards):
            if s % readers == slot:
                mine.update(ds.bank.shard_frames(s))
        order = ds.order(self.epoch) if self.shuffle else range(len(ds))
        return [i for i in order if ds.frames[i] in mine]

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        wid, nw = (info.id, info.num_workers) if info is not None else (0, 1)
        rank, world = _rank_world(self.rank, self.world_size)
        for i in self.reader_items(rank * nw + wid, world * nw):
            yield self.dataset[(self.epoch, i)]

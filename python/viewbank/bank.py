"""Reading a view bank (``docs/FORMAT.md``): ``index.json`` plus sharded safetensors.

Frames are read lazily: ``bank[i]`` reads only frame ``i``'s bytes of each tensor through
``safetensors.safe_open(..., framework="np").get_slice(...)``. Shard handles are opened on first
use in each process and are not part of the pickled state, so a :class:`Bank` can be sent to
DataLoader workers (fork or spawn).
"""

from __future__ import annotations

import collections
import hashlib
import json
import os
import struct
from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional, Sequence

import numpy as np

from .errors import (
    BankError,
    ConfigMismatchError,
    DigestMismatchError,
    DigestUnavailableError,
    FormatVersionError,
    FrameIndexError,
    InvalidIndexError,
    MissingShardError,
    ShardFormatError,
    ShardSizeError,
)

#: The bank format this package reads.
FORMAT = "viewbank/1"
INDEX_FILE = "index.json"
#: Digest algorithms ``verify=True`` knows, by their index.json key.
DIGEST_KEYS = ("sha256", "blake3")

_DTYPES = {
    "U8": np.uint8,
    "BOOL": np.bool_,
    "F32": np.float32,
    "F64": np.float64,
    "I64": np.int64,
    "I32": np.int32,
    "F16": np.float16,
    "U16": np.uint16,
    "I16": np.int16,
    "I8": np.int8,
    "U32": np.uint32,
    "U64": np.uint64,
}

#: Keys ``bank[i]`` adds to the tensors: the frame's metadata (see docs/PYTHON.md).
META_KEYS = ("frame_id", "episode", "instruction")

_MAX_OPEN_SHARDS = 64


def _required_tensors(f: int, k: int, h: int, w: int) -> Dict[str, tuple]:
    return {
        "views": ("U8", (f, k, h, w, 3)),
        "masks": ("BOOL", (f, k, h, w)),
        "source_image": ("U8", (f, h, w, 3)),
        "cam_from_robot": ("F64", (f, 4, 4)),
        "cam_k_from_cam": ("F64", (f, k, 4, 4)),
        "cam_k_from_robot": ("F64", (f, k, 4, 4)),
        "intrinsics": ("F64", (f, 3, 3)),
        "frame_index": ("I64", (f,)),
        "coverage": ("F32", (f, k)),
    }


def read_header(path: Path) -> dict:
    """The JSON header of a safetensors file (tensors and ``__metadata__``)."""
    try:
        with open(path, "rb") as fh:
            raw = fh.read(8)
            if len(raw) != 8:
                raise ShardFormatError("not a safetensors file (shorter than 8 bytes)", path)
            (n,) = struct.unpack("<Q", raw)
            if n > 100_000_000:
                raise ShardFormatError(f"header of {n} bytes is implausible", path)
            text = fh.read(n)
        if len(text) != n:
            raise ShardFormatError("truncated header", path)
        header = json.loads(text)
    except FileNotFoundError as e:
        raise MissingShardError("shard file is missing", path) from e
    except (ValueError, UnicodeDecodeError) as e:
        raise ShardFormatError(f"header is not JSON ({e})", path) from e
    if not isinstance(header, dict):
        raise ShardFormatError("header is not a JSON object", path)
    return header


def file_digest(path: Path, algorithm: str) -> str:
    """Hex digest of a file with ``sha256`` or ``blake3`` (the latter needs the ``blake3``
    package; imported on first use)."""
    if algorithm == "sha256":
        h = hashlib.sha256()
    elif algorithm == "blake3":
        try:
            import blake3  # noqa: PLC0415 (optional dependency, imported lazily)
        except ImportError as e:
            raise DigestUnavailableError(
                "the index names a blake3 digest but the `blake3` package is not installed "
                "(pip install 'viewbank[blake3]')",
                path,
            ) from e
        h = blake3.blake3()
    else:
        raise ValueError(f"unknown digest algorithm {algorithm!r}")
    with open(path, "rb") as fh:
        while True:
            chunk = fh.read(1 << 20)
            if not chunk:
                break
            h.update(chunk)
    return h.hexdigest()


class _Shard:
    __slots__ = ("file", "path", "frames", "tensors", "metadata", "frame_ids", "episodes",
                 "instructions", "failed")

    def __init__(self, **kw):
        for k, v in kw.items():
            setattr(self, k, v)


class Bank:
    """An open view bank.

    ``Bank(path, verify=False)`` reads ``index.json`` and every shard's header and checks the
    format version (``viewbank/1``), that each shard exists with the index's size, that its
    ``config`` metadata equals the index's, and every tensor's dtype and shape. With
    ``verify=True`` it also hashes every shard and compares each digest the index lists
    (``sha256`` and/or ``blake3``). Failures raise a subclass of :class:`viewbank.BankError`.
    """

    def __init__(self, path, verify: bool = False):
        self.path = Path(path)
        index_path = self.path / INDEX_FILE
        try:
            text = index_path.read_text()
        except FileNotFoundError as e:
            raise InvalidIndexError("no index.json (is this a bank directory?)", index_path) from e
        try:
            index = json.loads(text)
        except ValueError as e:
            raise InvalidIndexError(f"not JSON ({e})", index_path) from e
        if not isinstance(index, dict):
            raise InvalidIndexError("not a JSON object", index_path)
        fmt = index.get("format")
        if fmt != FORMAT:
            raise FormatVersionError(f"format {fmt!r}, this reader reads {FORMAT!r}", index_path)
        for key in ("config", "views", "width", "height", "shards"):
            if key not in index:
                raise InvalidIndexError(f"missing key {key!r}", index_path)
        if not isinstance(index["config"], dict):
            raise InvalidIndexError("`config` is not an object", index_path)
        if index["config"].get("format") != FORMAT:
            raise FormatVersionError(
                f"config format {index['config'].get('format')!r}, expected {FORMAT!r}", index_path
            )
        self.index: Dict[str, Any] = index
        self.config: Dict[str, Any] = index["config"]
        self.views: int = int(index["views"])
        self.height: int = int(index["height"])
        self.width: int = int(index["width"])
        #: Failed frames (``{"id", "frame_index", "reason"}``), from index.json.
        self.failures: List[dict] = list(index.get("failed", []))
        #: Coverage statistics over all views (``mean``, ``min``, ``p5``), from index.json.
        self.coverage: Dict[str, float] = dict(index.get("coverage", {}))
        self.manifest_frames: Optional[int] = index.get("manifest_frames")

        self._shards: List[_Shard] = []
        self._locs: List[tuple] = []
        self.frame_ids: List[str] = []
        self.episodes: List[Optional[str]] = []
        self.instructions: List[Optional[str]] = []
        self.has_episodes = False
        self.has_instructions = False
        self.tensor_specs: Dict[str, tuple] = {}
        for s, entry in enumerate(index["shards"]):
            self._shards.append(self._open_shard(s, entry, verify))
        self._handles: "collections.OrderedDict[int, Any]" = collections.OrderedDict()
        self._pid = os.getpid()
        self._frame_ids_set = None

    # -- opening -------------------------------------------------------------------------------

    def _open_shard(self, s: int, entry: dict, verify: bool) -> _Shard:
        index_path = self.path / INDEX_FILE
        try:
            file, frames, nbytes = entry["file"], int(entry["frames"]), int(entry["bytes"])
        except (KeyError, TypeError, ValueError) as e:
            raise InvalidIndexError(f"shard entry {s} lacks file/frames/bytes ({e})", index_path)
        if Path(file).name != file:
            raise InvalidIndexError(f"shard file {file!r} is not a plain file name", index_path)
        path = self.path / file
        try:
            actual = path.stat().st_size
        except FileNotFoundError as e:
            raise MissingShardError("shard named by index.json does not exist", path) from e
        if actual != nbytes:
            raise ShardSizeError(f"{actual} bytes, index.json says {nbytes}", path)
        if verify:
            known = [k for k in DIGEST_KEYS if k in entry]
            if not known:
                raise DigestUnavailableError(
                    f"shard entry has no digest ({' or '.join(DIGEST_KEYS)})", index_path
                )
            for algo in known:
                got = file_digest(path, algo)
                if got != str(entry[algo]).lower():
                    raise DigestMismatchError(f"{algo} {got}, index.json says {entry[algo]}", path)
        header = read_header(path)
        meta = header.pop("__metadata__", None) or {}
        fmt = meta.get("format")
        if fmt != FORMAT:
            raise FormatVersionError(f"shard format {fmt!r}, expected {FORMAT!r}", path)
        try:
            shard_config = json.loads(meta.get("config", "null"))
        except ValueError as e:
            raise ShardFormatError(f"config metadata is not JSON ({e})", path) from e
        if shard_config != self.config:
            raise ConfigMismatchError("the shard's config differs from index.json's", path)

        def meta_list(key, required):
            if key not in meta:
                if required:
                    raise ShardFormatError(f"metadata lacks {key!r}", path)
                return None
            try:
                v = json.loads(meta[key])
            except ValueError as e:
                raise ShardFormatError(f"metadata {key!r} is not JSON ({e})", path) from e
            if not isinstance(v, list):
                raise ShardFormatError(f"metadata {key!r} is not a list", path)
            return v

        ids = meta_list("frame_ids", True)
        eps = meta_list("episodes", False)
        ins = meta_list("instructions", False)
        failed = meta_list("failed", False) or []
        if len(ids) != frames:
            raise ShardFormatError(f"{len(ids)} frame ids for {frames} frames", path)
        for key, v in (("episodes", eps), ("instructions", ins)):
            if v is not None and len(v) != frames:
                raise ShardFormatError(f"{len(v)} {key} for {frames} frames", path)

        tensors = {}
        for name, info in header.items():
            try:
                dtype, shape = info["dtype"], tuple(int(d) for d in info["shape"])
            except (KeyError, TypeError, ValueError) as e:
                raise ShardFormatError(f"tensor {name!r} has a bad header entry", path) from e
            tensors[name] = (dtype, shape)
        for name, (dtype, shape) in _required_tensors(frames, self.views, self.height,
                                                      self.width).items():
            if name not in tensors:
                raise ShardFormatError(f"missing tensor {name!r}", path)
            if tensors[name] != (dtype, shape):
                raise ShardFormatError(
                    f"tensor {name!r} is {tensors[name][0]} {list(tensors[name][1])}, "
                    f"expected {dtype} {list(shape)}",
                    path,
                )
        for name, (dtype, shape) in tensors.items():
            if dtype not in _DTYPES:
                raise ShardFormatError(f"tensor {name!r} has unsupported dtype {dtype}", path)
            if not shape or shape[0] != frames:
                raise ShardFormatError(f"tensor {name!r} has no frame axis of {frames}", path)
            per_frame = (dtype, shape[1:])
            seen = self.tensor_specs.setdefault(name, per_frame)
            if seen != per_frame:
                raise ShardFormatError(
                    f"tensor {name!r} is {dtype} {list(shape[1:])} per frame here, "
                    f"{seen[0]} {list(seen[1])} in earlier shards",
                    path,
                )
        if "actions" in tensors and tensors["actions"][0] != "F32":
            raise ShardFormatError("tensor 'actions' is not F32", path)
        if "state" in tensors and tensors["state"][0] != "F32":
            raise ShardFormatError("tensor 'state' is not F32", path)
        if "action_valid" in tensors:
            t = tensors["action_valid"]
            if t[0] not in ("BOOL", "U8") or "actions" not in tensors or \
                    t[1] != tensors["actions"][1][:2]:
                raise ShardFormatError("tensor 'action_valid' must be BOOL [f, T]", path)

        self._locs.extend((s, f) for f in range(frames))
        self.frame_ids.extend(str(i) for i in ids)
        self.episodes.extend(eps if eps is not None else [None] * frames)
        self.instructions.extend(ins if ins is not None else [None] * frames)
        self.has_episodes |= eps is not None
        self.has_instructions |= ins is not None
        return _Shard(file=file, path=path, frames=frames, tensors=tensors, metadata=meta,
                      frame_ids=ids, episodes=eps, instructions=ins, failed=failed)

    # -- pickling (DataLoader workers) ---------------------------------------------------------

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_handles"] = collections.OrderedDict()
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._pid = os.getpid()

    def close(self) -> None:
        """Closes the shard handles this process opened (reopened on the next read)."""
        self._handles.clear()

    def _handle(self, s: int):
        from safetensors import safe_open  # noqa: PLC0415

        if self._pid != os.getpid():  # forked: handles belong to the parent
            self._handles = collections.OrderedDict()
            self._pid = os.getpid()
        h = self._handles.get(s)
        if h is None:
            h = safe_open(str(self._shards[s].path), framework="np")
            self._handles[s] = h
            while len(self._handles) > _MAX_OPEN_SHARDS:
                self._handles.popitem(last=False)
        else:
            self._handles.move_to_end(s)
        return h

    # -- the sequence --------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._locs)

    def _index(self, i) -> int:
        try:
            n = int(i)
        except (TypeError, ValueError):
            raise TypeError(f"bank indices are integers, not {type(i).__name__}") from None
        if n != i:
            raise TypeError(f"bank indices are integers, not {i!r}")
        length = len(self._locs)
        if n < 0:
            n += length
        if not 0 <= n < length:
            raise FrameIndexError(f"frame {i} out of range for a bank of {length} frames",
                                  self.path)
        return n

    def __getitem__(self, i) -> Dict[str, Any]:
        return self.frame(i)

    def __iter__(self):
        for i in range(len(self)):
            yield self.frame(i)

    @property
    def tensor_names(self) -> List[str]:
        """The bank's tensor names, in the first shard's header order."""
        return list(self.tensor_specs)

    @property
    def num_shards(self) -> int:
        return len(self._shards)

    @property
    def shard_files(self) -> List[str]:
        return [sh.file for sh in self._shards]

    @property
    def horizon(self) -> Optional[int]:
        """Chunk length T (``actions`` is ``[T, D]`` per frame), or None without actions."""
        spec = self.tensor_specs.get("actions")
        return spec[1][0] if spec else None

    @property
    def action_dim(self) -> Optional[int]:
        spec = self.tensor_specs.get("actions")
        return spec[1][1] if spec else None

    @property
    def state_dim(self) -> Optional[int]:
        spec = self.tensor_specs.get("state")
        return spec[1][0] if spec else None

    def locate(self, i) -> tuple:
        """``(shard number, row within the shard)`` of frame ``i``."""
        return self._locs[self._index(i)]

    def shard_frames(self, s: int) -> List[int]:
        """The bank indices of shard ``s``'s frames."""
        start = sum(sh.frames for sh in self._shards[:s])
        return list(range(start, start + self._shards[s].frames))

    def frame_id(self, i) -> str:
        return self.frame_ids[self._index(i)]

    def episode(self, i) -> Optional[str]:
        return self.episodes[self._index(i)]

    def instruction(self, i) -> Optional[str]:
        return self.instructions[self._index(i)]

    def read(self, i, name: str, view: Optional[int] = None) -> np.ndarray:
        """Tensor ``name`` of frame ``i`` without the frame axis (only that frame's bytes are
        read); with ``view``, also only that view of a ``[f, K, ...]`` tensor."""
        n = self._index(i)
        if name not in self.tensor_specs:
            raise KeyError(f"the bank has no tensor {name!r} ({', '.join(self.tensor_specs)})")
        s, row = self._locs[n]
        sl = self._handle(s).get_slice(name)
        if view is None:
            return sl[row : row + 1][0]
        if not 0 <= view < self.views:
            raise FrameIndexError(f"view {view} out of range for {self.views} views", self.path)
        return sl[row : row + 1, view : view + 1][0, 0]

    def frame(self, i, names: Optional[Iterable[str]] = None) -> Dict[str, Any]:
        """Frame ``i`` as a dict: each tensor (or those in ``names``) without its frame axis,
        plus ``frame_id`` (str), ``episode`` and ``instruction`` (str or None)."""
        n = self._index(i)
        out: Dict[str, Any] = {}
        for name in (self.tensor_specs if names is None else names):
            if name in META_KEYS:
                continue
            out[name] = self.read(n, name)
        out["frame_id"] = self.frame_ids[n]
        out["episode"] = self.episodes[n]
        out["instruction"] = self.instructions[n]
        return out

    # -- convenience views of one frame -------------------------------------------------------

    def actions(self, i) -> np.ndarray:
        """Robot-frame absolute targets ``[T, 8]`` (float32) of frame ``i``."""
        return self.read(i, "actions")

    def state(self, i) -> Optional[np.ndarray]:
        return self.read(i, "state") if "state" in self.tensor_specs else None

    def cam_from_robot(self, i) -> np.ndarray:
        return self.read(i, "cam_from_robot")

    def cam_k_from_robot(self, i, k: Optional[int] = None) -> np.ndarray:
        return self.read(i, "cam_k_from_robot", view=k)

    def action_valid(self, i) -> np.ndarray:
        """Per-position validity ``[T]`` (bool): the bank's ``action_valid`` when it has one,
        else all True (viewbank/1 chunks are complete expert plans; docs/TRAINING.md)."""
        if "action_valid" in self.tensor_specs:
            return self.read(i, "action_valid").astype(bool)
        return np.ones(self.horizon or 0, dtype=bool)

    def groups(self) -> List[str]:
        """Each frame's episode, or its frame id when it has none (the Rust split's groups)."""
        return [e if e is not None else f for e, f in zip(self.episodes, self.frame_ids)]

    def __repr__(self) -> str:
        return (f"Bank({str(self.path)!r}: {len(self)} frames, {self.views} views, "
                f"{self.width}x{self.height}, {self.num_shards} shards)")


def split(bank: Bank, holdout: float = 0.2) -> tuple:
    """``viewbank_train::data::Split::new``: group frames by episode (a frame without one is
    its own group, named by its id), sort the groups by name and hold out the last
    ``ceil(holdout · groups)`` (at most all but one; none when ``holdout`` is 0).
    Returns ``(train, heldout)`` lists of bank indices."""
    import math

    if not 0.0 <= holdout < 1.0:
        raise ValueError(f"holdout must be in [0, 1), got {holdout}")
    groups = bank.groups()
    names = sorted(set(groups))
    n = len(names)
    hold = 0 if holdout == 0.0 else min(math.ceil(holdout * n), n - 1)
    held = set(names[n - hold :])
    train = [i for i, g in enumerate(groups) if g not in held]
    heldout = [i for i, g in enumerate(groups) if g in held]
    return train, heldout

"""Exceptions: every failure of :class:`viewbank.Bank` is a :class:`BankError`."""

from __future__ import annotations


class BankError(Exception):
    """Base class of every error raised while opening or reading a bank."""

    def __init__(self, message: str, path=None):
        self.path = None if path is None else str(path)
        super().__init__(f"{self.path}: {message}" if path is not None else message)


class FormatVersionError(BankError):
    """``index.json`` or a shard has another ``format`` than ``viewbank/1``."""


class InvalidIndexError(BankError):
    """``index.json`` is missing, not JSON, or lacks a field the format requires."""


class ConfigMismatchError(BankError):
    """A shard's ``config`` metadata differs from the index's ``config``."""


class MissingShardError(BankError):
    """A shard named by ``index.json`` does not exist."""


class ShardSizeError(BankError):
    """A shard's size differs from the ``bytes`` of its index entry (truncated or rewritten)."""


class ShardFormatError(BankError):
    """A shard's header or tensors do not match the format (names, dtypes, shapes, metadata)."""


class DigestMismatchError(BankError):
    """``verify=True``: a shard's digest differs from its index entry."""


class DigestUnavailableError(BankError):
    """``verify=True``: a shard entry has no digest, or only one whose algorithm is not
    installed (``blake3`` needs the ``blake3`` package: ``pip install viewbank[blake3]``)."""


class FrameIndexError(BankError, IndexError):
    """A frame index out of range (also an ``IndexError``, so ``for frame in bank`` stops)."""

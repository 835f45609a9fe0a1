"""viewbank: read view banks (docs/FORMAT.md) and the OC-VLA++ pieces for Python.

- :class:`Bank` — open a bank, read frames lazily (numpy);
- :mod:`viewbank.geometry` — robot ↔ camera frame changes of action chunks (numpy);
- :mod:`viewbank.sampler`, :mod:`viewbank.rng` — the Rust trainer's seeded pair sampler;
- :mod:`viewbank.targets` — targets and normalization as the Rust trainer makes them;
- :mod:`viewbank.torch` — PyTorch datasets, differentiable geometry and the losses
  (``pip install 'viewbank[torch]'``).

See docs/PYTHON.md.
"""

from .bank import FORMAT, Bank, split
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
from .sampler import Sampler
from .targets import Normalizer, TargetSpec

__version__ = "0.1.0"

__all__ = [
    "FORMAT",
    "Bank",
    "BankError",
    "ConfigMismatchError",
    "DigestMismatchError",
    "DigestUnavailableError",
    "FormatVersionError",
    "FrameIndexError",
    "InvalidIndexError",
    "MissingShardError",
    "Normalizer",
    "Sampler",
    "ShardFormatError",
    "ShardSizeError",
    "TargetSpec",
    "split",
]

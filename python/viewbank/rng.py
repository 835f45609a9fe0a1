"""The seeded streams of ``viewbank_train::rng``, bit for bit, in pure Python.

The Rust trainer draws everything random (epoch permutations, the synthesized view of each
item, noise) from a ChaCha8 generator keyed by ``(seed, stream, index)``::

    ChaCha8Rng::seed_from_u64(splitmix64(splitmix64(seed ^ splitmix64(stream)) ^ index))

This module reimplements that chain (rand_core 0.9's PCG32 ``seed_from_u64``, rand_chacha 0.9's
ChaCha8 with a 64-bit block counter and a zero nonce, and rand 0.9's ``random_range`` for
``usize``: the biased Canon multiply on 32-bit draws) so that Python picks the same pairs from
the same seed. ``tests/test_rng_sampler.py`` checks it against RFC test vectors and against
words written by the Rust reference program.
"""

from __future__ import annotations

MASK32 = 0xFFFFFFFF
MASK64 = 0xFFFFFFFFFFFFFFFF

#: Stream tags of ``viewbank_train::rng``.
PERMUTATION = 1
VIEW = 2
NOISE = 3
INIT = 4
EVAL = 5

_SIGMA = (0x61707865, 0x3320646E, 0x79622D32, 0x6B206574)


def splitmix64(z: int) -> int:
    z = (z + 0x9E3779B97F4A7C15) & MASK64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
    return z ^ (z >> 31)


def _pcg32_seed(state: int) -> bytes:
    """rand_core 0.9 ``SeedableRng::seed_from_u64`` for a 32-byte seed."""
    out = bytearray()
    for _ in range(8):
        state = (state * 6364136223846793005 + 11634580027462260723) & MASK64
        xorshifted = (((state >> 18) ^ state) >> 27) & MASK32
        rot = state >> 59
        x = ((xorshifted >> rot) | (xorshifted << ((32 - rot) & 31))) & MASK32
        out += x.to_bytes(4, "little")
    return bytes(out)


# The ChaCha block function, unrolled (about 10x faster than a loop over quarter-rounds).
def _chacha_block(key, counter, rounds):
    M = MASK32
    s = (*_SIGMA, *key, counter & M, (counter >> 32) & M, 0, 0)
    x0, x1, x2, x3, x4, x5, x6, x7, x8, x9, x10, x11, x12, x13, x14, x15 = s
    for _ in range(rounds // 2):
        x0 = (x0 + x4) & M; x12 ^= x0; x12 = ((x12 << 16) | (x12 >> 16)) & M
        x8 = (x8 + x12) & M; x4 ^= x8; x4 = ((x4 << 12) | (x4 >> 20)) & M
        x0 = (x0 + x4) & M; x12 ^= x0; x12 = ((x12 << 8) | (x12 >> 24)) & M
        x8 = (x8 + x12) & M; x4 ^= x8; x4 = ((x4 << 7) | (x4 >> 25)) & M
        x1 = (x1 + x5) & M; x13 ^= x1; x13 = ((x13 << 16) | (x13 >> 16)) & M
        x9 = (x9 + x13) & M; x5 ^= x9; x5 = ((x5 << 12) | (x5 >> 20)) & M
        x1 = (x1 + x5) & M; x13 ^= x1; x13 = ((x13 << 8) | (x13 >> 24)) & M
        x9 = (x9 + x13) & M; x5 ^= x9; x5 = ((x5 << 7) | (x5 >> 25)) & M
        x2 = (x2 + x6) & M; x14 ^= x2; x14 = ((x14 << 16) | (x14 >> 16)) & M
        x10 = (x10 + x14) & M; x6 ^= x10; x6 = ((x6 << 12) | (x6 >> 20)) & M
        x2 = (x2 + x6) & M; x14 ^= x2; x14 = ((x14 << 8) | (x14 >> 24)) & M
        x10 = (x10 + x14) & M; x6 ^= x10; x6 = ((x6 << 7) | (x6 >> 25)) & M
        x3 = (x3 + x7) & M; x15 ^= x3; x15 = ((x15 << 16) | (x15 >> 16)) & M
        x11 = (x11 + x15) & M; x7 ^= x11; x7 = ((x7 << 12) | (x7 >> 20)) & M
        x3 = (x3 + x7) & M; x15 ^= x3; x15 = ((x15 << 8) | (x15 >> 24)) & M
        x11 = (x11 + x15) & M; x7 ^= x11; x7 = ((x7 << 7) | (x7 >> 25)) & M
        x0 = (x0 + x5) & M; x15 ^= x0; x15 = ((x15 << 16) | (x15 >> 16)) & M
        x10 = (x10 + x15) & M; x5 ^= x10; x5 = ((x5 << 12) | (x5 >> 20)) & M
        x0 = (x0 + x5) & M; x15 ^= x0; x15 = ((x15 << 8) | (x15 >> 24)) & M
        x10 = (x10 + x15) & M; x5 ^= x10; x5 = ((x5 << 7) | (x5 >> 25)) & M
        x1 = (x1 + x6) & M; x12 ^= x1; x12 = ((x12 << 16) | (x12 >> 16)) & M
        x11 = (x11 + x12) & M; x6 ^= x11; x6 = ((x6 << 12) | (x6 >> 20)) & M
        x1 = (x1 + x6) & M; x12 ^= x1; x12 = ((x12 << 8) | (x12 >> 24)) & M
        x11 = (x11 + x12) & M; x6 ^= x11; x6 = ((x6 << 7) | (x6 >> 25)) & M
        x2 = (x2 + x7) & M; x13 ^= x2; x13 = ((x13 << 16) | (x13 >> 16)) & M
        x8 = (x8 + x13) & M; x7 ^= x8; x7 = ((x7 << 12) | (x7 >> 20)) & M
        x2 = (x2 + x7) & M; x13 ^= x2; x13 = ((x13 << 8) | (x13 >> 24)) & M
        x8 = (x8 + x13) & M; x7 ^= x8; x7 = ((x7 << 7) | (x7 >> 25)) & M
        x3 = (x3 + x4) & M; x14 ^= x3; x14 = ((x14 << 16) | (x14 >> 16)) & M
        x9 = (x9 + x14) & M; x4 ^= x9; x4 = ((x4 << 12) | (x4 >> 20)) & M
        x3 = (x3 + x4) & M; x14 ^= x3; x14 = ((x14 << 8) | (x14 >> 24)) & M
        x9 = (x9 + x14) & M; x4 ^= x9; x4 = ((x4 << 7) | (x4 >> 25)) & M
    return [
        (x0 + s[0]) & M,
        (x1 + s[1]) & M,
        (x2 + s[2]) & M,
        (x3 + s[3]) & M,
        (x4 + s[4]) & M,
        (x5 + s[5]) & M,
        (x6 + s[6]) & M,
        (x7 + s[7]) & M,
        (x8 + s[8]) & M,
        (x9 + s[9]) & M,
        (x10 + s[10]) & M,
        (x11 + s[11]) & M,
        (x12 + s[12]) & M,
        (x13 + s[13]) & M,
        (x14 + s[14]) & M,
        (x15 + s[15]) & M,
    ]


class ChaChaRng:
    """rand_chacha's ``ChaChaXRng`` (stream 0): a sequence of 32-bit words, block after block."""

    def __init__(self, seed: bytes, rounds: int = 8):
        if len(seed) != 32:
            raise ValueError("a ChaCha seed is 32 bytes")
        self._key = tuple(int.from_bytes(seed[4 * i : 4 * i + 4], "little") for i in range(8))
        self._rounds = rounds
        self._counter = 0
        self._buf: list = []
        self._pos = 0

    @classmethod
    def seed_from_u64(cls, state: int, rounds: int = 8) -> "ChaChaRng":
        return cls(_pcg32_seed(state & MASK64), rounds)

    def next_u32(self) -> int:
        if self._pos >= len(self._buf):
            self._buf = _chacha_block(self._key, self._counter, self._rounds)
            self._counter = (self._counter + 1) & MASK64
            self._pos = 0
        v = self._buf[self._pos]
        self._pos += 1
        return v

    def next_u64(self) -> int:
        lo = self.next_u32()
        hi = self.next_u32()
        return (hi << 32) | lo

    def random_f64(self) -> float:
        """rand 0.9's ``random::<f64>()``: 53 high bits of a u64, in [0, 1)."""
        return (self.next_u64() >> 11) * (1.0 / (1 << 53))

    def random_range(self, n: int) -> int:
        """rand 0.9's ``random_range(0..n)`` for ``usize`` (n ≤ 2³²): Canon's biased method."""
        if n <= 0:
            raise ValueError("cannot sample an empty range")
        return self.random_range_inclusive(n - 1)

    def random_range_inclusive(self, high: int) -> int:
        """``random_range(0..=high)`` for ``usize``."""
        if high < 0:
            raise ValueError("cannot sample an empty range")
        if high > MASK32:
            raise ValueError("ranges past 2^32 are not implemented")
        rng = (high + 1) & MASK32
        if rng == 0:
            return self.next_u32()
        m = self.next_u32() * rng
        result, lo = m >> 32, m & MASK32
        if lo > ((-rng) & MASK32):
            new_hi = (self.next_u32() * rng) >> 32
            if lo + new_hi > MASK32:
                result += 1
        return result


def rng_for(seed: int, stream: int, index: int) -> ChaChaRng:
    """The generator of ``viewbank_train::rng::rng_for(seed, stream, index)``."""
    seed &= MASK64
    return ChaChaRng.seed_from_u64(
        splitmix64(splitmix64(seed ^ splitmix64(stream & MASK64)) ^ (index & MASK64))
    )

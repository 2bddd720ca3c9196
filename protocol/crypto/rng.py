"""Cryptographically secure randomness for keys, masks and noise.

Every random value of the cryptosystem comes from an AES-256-CTR keystream (OpenSSL through
``cryptography``) keyed by 32 bytes from ``os.urandom``. Reproducible runs exist only through
:meth:`CryptoRng.from_seed`, which derives the AES key from an explicit seed by SHAKE-256; tests
and experiments use it, production code never does.
"""

from __future__ import annotations

import hashlib
import math
import os
from functools import lru_cache
from typing import Final

import numpy as np
import numpy.typing as npt
from cryptography.hazmat.primitives.ciphers import Cipher, algorithms, modes

_KEY_BYTES: Final = 32
_DOMAIN: Final = b"heform/rng/v1"


@lru_cache(maxsize=16)
def _gaussian_cdt(sigma: float, tail: float) -> tuple[int, npt.NDArray[np.float64]]:
    """(B, cumulative probabilities of −B..B) of D_{Z,σ} cut at B = ⌈tail·σ⌉."""
    bound = math.ceil(tail * sigma)
    x = np.arange(-bound, bound + 1, dtype=np.float64)
    rho = np.exp(-(x * x) / (2 * sigma * sigma))
    cdf = np.cumsum(rho / rho.sum())
    cdf[-1] = 1.0  # every 53-bit uniform in [0, 1) falls inside the table
    return bound, cdf


class CryptoRng:
    """A CSPRNG stream: AES-256-CTR over a secret 256-bit key.

    >>> rng = CryptoRng.from_seed(7)
    >>> bool((rng.uniform_below(10, 1000) < 10).all())
    True
    """

    __slots__ = ("_encryptor", "_seeded", "_zeros")

    def __init__(self, key: bytes | None = None, *, _seeded: bool = False) -> None:
        if key is None:
            key = os.urandom(_KEY_BYTES)
        if len(key) != _KEY_BYTES:
            raise ValueError(f"CryptoRng key must be {_KEY_BYTES} bytes, got {len(key)}")
        self._encryptor = Cipher(algorithms.AES(key), modes.CTR(bytes(16))).encryptor()
        self._seeded = _seeded
        self._zeros = b""

    @classmethod
    def from_seed(cls, seed: int | bytes | str) -> CryptoRng:
        """A reproducible stream for tests and experiments (never for deployed keys)."""
        if isinstance(seed, int):
            material = seed.to_bytes(max(1, (seed.bit_length() + 8) // 8), "little", signed=True)
        elif isinstance(seed, str):
            material = seed.encode()
        else:
            material = bytes(seed)
        key = hashlib.shake_256(_DOMAIN + b"/seed/" + material).digest(_KEY_BYTES)
        return cls(key, _seeded=True)

    @property
    def reproducible(self) -> bool:
        """True when this stream was derived from an explicit seed."""
        return self._seeded

    def spawn(self, label: str) -> CryptoRng:
        """An independent child stream (keyed from this stream's output and a label)."""
        key = hashlib.shake_256(_DOMAIN + b"/spawn/" + label.encode() + self.bytes(32)).digest(
            _KEY_BYTES
        )
        return CryptoRng(key, _seeded=self._seeded)

    def bytes(self, n: int) -> bytes:
        """``n`` keystream bytes (AES-CTR of zeros: the same stream however it is chunked)."""
        if len(self._zeros) < n:
            # Reusing one zero buffer saves allocating and clearing n bytes per call.
            self._zeros = bytes(max(n, 2 * len(self._zeros)))
        return self._encryptor.update(memoryview(self._zeros)[:n])

    def uint64(self, count: int) -> npt.NDArray[np.uint64]:
        """``count`` uniform 64-bit words."""
        return np.frombuffer(self.bytes(8 * count), dtype="<u8").astype(np.uint64, copy=False)

    def uint16(self, count: int) -> npt.NDArray[np.uint16]:
        """``count`` uniform 16-bit words."""
        return np.frombuffer(self.bytes(2 * count), dtype="<u2").astype(np.uint16, copy=False)

    def uniform_below(self, bound: int, count: int) -> npt.NDArray[np.int64]:
        """``count`` integers uniform in [0, bound) for bound <= 2^62, by exact rejection."""
        if not 1 <= bound <= 1 << 62:
            raise ValueError(f"bound must be in [1, 2^62], got {bound}")
        bits = max(1, (bound - 1).bit_length())
        mask = np.uint64((1 << bits) - 1)
        out = np.empty(0, dtype=np.int64)
        while out.size < count:
            # Acceptance is at least 1/2, so ask for a little over twice what is missing.
            need = count - out.size
            draw = (self.uint64(2 * need + 16) & mask).astype(np.int64)
            out = np.concatenate([out, draw[draw < bound]])
        return out[:count]

    def uniform_symmetric(self, bound: int, count: int) -> npt.NDArray[np.int64]:
        """``count`` integers uniform in [-bound, bound]."""
        return self.uniform_below(2 * bound + 1, count) - bound

    def discrete_gaussian(
        self, sigma: float, count: int, tail: float = 12.0
    ) -> npt.NDArray[np.int64]:
        """``count`` samples of the discrete Gaussian D_{Z,σ} cut at ±⌈tail·σ⌉.

        Inversion of a cumulative table (CDT) with 53-bit uniforms: one keystream word per
        sample, no rejection loop. The table's rounding and the cut move the distribution by
        less than (2⌈tail·σ⌉+1)·2^-53 in statistical distance.
        """
        if sigma <= 0:
            raise ValueError(f"sigma must be positive, got {sigma}")
        bound, cdf = _gaussian_cdt(float(sigma), float(tail))
        u = (self.uint64(count) >> np.uint64(11)).astype(np.float64) * 2.0**-53
        return np.searchsorted(cdf, u, side="right").astype(np.int64) - bound

    def ternary(self, count: int) -> npt.NDArray[np.int64]:
        """``count`` samples uniform in {-1, 0, 1}."""
        return self.uniform_below(3, count) - 1

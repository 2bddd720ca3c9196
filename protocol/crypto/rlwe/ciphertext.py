"""RLWE and RGSW ciphertext values and the public expansion of seeded ``a`` parts.

* :class:`RlweCiphertext` — ``data`` (2, k, n) uint64, **coefficient domain**, rows [b, a] with
  b + a·s ≡ Δ·x + e (mod Q). With ``seed`` set, a = INTT(expand_a(seed, 0)): the receiver of
  (b, seed) rebuilds a.
* :class:`RgswCiphertext` — ``data`` (2d, 2, k, n) uint64, **NTT domain** (what the evaluator
  multiplies). Row i < d is an RLWE encryption of zero plus (m·B^i, 0); row d + i is one plus
  (0, m·B^i). With ``seed`` set, the ``a`` part of row i < d is expand_a(seed, i). The ``a``
  parts of rows d … 2d−1 carry m·B^i and are never derived from the seed (they travel in full).

Seed expansion (public, deterministic): the AES-256-CTR stream of :class:`CryptoRng` keyed by
SHAKE-256("heform/rlwe/a/v1" ‖ seed ‖ row as 4 bytes little-endian) gives, prime by prime,
``uniform_below(q_j, n)``: the NTT-domain slots of a (uniform there iff uniform in coefficients,
the NTT being a bijection). The seed itself is 32 bytes of the sender's CSPRNG.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

from protocol.crypto.errors import CiphertextShapeError, ParameterMismatchError
from protocol.crypto.rlwe.params import RingParamSet
from protocol.crypto.rng import CryptoRng

U64 = npt.NDArray[np.uint64]

SEED_BYTES: Final = 32
_EXPAND_DOMAIN: Final = b"heform/rlwe/a/v1"


@dataclass(frozen=True, eq=False)
class RlweCiphertext:
    """RLWE ciphertext [b, a], coefficient domain, shape (2, k, n)."""

    params: RingParamSet
    data: U64
    seed: bytes | None = None

    def __post_init__(self) -> None:
        ps = self.params
        if self.data.dtype != np.uint64 or self.data.shape != (2, ps.k, ps.n):
            raise CiphertextShapeError(
                f"RLWE data must be uint64 (2, {ps.k}, {ps.n}), got "
                f"{self.data.dtype} {self.data.shape}"
            )


@dataclass(frozen=True, eq=False)
class RgswCiphertext:
    """RGSW ciphertext Z + m·G, NTT domain, shape (2d, 2, k, n)."""

    params: RingParamSet
    data: U64
    seed: bytes | None = None

    def __post_init__(self) -> None:
        ps = self.params
        want = (ps.rows, 2, ps.k, ps.n)
        if self.data.dtype != np.uint64 or self.data.shape != want:
            raise CiphertextShapeError(
                f"RGSW data must be uint64 {want}, got {self.data.dtype} {self.data.shape}"
            )


def expand_a(params: RingParamSet, seed: bytes, row: int) -> U64:
    """The NTT-domain ``a`` part (k, n) that ``seed`` defines for ``row``."""
    if len(seed) != SEED_BYTES:
        raise ValueError(f"seed must be {SEED_BYTES} bytes, got {len(seed)}")
    key = hashlib.shake_256(_EXPAND_DOMAIN + seed + int(row).to_bytes(4, "little")).digest(32)
    stream = CryptoRng(key)
    out = np.empty((params.k, params.n), dtype=np.uint64)
    for j, q in enumerate(params.primes):
        out[j] = stream.uniform_below(q, params.n).astype(np.uint64)
    return out


def uniform_ntt(params: RingParamSet, rng: CryptoRng, rows: int) -> U64:
    """``rows`` uniform polynomials (rows, k, n) straight from the caller's CSPRNG."""
    out = np.empty((rows, params.k, params.n), dtype=np.uint64)
    for r in range(rows):
        for j, q in enumerate(params.primes):
            out[r, j] = rng.uniform_below(q, params.n).astype(np.uint64)
    return out


def same_params(*items: RlweCiphertext | RgswCiphertext) -> RingParamSet:
    """The common parameter set of the operands (ParameterMismatchError otherwise)."""
    ps = items[0].params
    for c in items[1:]:
        if c.params is not ps and c.params != ps:
            raise ParameterMismatchError(f"ciphertext of {c.params.name!r} used with {ps.name!r}")
    return ps

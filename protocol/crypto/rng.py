"""Cryptographically secure randomness for keys, masks and noise.

Every random value of the cryptosystem comes from an AES-256-CTR keystream (OpenSSL through
``cryptography``) keyed by 32 bytes from ``os.urandom``. Reproducible runs exist only through
:meth:`CryptoRng.from_seed`, which derives the AES key from an explicit seed by SHAKE-256; tests
and experiments use it, production code never does.
"""

from __future__ import annotations

import hashlib
import itertools
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from decimal import ROUND_HALF_EVEN, Decimal, localcontext
from fractions import Fraction
from functools import lru_cache
from typing import Final

import numpy as np
import numpy.typing as npt
from cryptography.hazmat.primitives.ciphers import Cipher, algorithms, modes

_KEY_BYTES: Final = 32
_DOMAIN: Final = b"heform/rng/v1"


#: Threshold precision of the Gaussian table: cumulative probabilities in units of 2^-128.
_TABLE_BITS: Final = 128
_DECIMAL_DIGITS: Final = 80  # working precision of the table: far below one 2^-128 unit
_WORD_MASK: Final = (1 << 64) - 1


@dataclass(frozen=True, eq=False)
class GaussianTable:
    """The exact |x| table of :meth:`CryptoRng.discrete_gaussian` for one (σ, tail).

    ``units[k]`` is P(|x| = k)·2^128 (an exact integer, every one >= 1, summing to 2^128);
    ``thresholds[k]`` = units[0] + … + units[k] for k < bound, so |x| = #{k : thresholds[k] <= U}
    for a uniform 128-bit U. ``hi``/``lo`` are the thresholds' upper and lower 64-bit words.
    """

    sigma: float
    bound: int  #: B = ⌈tail·σ⌉, the largest reachable |x|
    units: tuple[int, ...]
    thresholds: tuple[int, ...]
    hi: npt.NDArray[np.uint64]
    lo: npt.NDArray[np.uint64]
    hi_pad: npt.NDArray[np.uint64]  #: hi plus a trailing 0 (index B is never a tie, see below)
    tail_mass: float  #: mass of D_{Z,σ} on |x| > B
    distance: float  #: bound on the statistical distance to D_{Z,σ}: B·2^-128 + tail_mass

    def probability(self, x: int) -> Fraction:
        """The sampler's exact P(X = x): units[0] at 0, units[|x|]/2 at ±|x| (uniform sign)."""
        k = abs(x)
        if k > self.bound:
            return Fraction(0)
        scale = 1 << _TABLE_BITS
        return Fraction(self.units[0], scale) if k == 0 else Fraction(self.units[k], 2 * scale)


@lru_cache(maxsize=16)
def gaussian_table(sigma: float, tail: float = 12.0) -> GaussianTable:
    """The |x| table of D_{Z,σ} cut at B = ⌈tail·σ⌉, computed in 80-digit decimal arithmetic.

    Target: D_{Z,σ} conditioned on |x| <= B, folded onto |x|: p(0) = ρ(0)/S_B and
    p(k) = 2ρ(k)/S_B (k >= 1), ρ(k) = exp(−k²/(2σ²)), S_B = Σ_{|x|<=B} ρ(x) (zero counted once).
    units[k] = max(1, round(2^128·p(k))) for k >= 1 and units[0] takes the rest, so every
    |x| <= B is reachable and each units[k]/2^128 is within one unit of p(k).
    """
    if not sigma > 0 or not math.isfinite(sigma):
        raise ValueError(f"sigma must be positive, got {sigma}")
    if not tail > 0 or not math.isfinite(tail):
        raise ValueError(f"tail must be positive, got {tail}")
    bound = math.ceil(tail * sigma)
    scale = 1 << _TABLE_BITS
    with localcontext() as dc:
        dc.prec = _DECIMAL_DIGITS
        # ρ(k) = r^(k²) with r = exp(−1/(2σ²)): ρ(k+1) = ρ(k)·r^(2k+1), by products only.
        s = Decimal(sigma)  # the float's exact binary value
        r = (Decimal(-1) / (2 * s * s)).exp()
        r2 = r * r
        rho: list[Decimal] = []
        term, step = Decimal(1), r  # ρ(0), r^(2·0+1)
        for _ in range(bound + 1):
            rho.append(term)
            term, step = term * step, step * r2
        s_cut = rho[0] + 2 * sum(rho[1:], Decimal(0))
        # Mass beyond the cut: continue the series until its terms no longer matter.
        beyond = Decimal(0)
        while term > s_cut * Decimal(10) ** (-_DECIMAL_DIGITS + 5):
            beyond += 2 * term
            term, step = term * step, step * r2
        tail_mass = beyond / (s_cut + beyond)
        units = [
            max(1, int((scale * 2 * rho[k] / s_cut).to_integral_value(ROUND_HALF_EVEN)))
            for k in range(1, bound + 1)
        ]
    zero = scale - sum(units)
    if zero < 1:
        raise ValueError(f"sigma {sigma} with tail {tail} needs a wider table")
    all_units = (zero, *units)
    thresholds = tuple(itertools.accumulate(all_units))[:bound]
    hi = np.array([t >> 64 for t in thresholds], dtype=np.uint64)
    lo = np.array([t & _WORD_MASK for t in thresholds], dtype=np.uint64)
    for a in (hi, lo):
        a.flags.writeable = False
    hi_pad = np.append(hi, np.uint64(0))
    hi_pad.flags.writeable = False
    return GaussianTable(
        sigma=float(sigma),
        bound=bound,
        units=all_units,
        thresholds=thresholds,
        hi=hi,
        lo=lo,
        hi_pad=hi_pad,
        tail_mass=float(tail_mass),
        distance=bound * 2.0**-_TABLE_BITS + float(tail_mass),
    )


def gaussian_magnitudes(
    table: GaussianTable,
    words: npt.NDArray[np.uint64],
    low_words: Callable[[int], npt.NDArray[np.uint64]],
) -> npt.NDArray[np.int64]:
    """|x| for 128-bit uniforms U = words·2^64 + low: #{k : thresholds[k] <= U}.

    The low word is asked for (``low_words(n)``) only for the samples whose high word equals
    some threshold's high word: everywhere else the high word alone decides.
    """
    # #{k : hi[k] < u}: every such threshold is <= U whatever the low word.
    mag = np.searchsorted(table.hi, words, side="left")
    # A tie iff hi[mag] == u. At mag = B every hi[k] < u, so u >= 1 and the padding 0 never ties.
    ties = np.flatnonzero(table.hi_pad[mag] == words)
    if ties.size:
        hi, lo, bound = table.hi, table.lo, table.bound
        for i, w in zip(ties.tolist(), low_words(ties.size).tolist(), strict=True):
            k, u = int(mag[i]), int(words[i])
            while k < bound and int(hi[k]) == u and int(lo[k]) <= w:
                k += 1
            mag[i] = k
    return mag.astype(np.int64, copy=False)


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
        """``count`` samples of the discrete Gaussian D_{Z,σ} cut at ±B, B = ⌈tail·σ⌉.

        Symmetric by construction: |x| by inversion of an exact integer table of cumulative
        probabilities in units of 2^-128 (:func:`gaussian_table`: zero counted once,
        P(|x| = k) ∝ 2ρ(k) for k >= 1), then a uniform sign, so P(x) = P(−x) exactly.

        Keystream, in this order: ``count`` 64-bit words (the high words of the 128-bit
        uniforms), ⌈count/8⌉ bytes whose bits, least significant first, are the signs (1 =
        negative; the sign of a 0 is drawn and ignored), then one more word for each sample
        whose high word ties a threshold's high word (probability <= B·2^-64 per sample).

        Every |x| <= B is reachable (each table entry has at least one unit) and nothing beyond
        is. The statistical distance to D_{Z,σ} is at most B·2^-128 (table rounding) plus the
        mass of D_{Z,σ} beyond ±B (``gaussian_table(σ, tail).tail_mass``): for σ = 3.2 and the
        default tail 12, B = 39, tail mass ≈ 2^-114.7, distance < 2^-114.6.
        """
        table = gaussian_table(float(sigma), float(tail))
        # words and sign bytes in one keystream call (the same bytes as two calls)
        buf = self.bytes(8 * count + (count + 7) // 8)
        words = np.frombuffer(buf, dtype="<u8", count=count).astype(np.uint64, copy=False)
        signs = np.unpackbits(
            np.frombuffer(buf, dtype=np.uint8, offset=8 * count), count=count, bitorder="little"
        ).view(np.bool_)
        mag = gaussian_magnitudes(table, words, self.uint64)
        np.negative(mag, out=mag, where=signs)
        return mag

    def ternary(self, count: int) -> npt.NDArray[np.int64]:
        """``count`` samples uniform in {-1, 0, 1}."""
        return self.uniform_below(3, count) - 1

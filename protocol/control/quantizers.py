"""Scaled quantizers (paper III.A) and the paper's plaintext-space bound.

⌈x⌋ is rounding to the nearest integer with halves rounded AWAY from zero (⌈2.5⌋ = 3,
⌈−2.5⌋ = −3), not numpy's round-half-to-even: it keeps the quantizer odd, ⌈−x⌋ = −⌈x⌋, so
errors of symmetric signals do not drift.

    >>> quantize_uniform([0.25, -0.25, 1.0049], 10).tolist()
    [3, -3, 10]
    >>> q, s = quantize_log([0.0123, -456.0, 0.0], 3)
    >>> q.tolist(), s.tolist()
    ([123, -456, 0], [10000.0, 1.0, 100.0])
    >>> paper_plaintext_bound([3, 3, 3], [3])
    1000000000000002000
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Final

import numpy as np
import numpy.typing as npt

__all__ = [
    "INT64_LIMIT",
    "PlaintextOverflowError",
    "QuantizerError",
    "check_plaintext_space",
    "log_scale_exponent",
    "paper_plaintext_bound",
    "quantize_log",
    "quantize_uniform",
    "round_half_away",
]

# Magnitudes at or above 2^63 do not fit in int64; 2^63 is exactly representable as a float.
INT64_LIMIT: Final[float] = 2.0**63


class QuantizerError(ValueError):
    """A value that cannot be quantized into the requested integer range."""


class PlaintextOverflowError(ValueError):
    """A plaintext modulus p that does not exceed the paper's bound (eq. scaling_gen)."""


def round_half_away(x: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """⌈x⌋: nearest integer, halves away from zero (as floats)."""
    a = np.asarray(x, dtype=float)
    return np.sign(a) * np.floor(np.abs(a) + 0.5)


def _to_int64(
    scaled: npt.NDArray[np.float64], what: str, max_abs: int | None
) -> npt.NDArray[np.int64]:
    """Round and convert exactly to int64, refusing NaN/inf and out-of-range values."""
    if not np.all(np.isfinite(scaled)):
        raise QuantizerError(f"cannot quantize non-finite {what}: {scaled[~np.isfinite(scaled)]}")
    r = round_half_away(scaled)
    worst = float(np.max(np.abs(r))) if r.size else 0.0
    if worst >= INT64_LIMIT:
        raise QuantizerError(f"quantized {what} {worst:.6g} does not fit in int64 (limit 2^63)")
    out = r.astype(np.int64)
    if max_abs is not None and out.size and int(np.max(np.abs(out))) >= max_abs:
        raise QuantizerError(
            f"quantized {what} {int(np.max(np.abs(out)))} reaches the limit |m| < {max_abs}"
        )
    return out


def quantize_uniform(
    nu: npt.ArrayLike, scale: float, *, max_abs: int | None = None
) -> npt.NDArray[np.int64]:
    """⌈scale · ν⌋ as int64; QuantizerError if a result would reach ``max_abs`` or 2^63."""
    if not (np.isfinite(scale) and scale > 0):
        raise QuantizerError(f"scale must be a positive finite number, got {scale!r}")
    return _to_int64(np.asarray(nu, dtype=float) * scale, "value", max_abs)


def log_scale_exponent(nu: npt.ArrayLike, sp: int) -> npt.NDArray[np.int64]:
    """k with S = 10^k = 10^(sp − ⌊log10|ν|⌋ − 1); ν = 0 is treated like |ν| ∈ [1, 10)."""
    if isinstance(sp, bool) or not isinstance(sp, int | np.integer) or sp < 1:
        raise QuantizerError(f"significant figures sp must be an integer >= 1, got {sp!r}")
    a = np.abs(np.asarray(nu, dtype=float))
    if not np.all(np.isfinite(a)):
        raise QuantizerError(f"cannot quantize non-finite values: {a[~np.isfinite(a)]}")
    safe = np.where(a > 0, a, 1.0)
    mag = np.floor(np.log10(safe))
    # log10 is not exact near powers of ten: fix the decade so that 10^mag ≤ |ν| < 10^(mag+1).
    mag = np.where(10.0**mag > safe, mag - 1, mag)
    mag = np.where(10.0 ** (mag + 1) <= safe, mag + 1, mag)
    return (int(sp) - mag - 1).astype(np.int64)


def quantize_log(
    nu: npt.ArrayLike, sp: int, *, max_abs: int | None = None
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
    """Scaled logarithmic quantizer: (⌈S ν⌋, S) with S = 10^(sp − ⌊log10|ν|⌋ − 1).

    The integer keeps sp significant figures of ν (so |⌈S ν⌋| ≤ 10^sp); for ν = 0 it is 0 and
    S = 10^(sp − 1).
    """
    k = log_scale_exponent(nu, sp)
    s = np.power(10.0, k.astype(float))
    return _to_int64(np.asarray(nu, dtype=float) * s, "value", max_abs), s


def _check_sp(values: Sequence[int], what: str) -> list[int]:
    """Significant-figure counts must be non-negative integers."""
    out = []
    for v in values:
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 0:
            raise PlaintextOverflowError(f"{what} must be non-negative integers, got {v!r}")
        out.append(int(v))
    return out


def paper_plaintext_bound(mult_sp: Sequence[int], add_sp: Sequence[int]) -> int:
    """Π_i 10^(2 sp_i) + 2 Σ_j 10^(sp_j), exactly (the paper's conservative bound on p)."""
    prod = 1
    for sp in _check_sp(mult_sp, "mult_sp"):
        prod *= 10 ** (2 * sp)
    return prod + 2 * sum(10**sp for sp in _check_sp(add_sp, "add_sp"))


def check_plaintext_space(p: int, mult_sp: Sequence[int], add_sp: Sequence[int]) -> int:
    """Return the bound; raise PlaintextOverflowError when p ≤ bound."""
    bound = paper_plaintext_bound(mult_sp, add_sp)
    if int(p) <= bound:
        raise PlaintextOverflowError(
            f"plaintext space p = {int(p)} is too small: the paper's bound for"
            f" mult_sp={list(mult_sp)}, add_sp={list(add_sp)} requires p > {bound}"
        )
    return bound

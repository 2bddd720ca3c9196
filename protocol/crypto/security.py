"""Estimated security of LWE parameter sets: primal uSVP, core-SVP cost model.

For BKZ block size β the root-Hermite factor is δ(β) = (β/(2πe)·(πβ)^(1/β))^(1/(2(β−1))).
With m samples the primal attack embeds into dimension d = n + m + 1 and succeeds (GSA,
"2016 estimate") when σ·√β <= δ^(2β−d−1)·Vol^(1/d), Vol = q^m (·ν^n for a secret rescaled as
Bai–Galbraith suggest when it is narrower than the error, ν = σ_e/σ_s). We take the smallest β
over m and report core-SVP cost 2^(0.292·β) (classical sieving), as the HomomorphicEncryption.org
standard does. A uniform secret in Z_q is as hard as a secret drawn like the error (normal form),
so it is treated as σ_s = σ_e.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Final

CLASSICAL_SIEVE_EXPONENT: Final = 0.292
_BETA_MIN: Final = 2


def delta(beta: int) -> float:
    """Root-Hermite factor δ(β) of BKZ-β."""
    b = float(beta)
    if beta < 40:
        # The asymptotic formula is meaningless for tiny β; interpolate towards δ(2) ≈ 1.0219.
        b40 = 40.0
        d40 = (b40 / (2 * math.pi * math.e) * (math.pi * b40) ** (1 / b40)) ** (1 / (2 * (b40 - 1)))
        return 1.0219 + (d40 - 1.0219) * (b - 2) / 38
    return (b / (2 * math.pi * math.e) * (math.pi * b) ** (1 / b)) ** (1 / (2 * (b - 1)))


@dataclass(frozen=True)
class SecurityEstimate:
    """Result of the primal-uSVP estimate.

    >>> est = estimate_security(1024, 2**29, 3.2, 3.2)
    >>> 118 < est.bits_he_standard < 140
    True
    """

    beta: int
    samples: int
    #: core-SVP cost 0.292·β (conservative; what this project quotes)
    bits: float
    #: the cost model behind the HomomorphicEncryption.org tables: 0.292β + 16.4 + log2(8d)
    bits_he_standard: float

    @property
    def label(self) -> str:
        """Human summary, e.g. '≈ 2^128 (β = 438)'."""
        if self.bits < 32:
            return f"≈ 2^{self.bits:.0f} (β = {self.beta}): demonstration only, no security"
        return f"≈ 2^{self.bits:.0f} (β = {self.beta})"


@lru_cache(maxsize=256)
def estimate_security(n: int, q: int, sigma_e: float, sigma_s: float) -> SecurityEstimate:
    """Smallest-β primal uSVP estimate for LWE(n, q, σ_e) with secret width σ_s."""
    log_q = math.log(q)
    nu = max(1.0, sigma_e / sigma_s) if sigma_s > 0 else 1.0
    best: tuple[int, int] | None = None
    m_max = max(2 * n, 16)
    for m in _sample_grid(m_max):
        d = n + m + 1
        log_vol = (m * log_q + n * math.log(nu)) / d
        beta = _smallest_beta(d, log_vol, sigma_e)
        if beta is not None and (best is None or beta < best[0]):
            best = (beta, m)
    if best is None:
        beta, m = n + m_max + 1, m_max
    else:
        beta, m = best
    core = CLASSICAL_SIEVE_EXPONENT * beta
    he_std = core + 16.4 + math.log2(8 * (n + m + 1))
    return SecurityEstimate(beta=beta, samples=m, bits=core, bits_he_standard=he_std)


def _sample_grid(m_max: int) -> list[int]:
    """Sample counts to try: dense at small m, geometric beyond."""
    grid = set(range(1, min(m_max, 64) + 1))
    m = 64.0
    while m < m_max:
        grid.add(int(m))
        m *= 1.03
    grid.add(m_max)
    return sorted(grid)


def _smallest_beta(d: int, log_vol: float, sigma: float) -> int | None:
    """Smallest β in [2, d] meeting σ√β <= δ(β)^(2β−d−1)·exp(log_vol), or None."""

    def ok(beta: int) -> bool:
        lhs = math.log(sigma) + 0.5 * math.log(beta)
        rhs = (2 * beta - d - 1) * math.log(delta(beta)) + log_vol
        return lhs <= rhs

    if not ok(d):
        return None
    lo, hi = _BETA_MIN, d
    if ok(lo):
        return lo
    # The condition is monotone in β over the range that matters; bisect for the first success.
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if ok(mid):
            hi = mid
        else:
            lo = mid
    return hi

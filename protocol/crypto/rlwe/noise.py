"""Noise of the RLWE/RGSW family: each product, the law's deepest chain, and the planner.

An RLWE ciphertext c = (b, a) of the message polynomial x has phase b + a·s = Δ·x + e (mod Q)
and decrypts exactly while every coefficient of e lies in (−Δ/2, Δ/2). Bounds are per
coefficient (‖·‖∞), as :class:`protocol.crypto.noise.NoiseBound`: an exact worst case and a
variance.

* fresh Enc: |e_i| <= ⌈12σ⌉, Var = σ².
* external product RGSW(m) ⊠ c with m an integer, |m| <= M: the result's phase is
  m·(Δx + e_c) + Σ_i b_i·e_i + Σ_i a_i·e'_i, where b_i, a_i are the gadget digits of c's parts
  and e_i, e'_i the fresh errors of the 2d rows of Z. One coefficient of a negacyclic product of
  a digit polynomial (|coeff| <= D_i) with an error polynomial (|coeff| <= E) is a signed sum of
  n products, so

      worst' = M·worst + 2·n·E·Σ_i D_i,       Var' = M²·Var + 2·n·σ²·Σ_i E[d_i²]

  (Z is fresh and independent of c, its errors have mean 0, so no cross terms).
* addition of independent ciphertexts adds worst cases and variances.

:func:`plan` picks, for a ring degree and a bound on log2 Q, the RNS primes and the gadget
(base, digit count) with the fewest NTTs per external product whose worst case holds the chain.

>>> from protocol.crypto.rlwe.params import get_ring_preset
>>> ps = get_ring_preset("rlwe-4096")
>>> fits(ps, chain(ps, LAW_CHAIN)), round(margin_bits(ps, chain(ps, LAW_CHAIN)), 1)
(True, 2.4)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

from protocol.crypto.errors import NoiseBudgetError, ParameterError
from protocol.crypto.noise import DEFAULT_EPS, NoiseBound
from protocol.crypto.rlwe.params import (
    PRESET_NTT_ORDER,
    PRIME_BITS_MAX,
    T_DEFAULT,
    RingParamSet,
)
from protocol.crypto.rlwe.primes import ntt_primes_below

#: plaintext bounds of the control law's deepest chain, innermost first: Enc(ē or μ̄) ×_C z̃̄
#: (‖z‖⁻¹ <= 10^3) ×_C z̄ (<= 10^4) ×_C c̄ (gains <= 10); protocol.control.encoding's
#: DEFAULT_MULTIPLIERS (a test keeps the two equal)
LAW_CHAIN: Final = (10**3, 10**4, 10)
#: the packed law (docs/crypto.md §7.9) multiplies by RGSW(X^σ·(z̄_x + z̄_y·X)) first: a
#: polynomial M adds M·e to the noise, |(M·e)_i| <= ‖M‖₁·‖e‖∞, and ‖X^σ·(z̄_x + z̄_y·X)‖₁ <=
#: 2·10^4; then z̃̄ (10^3), then the sum over the agent's edges, then c̄ (10)
PACKED_LAW_CHAIN: Final = (2 * 10**4, 10**3, 10)
#: the planner's least worst-case margin log2((Δ/2)/worst)
MIN_MARGIN_BITS: Final = 1.0


def fresh(params: RingParamSet) -> NoiseBound:
    """A fresh Enc: |e_i| <= ⌈12σ⌉, Var = σ²."""
    return NoiseBound(params.error_max, params.sigma**2)


def product_term(params: RingParamSet) -> NoiseBound:
    """What one external product adds: Σ_i b_i·e_i + a_i·e'_i over the 2d rows of Z."""
    n, err = params.n, params.error_max
    worst = 2 * n * err * sum(params.digit_bounds())
    variance = 2 * n * params.sigma**2 * math.fsum(params.digit_mean_squares())
    return NoiseBound(worst, variance)


def external_product(params: RingParamSet, multiplier_bound: int, x: NoiseBound) -> NoiseBound:
    """Noise of RGSW(m) ⊠ c for an integer |m| <= multiplier_bound and c with bound x."""
    m = abs(int(multiplier_bound))
    term = product_term(params)
    return NoiseBound(m * x.worst + term.worst, m * m * x.variance + term.variance)


def add(*bounds: NoiseBound) -> NoiseBound:
    """Noise of a sum of ciphertexts with independent noises."""
    return NoiseBound(sum(b.worst for b in bounds), math.fsum(b.variance for b in bounds))


def chain(
    params: RingParamSet, multiplier_bounds: Sequence[int], start: NoiseBound | None = None
) -> NoiseBound:
    """Noise of Enc(·) ⊠ RGSW's with these plaintext bounds, innermost first."""
    x = start if start is not None else fresh(params)
    for m in multiplier_bounds:
        x = external_product(params, m, x)
    return x


def law_chain(params: RingParamSet) -> NoiseBound:
    """Noise of the control law's deepest chain Enc(ē) ⊠ z̃̄ ⊠ z̄ ⊠ c̄."""
    return chain(params, LAW_CHAIN)


def packed_bounds(multiplier_bounds: Sequence[int]) -> tuple[int, ...]:
    """The packed law's bounds, in its order, from the integer chain's (z̃̄, z̄, c̄).

    The packed step multiplies by z̄_x + z̄_y·X (‖·‖₁ <= twice z̄'s bound) first, then z̃̄,
    then c̄ (§7.9).
    """
    b = [abs(int(m)) for m in multiplier_bounds]
    if len(b) != 3:
        raise ValueError(f"the law's chain has 3 multipliers (z̃̄, z̄, c̄), got {len(b)}")
    return (2 * b[1], b[0], b[2])


def packed_law_chain(
    params: RingParamSet, multiplier_bounds: Sequence[int] = LAW_CHAIN, edges: int = 1
) -> NoiseBound:
    """Noise of a packed step's results (§7.9): A ⊠ z̄ ⊠ z̃̄ per edge, summed over ``edges``, ⊠ c̄.

    Each edge's z̄ ⊠ z̃̄ product has its own fresh Z's, so the edges' noises are independent
    and their worst cases and variances add before the gain product.
    """
    z, zi, c = packed_bounds(multiplier_bounds)
    one = external_product(params, zi, external_product(params, z, fresh(params)))
    return external_product(params, c, add(*([one] * max(1, int(edges)))))


def fits(params: RingParamSet, bound: NoiseBound) -> bool:
    """True when the worst case guarantees exact decryption: 2·worst < Δ."""
    return 2 * bound.worst < params.delta


def margin_bits(params: RingParamSet, bound: NoiseBound) -> float:
    """log2((Δ/2)/worst): bits of noise budget the worst case leaves."""
    if bound.worst == 0:
        return math.inf
    return math.log2(params.delta) - 1 - math.log2(bound.worst)


def high_probability_bound(bound: NoiseBound, eps: float = DEFAULT_EPS) -> float:
    """t with P(|e_i| >= t) <= eps (sub-Gaussian tail, variance as proxy), capped at worst."""
    return min(float(bound.worst), math.sqrt(2.0 * bound.variance * math.log(2.0 / eps)))


def check_noise_budget(params: RingParamSet, bound: NoiseBound, what: str = "result") -> None:
    """Raise NoiseBudgetError unless the worst case stays below Δ/2."""
    if not fits(params, bound):
        raise NoiseBudgetError(
            f"{what}: worst-case noise {bound.worst} is not below Δ/2 = {params.delta // 2} "
            f"({params.name!r})"
        )


# -- the planner -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Plan:
    """The planner's choice for one ring degree."""

    params: RingParamSet
    #: forward + inverse NTTs of one external product: k·(2d + 2)
    ntts: int
    chain: NoiseBound
    margin_bits: float


def ntts_per_product(k: int, digits: int) -> int:
    """NTTs of one external product: 2d digit polynomials forward and 2 results back, per prime."""
    return k * (2 * digits + 2)


def plan(
    n: int,
    max_log_q: int,
    *,
    name: str = "planned",
    t: int = T_DEFAULT,
    multiplier_bounds: Sequence[int] = LAW_CHAIN,
    sigma: float = 3.2,
    min_margin_bits: float = MIN_MARGIN_BITS,
    max_primes: int = 4,
    ntt_order: int = PRESET_NTT_ORDER,
) -> Plan:
    """Primes and gadget with the fewest NTTs per ×_C whose chain fits with the margin.

    For every prime count k (each prime below 2^62), the primes are the largest q ≡ 1 mod
    ``ntt_order`` below 2^(max_log_q/k), so Q <= 2^max_log_q; for every digit count d the base is
    B = 2^⌈log2 Q / d⌉. Among the (k, d) whose worst-case chain noise leaves at least
    ``min_margin_bits`` below Δ/2, the one with the fewest NTTs wins (ties: the larger margin).
    """
    best: Plan | None = None
    for k in range(1, max_primes + 1):
        bound = _kth_root_floor(1 << max_log_q, k)
        bound = min(bound, 1 << PRIME_BITS_MAX)
        try:
            primes = ntt_primes_below(bound, ntt_order, k)
        except ValueError:
            continue
        big_q = math.prod(primes)
        for d in range(1, 65):
            base_bits = -(-(big_q - 1).bit_length() // d)
            if base_bits > 61 or (1 << base_bits) ** d < big_q:
                continue
            try:
                ps = RingParamSet(
                    name=name,
                    n=n,
                    primes=primes,
                    t=t,
                    base_bits=base_bits,
                    digits=d,
                    sigma=sigma,
                )
            except (ParameterError, ValueError):
                continue
            noise = chain(ps, multiplier_bounds)
            margin = margin_bits(ps, noise)
            if margin < min_margin_bits:
                continue
            cand = Plan(ps, ntts_per_product(k, d), noise, margin)
            if best is None or (cand.ntts, -cand.margin_bits) < (best.ntts, -best.margin_bits):
                best = cand
            break  # more digits only cost more NTTs at this k
    if best is None:
        raise NoiseBudgetError(
            f"no primes/gadget at n = {n}, log2 Q <= {max_log_q} hold the chain "
            f"{list(multiplier_bounds)} with a {min_margin_bits}-bit margin"
        )
    return best


def max_log_q_for_core_svp(n: int, bits: float, sigma: float = 3.2) -> int:
    """The largest integer log2 Q at which the core-SVP estimate is still >= ``bits``."""
    from protocol.crypto.security import estimate_security

    lo, hi = 1, 62 * 8
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if estimate_security(n, 1 << mid, sigma, math.sqrt(2 / 3)).bits >= bits:
            lo = mid
        else:
            hi = mid
    return lo


def _kth_root_floor(x: int, k: int) -> int:
    """⌊x^(1/k)⌋ exactly (bisection on Python ints)."""
    lo, hi = 0, 1 << (x.bit_length() // k + 1)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if mid**k <= x:
            lo = mid
        else:
            hi = mid
    return lo

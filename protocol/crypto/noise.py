"""Noise budget of chains of ×_C and additions: worst case and variance, tails, growth, L.

A ciphertext c of m carries the noise e = ((c·s) mod q) − L·m (see ``Context.noise``); it
decrypts correctly while e ∈ [−L/2, L/2). The rules below track, for every intermediate result,
a :class:`NoiseBound`: a worst-case bound on |e| (exact integer arithmetic, never exceeded) and
the variance of e (for high-probability statements).

* fresh Enc: |e| <= error_max, Var = σ_e².
* ×_C by Enc2(m) with |m| <= M: D(c)·(m·R + O) = m·c + D(c)·O, so the new noise is
  m·e_c + Σ_r d_r·e_O,r over the l·(N+1) rows of O; hence
  worst' = M·worst + rows·digit_max·error_max and Var' = M²·Var + rows·E[d²]·σ_e²
  (O is fresh and independent of c, so the digits and its noise are uncorrelated).
* addition of independent ciphertexts: worst and variance add.

>>> from protocol.crypto.params import get_preset
>>> ps = get_preset("paper")
>>> b = chain(ps, [10**3, 10**4, 10])
>>> b.worst, 2 * b.worst < ps.L
(33762613600, True)
>>> smallest_L(ps, [10**3, 10**4, 10]) == ps.L
True
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Final, Literal

from protocol.crypto.errors import NoiseBudgetError, ParameterError, PlaintextOverflowError
from protocol.crypto.params import L_MAX, ParamSet

Criterion = Literal["worst", "hp"]

#: default failure probability of the high-probability statements (per evaluated ciphertext)
DEFAULT_EPS: Final = 2.0**-40


@dataclass(frozen=True, slots=True)
class NoiseBound:
    """Worst-case |noise| (never exceeded) and noise variance of one ciphertext entry."""

    worst: int
    variance: float

    def __post_init__(self) -> None:
        if self.worst < 0 or not self.variance >= 0:
            raise ValueError(f"noise bound needs worst >= 0 and variance >= 0, got {self}")

    @classmethod
    def fresh(cls, params: ParamSet) -> NoiseBound:
        """The noise of a fresh Enc: |e| <= error_max, Var = σ_e²."""
        return fresh(params)

    @property
    def sigma(self) -> float:
        """Standard deviation √Var."""
        return math.sqrt(self.variance)

    def __add__(self, other: NoiseBound) -> NoiseBound:
        return add(self, other)


def fresh(params: ParamSet) -> NoiseBound:
    """The noise of a fresh Enc: |e| <= error_max, Var = σ_e²."""
    return NoiseBound(params.error_max, params.error_sigma**2)


def mult_term(params: ParamSet) -> NoiseBound:
    """The noise D(c)·O that one ×_C adds: rows·digit_max·error_max, rows·E[d²]·σ_e²."""
    rows = params.rows
    return NoiseBound(
        rows * params.digit_max * params.error_max,
        rows * params.digit_mean_square * params.error_sigma**2,
    )


def mult(params: ParamSet, multiplier_bound: int, x: NoiseBound) -> NoiseBound:
    """Noise of Enc2(m) ×_C c for |m| <= multiplier_bound and c with noise bound x."""
    m = abs(int(multiplier_bound))
    term = mult_term(params)
    return NoiseBound(m * x.worst + term.worst, m * m * x.variance + term.variance)


def add(*bounds: NoiseBound) -> NoiseBound:
    """Noise of a sum (or difference) of ciphertexts with independent noises."""
    # Correlated operands (the same ciphertext twice) are not independent: use scale for those.
    return NoiseBound(sum(b.worst for b in bounds), math.fsum(b.variance for b in bounds))


def scale(x: NoiseBound, factor: int) -> NoiseBound:
    """Noise of k·c (c added to itself |k| times, or its negation): |k|·worst, k²·Var."""
    k = abs(int(factor))
    return NoiseBound(k * x.worst, k * k * x.variance)


def chain(
    params: ParamSet, multiplier_bounds: Sequence[int], start: NoiseBound | None = None
) -> NoiseBound:
    """Noise of Enc(·) ×_C by Enc2's with these plaintext bounds, in order."""
    x = start if start is not None else fresh(params)
    for m in multiplier_bounds:
        x = mult(params, m, x)
    return x


def fits(params: ParamSet, bound: NoiseBound) -> bool:
    """True when the worst case guarantees correct decryption: worst < L/2."""
    return 2 * bound.worst < params.L


def margin_bits(params: ParamSet, bound: NoiseBound) -> float:
    """log2((L/2)/worst): how many bits of noise budget the worst case leaves."""
    if bound.worst == 0:
        return math.inf
    return math.log2(params.L) - 1 - math.log2(bound.worst)


def failure_probability(params: ParamSet, bound: NoiseBound) -> float:
    """Probability bound that |noise| >= L/2 (a wrong decryption).

    0 when the worst case is below L/2; otherwise the sub-Gaussian tail
    2·exp(−(L/2)²/(2·Var)) with the variance as the proxy (the CLT regime of a sum of many
    independent bounded terms), capped at 1.
    """
    if fits(params, bound):
        return 0.0
    if bound.variance == 0:
        return 1.0
    half = params.L / 2
    return min(1.0, 2.0 * math.exp(-(half * half) / (2.0 * bound.variance)))


def failure_log2(params: ParamSet, bound: NoiseBound) -> float:
    """log2 of :func:`failure_probability` without underflow (−inf when it is 0)."""
    if fits(params, bound):
        return -math.inf
    if bound.variance == 0:
        return 0.0
    half = params.L / 2
    return min(0.0, 1.0 - (half * half) / (2.0 * bound.variance) / math.log(2))


def high_probability_bound(bound: NoiseBound, eps: float = DEFAULT_EPS) -> float:
    """t with P(|noise| >= t) <= eps: √(2·Var·ln(2/eps)), never above the worst case."""
    if not 0 < eps < 1:
        raise ValueError(f"eps must lie in (0, 1), got {eps}")
    return min(float(bound.worst), math.sqrt(2.0 * bound.variance * math.log(2.0 / eps)))


def evolve_steps_worst(params: ParamSet, per_step: NoiseBound, start: NoiseBound) -> int:
    """Steps t an accumulating state stays decryptable in the worst case.

    The state's noise after t steps is at most start.worst + t·per_step.worst (each step adds a
    term and never amplifies the old noise); this returns the largest t with that below L/2
    (0 if the start already fails).
    """
    if 2 * start.worst >= params.L:
        return 0
    if per_step.worst == 0:
        raise ValueError("per-step noise is zero: the state never fails")
    # largest t with 2·(s + t·w) < L, i.e. t < (L − 2s)/(2w)
    room = params.L - 2 * start.worst
    return (room - 1) // (2 * per_step.worst)


def evolve_steps_hp(
    params: ParamSet, per_step: NoiseBound, start: NoiseBound, eps: float = DEFAULT_EPS
) -> int:
    """Steps t the state stays decryptable with probability >= 1 − eps (random-walk growth).

    With independent zero-mean per-step noise (a fresh Enc2 each step) the state's variance is
    Var_0 + t·Var_step, so its high-probability bound grows like √t; this returns the largest t
    with √(2·(Var_0 + t·Var_step)·ln(2/eps)) < L/2, and never less than the worst-case count.
    The sub-Gaussian maximal inequality makes eps cover every step up to t, not just the last.
    Reusing one Enc2 every step correlates the steps (and digits with a non-zero mean then drift
    linearly): use :func:`evolve_steps_worst` in that case.
    """
    worst_steps = evolve_steps_worst(params, per_step, start)
    if 2 * start.worst >= params.L and 2 * high_probability_bound(start, eps) >= params.L:
        return 0
    if per_step.variance == 0:
        raise ValueError("per-step noise variance is zero: the state never fails")
    half = params.L / 2
    budget = half * half / (2.0 * math.log(2.0 / eps))  # the largest admissible variance
    if budget <= start.variance:
        return worst_steps
    t = math.floor((budget - start.variance) / per_step.variance)
    # strict inequality at the boundary
    if start.variance + t * per_step.variance >= budget:
        t -= 1
    return max(worst_steps, t)


def _bound_ok(params: ParamSet, bound: NoiseBound, criterion: Criterion, eps: float) -> bool:
    if criterion == "worst":
        return fits(params, bound)
    if criterion == "hp":
        return 2 * high_probability_bound(bound, eps) < params.L
    raise ValueError(f"criterion must be 'worst' or 'hp', got {criterion!r}")


def smallest_L(
    params: ParamSet,
    multiplier_bounds: Sequence[int] = (),
    base_of_L: int = 10,
    criterion: Criterion = "worst",
    eps: float = DEFAULT_EPS,
    bound_fn: Callable[[ParamSet], NoiseBound] | None = None,
) -> int:
    """The smallest power of ``base_of_L`` L for which the chain's noise stays below L/2.

    ``params`` supplies everything but L (its L is ignored). Since rows = l·(N+1) and
    l = ⌈log_B(L·p)⌉ depend on L, every candidate is evaluated with its own q. ``bound_fn``
    replaces the chain by any computation (it receives the candidate parameter set).
    """
    if base_of_L < 2:
        raise ValueError(f"base_of_L must be >= 2, got {base_of_L}")
    compute = bound_fn or (lambda ps: chain(ps, multiplier_bounds))
    lscale = base_of_L
    # A candidate must at least hold the fresh noise (the parameter set refuses smaller L).
    while lscale <= 2 * params.error_max:
        lscale *= base_of_L
    while lscale < L_MAX:
        try:
            candidate = params.replace(L=lscale)
        except ParameterError as exc:
            raise NoiseBudgetError(
                f"no admissible L = {lscale} for {params.name!r}: {exc}"
            ) from None
        if _bound_ok(candidate, compute(candidate), criterion, eps):
            return lscale
        lscale *= base_of_L
    raise NoiseBudgetError(
        f"no power of {base_of_L} below 2^60 holds the noise of {params.name!r} "
        f"({criterion} criterion, multipliers {list(multiplier_bounds)})"
    )


def check_noise_budget(params: ParamSet, bound: NoiseBound, what: str = "result") -> None:
    """Raise NoiseBudgetError unless the worst case stays below L/2."""
    if not fits(params, bound):
        raise NoiseBudgetError(
            f"{what}: worst-case noise {bound.worst} is not below L/2 = {params.L / 2:.6g} "
            f"(L = {params.L}, {params.name!r})"
        )


def check_plaintext_bound(params: ParamSet, bound: int, what: str = "plaintext") -> int:
    """Raise PlaintextOverflowError unless every value in [−bound, bound] lies in Z_p."""
    b = abs(int(bound))
    # Z_p = [−⌊p/2⌋, p − ⌊p/2⌋) holds [−b, b] exactly when 2b < p.
    if 2 * b >= params.p:
        raise PlaintextOverflowError(
            f"{what} bound {b} does not fit Z_p: needs 2·{b} < p = {params.p} ({params.name!r})"
        )
    return b


def check_product_bound(params: ParamSet, bounds: Iterable[int]) -> int:
    """Raise PlaintextOverflowError unless |Π m_i| <= Π bounds fits Z_p; returns the product."""
    factors = [abs(int(b)) for b in bounds]
    product = math.prod(factors)
    if 2 * product >= params.p:
        shown = " · ".join(str(f) for f in factors) or "1"
        raise PlaintextOverflowError(
            f"product bound {shown} = {product} would wrap: needs 2·{product} < p = {params.p} "
            f"({params.name!r})"
        )
    return product

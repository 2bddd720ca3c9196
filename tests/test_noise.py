"""Tests of protocol.crypto.noise: the rules' numbers, the derived L, and real measured noise."""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Final

import numpy as np
import pytest

from protocol.crypto import noise as nz
from protocol.crypto.errors import NoiseBudgetError, PlaintextOverflowError
from protocol.crypto.lwe import Ciphertext, Context
from protocol.crypto.noise import NoiseBound
from protocol.crypto.params import PRESETS, ParamSet, get_preset
from protocol.crypto.rng import CryptoRng
from protocol.crypto.secret import SecretContext, SecretKey

#: the control law's deepest chain: Enc(·) ×_C Enc2 of bounds z̃̄ = 10^3, z̄ = 10^4, c̄ = 10
CONTROL_CHAIN: Final = (10**3, 10**4, 10)
PAPER: Final = [name for name in PRESETS if name.startswith("paper")]

#: small-N stand-ins of every preset (same p, L, base, error) and the chain each can carry
SMALL: Final = [f"{name}@N10" for name in PAPER] + ["fast@N16", "u64@N16"]
PATHS: Final = [False, True]


def chain_for(ps: ParamSet) -> tuple[int, ...]:
    """The control chain where it fits, a shorter one for u64 (whose p is 2^24)."""
    return CONTROL_CHAIN if ps.p > 10**10 else (100, 100, 3)


@lru_cache(maxsize=32)
def context(name: str, limbs: bool) -> Context:
    """One Context per (preset, path), shared by the tests of this module."""
    return SecretContext(get_preset(name), prefer_limbs=limbs)


class FixedPool:
    """A stand-in ZeroPool handing out a known block O (so its noise can be measured)."""

    def __init__(self, block: np.ndarray) -> None:
        self.block = block

    def take(self, count: int) -> np.ndarray:
        assert count == self.block.shape[0]
        return self.block.copy()


def run_chain(
    ctx: Context, sk: SecretKey, rng: CryptoRng, bounds: tuple[int, ...], samples: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Enc(x) ×_C Enc2(±b_1) ×_C … for ``samples`` random x: (expected, Dec, noise)."""
    ps = ctx.params
    x_bound = (ps.p // 2 - 1) // math.prod(bounds)
    x = rng.uniform_symmetric(min(x_bound, 10**6), samples)
    c = ctx.enc(sk, x, rng)
    expected = x.astype(object)
    for b in bounds:
        # |m| = b exactly (random sign): the multiplier bound is attained
        m = (2 * rng.uniform_below(2, samples) - 1) * b
        c = ctx.mult(ctx.enc2(sk, m, rng), c)
        expected = expected * m.astype(object)
    got, e = ctx.dec_with_noise(sk, c)
    return expected, got, e


# -- the rules, in numbers ---------------------------------------------------------------
def test_fresh_is_error_bound_and_variance() -> None:
    ps = get_preset("paper")
    b = nz.fresh(ps)
    assert b == NoiseBound.fresh(ps)
    assert b.worst == 100
    assert b.variance == pytest.approx(100 * 101 / 3)
    g = nz.fresh(get_preset("fast"))
    assert g.worst == 39  # ⌈12·3.2⌉
    assert g.variance == pytest.approx(3.2**2)


def test_mult_rule_numbers() -> None:
    ps = get_preset("paper")  # rows = 24·11 = 264, digits 0..9, E[d²] = 28.5
    b = nz.mult(ps, 1000, nz.fresh(ps))
    assert b.worst == 1000 * 100 + 264 * 9 * 100 == 337_600
    assert b.variance == pytest.approx(1000**2 * 100 * 101 / 3 + 264 * 28.5 * 100 * 101 / 3)
    assert nz.mult(ps, -1000, nz.fresh(ps)) == b  # only |m| matters
    assert nz.mult_term(ps).worst == 237_600


def test_add_and_scale() -> None:
    a, b = NoiseBound(3, 2.0), NoiseBound(5, 7.0)
    assert nz.add(a, b) == a + b == NoiseBound(8, 9.0)
    assert nz.add(a, b, b) == NoiseBound(13, 16.0)
    assert nz.scale(a, -4) == NoiseBound(12, 32.0)
    with pytest.raises(ValueError):
        NoiseBound(-1, 0.0)


def test_chain_is_successive_mult() -> None:
    ps = get_preset("paper")
    step = nz.fresh(ps)
    for m in CONTROL_CHAIN:
        step = nz.mult(ps, m, step)
    assert nz.chain(ps, CONTROL_CHAIN) == step
    assert step.worst == 33_762_613_600
    assert nz.chain(ps, ()) == nz.fresh(ps)


def test_failure_probability() -> None:
    ps = get_preset("paper")
    assert nz.failure_probability(ps, NoiseBound(ps.L // 2 - 1, 1e30)) == 0.0
    assert nz.failure_log2(ps, NoiseBound(ps.L // 2 - 1, 1e30)) == -math.inf
    # worst case too large: the sub-Gaussian tail 2·exp(−(L/2)²/(2·Var))
    var = (ps.L / 2) ** 2 / (2 * 10)
    p = nz.failure_probability(ps, NoiseBound(ps.L, var))
    assert p == pytest.approx(2 * math.exp(-10))
    assert nz.failure_log2(ps, NoiseBound(ps.L, var)) == pytest.approx(math.log2(p))
    assert nz.failure_probability(ps, NoiseBound(ps.L, 1e40)) == 1.0


def test_high_probability_bound() -> None:
    b = NoiseBound(10**9, 100.0)
    assert nz.high_probability_bound(b, 1e-6) == pytest.approx(math.sqrt(200 * math.log(2e6)))
    assert nz.high_probability_bound(NoiseBound(5, 100.0), 1e-6) == 5.0  # capped at worst
    with pytest.raises(ValueError):
        nz.high_probability_bound(b, 0.0)


def test_evolve_steps_worst_numbers() -> None:
    ps = get_preset("paper")  # L = 10^11: L/2 = 5·10^10
    start, step = NoiseBound(100, 1.0), NoiseBound(237_600, 1.0)
    t = nz.evolve_steps_worst(ps, step, start)
    assert 100 + t * 237_600 < ps.L // 2 <= 100 + (t + 1) * 237_600
    assert t == 210_437
    assert nz.evolve_steps_worst(ps, step, NoiseBound(ps.L // 2, 1.0)) == 0


def test_evolve_steps_hp_random_walk() -> None:
    ps = get_preset("paper")
    step = nz.mult_term(ps)
    start = nz.fresh(ps)
    eps = 2.0**-40
    t = nz.evolve_steps_hp(ps, step, start, eps)
    hp = nz.high_probability_bound
    assert 2 * hp(NoiseBound(10**30, start.variance + t * step.variance), eps) < ps.L
    assert 2 * hp(NoiseBound(10**30, start.variance + (t + 1) * step.variance), eps) >= ps.L
    # √t growth outlasts the linear worst case by orders of magnitude
    assert t > 1000 * nz.evolve_steps_worst(ps, step, start)


def test_smallest_L_iterates_rows() -> None:
    ps = get_preset("paper")
    # rows = l·(N+1) follows q = L·p: the answer is evaluated with its own l
    L = nz.smallest_L(ps, CONTROL_CHAIN)
    assert nz.fits(ps.replace(L=L), nz.chain(ps.replace(L=L), CONTROL_CHAIN))
    smaller = ps.replace(L=L // 10)
    assert smaller.n_digits == ps.n_digits - 1
    assert not nz.fits(smaller, nz.chain(smaller, CONTROL_CHAIN))
    with pytest.raises(NoiseBudgetError, match="no power of 10"):
        nz.smallest_L(ps, (10**8,) * 4)
    custom = nz.smallest_L(ps, bound_fn=lambda s: nz.add(*[nz.chain(s, CONTROL_CHAIN)] * 4))
    assert custom == 10**12


@pytest.mark.parametrize("name", PAPER)
def test_paper_L_literal_is_smallest_for_control_chain(name: str) -> None:
    ps = get_preset(name)
    assert nz.smallest_L(ps, CONTROL_CHAIN, base_of_L=10, criterion="worst") == ps.L
    assert nz.fits(ps, nz.chain(ps, CONTROL_CHAIN))


def test_paper_L_values() -> None:
    assert [get_preset(n).L for n in PAPER] == [10**11] + [10**12] * 4


def test_fast_control_chain_fits_with_margin() -> None:
    ps = get_preset("fast")
    b = nz.chain(ps, CONTROL_CHAIN)
    assert b.worst == 786_030_833_452_800  # ≈ 2^49.48
    assert 2 * b.worst < ps.L
    assert nz.margin_bits(ps, b) == pytest.approx(3.518, abs=1e-3)
    assert nz.smallest_L(ps, CONTROL_CHAIN, base_of_L=2) == 2**51
    assert nz.check_product_bound(ps, [10**4, *CONTROL_CHAIN]) == 10**12


def test_u64_cannot_hold_control_chain() -> None:
    ps = get_preset("u64")
    assert not nz.fits(ps, nz.chain(ps, CONTROL_CHAIN))
    with pytest.raises(PlaintextOverflowError):
        nz.check_product_bound(ps, CONTROL_CHAIN)


def test_check_product_bound_messages() -> None:
    ps = get_preset("paper")  # p = 10^13
    assert nz.check_product_bound(ps, [10**3, 10**4, 10**5]) == 10**12
    with pytest.raises(PlaintextOverflowError, match=r"1000 · 10000 · 1000000 = 10000000000000"):
        nz.check_product_bound(ps, [10**3, -(10**4), 10**6])
    assert nz.check_plaintext_bound(ps, 5 * 10**12 - 1) == 5 * 10**12 - 1
    with pytest.raises(PlaintextOverflowError, match="5000000000000"):
        nz.check_plaintext_bound(ps, 5 * 10**12)
    with pytest.raises(NoiseBudgetError, match="100000000000"):
        nz.check_noise_budget(ps, NoiseBound(ps.L // 2, 0.0))


def test_product_overflow_wraps_silently_without_the_guard() -> None:
    ctx = context("paper", False)
    rng = CryptoRng.from_seed(11)
    sk = ctx.keygen(rng)
    m1, m2 = 10**7, 10**6  # 10^13 = p: wraps to 0
    with pytest.raises(PlaintextOverflowError):
        nz.check_product_bound(ctx.params, [m1, m2])
    out = ctx.dec(sk, ctx.mult(ctx.enc2(sk, [m1], rng), ctx.enc(sk, [m2], rng)))
    assert out.tolist() == [0]


# -- measured noise of real ciphertexts ----------------------------------------------------
@pytest.mark.parametrize("limbs", PATHS, ids=["default", "limbs"])
@pytest.mark.parametrize("name", ["paper", "fast@N16", "u64@N16"])
def test_mult_noise_is_exactly_m_e_plus_digits_dot_o(name: str, limbs: bool) -> None:
    ctx = context(name, limbs)
    ps = ctx.params
    rng = CryptoRng.from_seed(f"identity/{name}")
    sk = ctx.keygen(rng)
    n = 32
    c = ctx.enc(sk, rng.uniform_symmetric(50, n), rng)
    e_c = ctx.noise(sk, c)
    o = ctx.enc_zero_block(sk, n, rng)
    e_o = ctx.noise(sk, Ciphertext(ps, o))  # (n, rows): the fresh noise of O's rows
    m = rng.uniform_symmetric(1000, n)
    out = ctx.mult(ctx.enc2(sk, m, pool=FixedPool(o)), c)
    d = ctx.digits(c).astype(object)
    predicted = m.astype(object) * e_c.astype(object) + (d * e_o.astype(object)).sum(axis=1)
    assert [int(v) for v in ctx.noise(sk, out)] == [int(v) for v in predicted]


@pytest.mark.parametrize("limbs", PATHS, ids=["default", "limbs"])
@pytest.mark.parametrize("name", SMALL)
def test_worst_case_never_exceeded_small_n(name: str, limbs: bool) -> None:
    ctx = context(name, limbs)
    ps = ctx.params
    bounds = chain_for(ps)
    nz.check_product_bound(ps, bounds)
    rng = CryptoRng.from_seed(f"worst/{name}/{limbs}")
    sk = ctx.keygen(rng)
    expected, got, e = run_chain(ctx, sk, rng, bounds, samples=32)
    assert [int(v) for v in got] == [int(v) for v in expected]
    worst = nz.chain(ps, bounds).worst
    assert 2 * worst < ps.L
    assert int(np.abs(e).max()) <= worst
    # every intermediate step is bounded too (prefix chains)
    for k in range(1, len(bounds)):
        _, _, ek = run_chain(ctx, sk, rng, bounds[:k], samples=8)
        assert int(np.abs(ek).max()) <= nz.chain(ps, bounds[:k]).worst


@pytest.mark.parametrize("name", ["paper-N30", "u64"])
def test_worst_case_never_exceeded_full_size(name: str) -> None:
    ctx = context(name, False)
    bounds = chain_for(ctx.params)
    rng = CryptoRng.from_seed(f"worst-full/{name}")
    sk = ctx.keygen(rng)
    expected, got, e = run_chain(ctx, sk, rng, bounds, samples=16)
    assert [int(v) for v in got] == [int(v) for v in expected]
    assert int(np.abs(e).max()) <= nz.chain(ctx.params, bounds).worst


@pytest.mark.slow
@pytest.mark.parametrize("limbs", PATHS, ids=["default", "limbs"])
@pytest.mark.parametrize("name", ["paper-N60", "paper-N90", "paper-N120", "fast"])
def test_worst_case_never_exceeded_full_size_slow(name: str, limbs: bool) -> None:
    ctx = SecretContext(get_preset(name), prefer_limbs=limbs)
    bounds = chain_for(ctx.params)
    rng = CryptoRng.from_seed(f"worst-slow/{name}")
    sk = ctx.keygen(rng)
    expected, got, e = run_chain(ctx, sk, rng, bounds, samples=4 if name == "fast" else 8)
    assert [int(v) for v in got] == [int(v) for v in expected]
    assert int(np.abs(e).max()) <= nz.chain(ctx.params, bounds).worst


@pytest.mark.parametrize(
    ("name", "bounds"),
    [
        ("paper", (7,)),
        ("paper", CONTROL_CHAIN),
        ("fast@N16", (1000,)),
        ("fast@N16", (2, 3, 5)),
        ("u64@N16", (3, 5)),
        ("u64@N16", (100, 100)),
    ],
)
def test_measured_variance_matches_prediction(name: str, bounds: tuple[int, ...]) -> None:
    ctx = context(name, False)
    rng = CryptoRng.from_seed(f"variance/{name}/{bounds}")
    sk = ctx.keygen(rng)
    _, _, e = run_chain(ctx, sk, rng, bounds, samples=192)
    measured = float(np.var(e.astype(np.float64)))
    predicted = nz.chain(ctx.params, bounds).variance
    assert 0.5 < measured / predicted < 2.0


@pytest.mark.parametrize("limbs", PATHS, ids=["default", "limbs"])
def test_accumulating_state_grows_like_a_random_walk(limbs: bool) -> None:
    ctx = context("u64@N16", limbs)
    ps = ctx.params
    rng = CryptoRng.from_seed("evolve")
    sk = ctx.keygen(rng)
    n, steps = 256, 12
    c = ctx.enc(sk, rng.uniform_symmetric(1000, n), rng)
    start, step = nz.fresh(ps), nz.mult_term(ps)
    ones = np.ones(n, dtype=np.int64)
    for t in range(1, steps + 1):
        c = ctx.mult(ctx.enc2(sk, ones, rng), c)  # x ← Enc2(1) ×_C x, a fresh Enc2 each step
        e = ctx.noise(sk, c)
        assert int(np.abs(e).max()) <= start.worst + t * step.worst
    measured = float(np.var(e.astype(np.float64)))
    predicted = start.variance + steps * step.variance
    assert 0.5 < measured / predicted < 2.0
    assert nz.evolve_steps_hp(ps, step, start) > nz.evolve_steps_worst(ps, step, start) >= steps

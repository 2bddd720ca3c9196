"""Tests of protocol.crypto.rng: reproducibility, independence, distributions, os.urandom."""

from __future__ import annotations

import itertools
import math
from fractions import Fraction

import numpy as np
import pytest

from protocol.crypto import rng as rng_module
from protocol.crypto.rng import CryptoRng, gaussian_magnitudes, gaussian_table


def test_from_seed_is_reproducible() -> None:
    a, b = CryptoRng.from_seed(42), CryptoRng.from_seed(42)
    assert a.bytes(64) == b.bytes(64)
    assert (a.uniform_below(1000, 50) == b.uniform_below(1000, 50)).all()
    assert a.reproducible and b.reproducible
    assert CryptoRng.from_seed("run-7").bytes(16) == CryptoRng.from_seed("run-7").bytes(16)


def test_different_seeds_differ() -> None:
    streams = [CryptoRng.from_seed(s).bytes(32) for s in (0, 1, -1, 255, 256, "0", "1")]
    assert len(set(streams)) == len(streams)


def test_default_constructor_uses_os_urandom(monkeypatch: pytest.MonkeyPatch) -> None:
    a, b = CryptoRng(), CryptoRng()
    assert a.bytes(32) != b.bytes(32)
    assert not a.reproducible
    calls: list[int] = []

    def fake(n: int) -> bytes:
        calls.append(n)
        return bytes(n)

    monkeypatch.setattr(rng_module.os, "urandom", fake)
    c, d = CryptoRng(), CryptoRng()
    assert calls == [32, 32]  # the AES-256 key comes from os.urandom
    assert c.bytes(32) == d.bytes(32)


def test_key_length_is_checked() -> None:
    with pytest.raises(ValueError, match="32 bytes, got 16"):
        CryptoRng(bytes(16))


def test_spawn_gives_independent_streams() -> None:
    parent = CryptoRng.from_seed(3)
    x, y = parent.spawn("a"), parent.spawn("a")
    assert x.bytes(32) != y.bytes(32)  # the parent advanced between the two spawns
    assert CryptoRng.from_seed(3).spawn("a").bytes(32) == CryptoRng.from_seed(3).spawn("a").bytes(
        32
    )


@pytest.mark.parametrize("bound", [3, 10, 1000])
def test_uniform_below_is_unbiased(bound: int) -> None:
    n = 200 * bound if bound < 1000 else 200_000
    draws = CryptoRng.from_seed(f"chi2/{bound}").uniform_below(bound, n)
    assert draws.min() >= 0 and draws.max() < bound
    counts = np.bincount(draws, minlength=bound)
    expected = n / bound
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    dof = bound - 1
    # mean dof, sd √(2·dof): six standard deviations is a bound no unbiased stream breaks
    assert chi2 < dof + 6 * np.sqrt(2 * dof) + 10


def test_uniform_below_edges() -> None:
    r = CryptoRng.from_seed(1)
    assert (r.uniform_below(1, 10) == 0).all()
    big = r.uniform_below(1 << 62, 1000)
    assert big.min() >= 0 and big.max() < 1 << 62 and big.max() > 1 << 61
    with pytest.raises(ValueError, match="bound"):
        r.uniform_below(0, 1)
    s = r.uniform_symmetric(5, 10_000)
    assert s.min() == -5 and s.max() == 5


@pytest.mark.parametrize("sigma", [1.0, 3.2, 20.0])
def test_discrete_gaussian_variance(sigma: float) -> None:
    x = CryptoRng.from_seed(f"dg/{sigma}").discrete_gaussian(sigma, 100_000)
    assert abs(float(x.mean())) < 5 * sigma / np.sqrt(len(x))
    assert float(x.var()) == pytest.approx(sigma**2, rel=0.03)
    assert int(np.abs(x).max()) <= int(np.ceil(12 * sigma))


def test_ternary() -> None:
    t = CryptoRng.from_seed(2).ternary(30_000)
    counts = np.bincount(t + 1, minlength=3)
    assert set(np.unique(t).tolist()) == {-1, 0, 1}
    assert (np.abs(counts - 10_000) < 600).all()


# -- the discrete Gaussian: symmetric by construction, exact table, full range --------------------

SIGMAS = [1.0, 3.2, 20.0]
#: The χ² tests run on fixed seeds, so they are deterministic; the threshold is the false-alarm
#: rate a correct sampler would have on a freshly chosen seed (1 in 10^4), small enough that
#: changing a seed or the keystream order does not make the suite flaky, while a real defect at
#: n = 10^6 (a bin 1 % off, a σ 1.5 % off, a lost sign) gives p-values far below it.
P_MIN = 1e-4


def chi2_sf(x: float, dof: int) -> float:
    """P(χ²_dof >= x), in closed form (the series of the regularised upper gamma at dof/2)."""
    h = x / 2
    if dof % 2 == 0:
        term = total = math.exp(-h)
        for j in range(1, dof // 2):
            term *= h / j
            total += term
        return total
    total = math.erfc(math.sqrt(h))
    term = math.exp(-h) * math.sqrt(h) / math.gamma(1.5)
    for j in range(1, (dof + 1) // 2):
        total += term
        term *= h / (j + 0.5)
    return total


def test_chi2_sf_matches_tables() -> None:
    # 95 % and 99.9 % points of χ² tables
    for x, dof, p in [(3.841, 1, 0.05), (5.991, 2, 0.05), (11.070, 5, 0.05), (18.307, 10, 0.05)]:
        assert chi2_sf(x, dof) == pytest.approx(p, rel=2e-3)
    assert chi2_sf(29.588, 10) == pytest.approx(1e-3, rel=5e-3)
    assert chi2_sf(0.0, 7) == pytest.approx(1.0)


def merged_bins(expected: np.ndarray, minimum: float = 5.0) -> list[tuple[int, int]]:
    """Index ranges [lo, hi) covering all bins, each with expected count >= minimum.

    The bins of a unimodal distribution fall below the minimum only in its two tails: each
    tail becomes one bin, merged into its neighbour if even the whole tail expects too little.
    """
    big = np.flatnonzero(expected >= minimum)
    lo, hi = int(big[0]), int(big[-1]) + 1
    assert (expected[lo:hi] >= minimum).all()
    bins = [(i, i + 1) for i in range(lo, hi)]
    if lo > 0:
        if expected[:lo].sum() >= minimum:
            bins.insert(0, (0, lo))
        else:
            bins[0] = (0, bins[0][1])
    if hi < len(expected):
        if expected[hi:].sum() >= minimum:
            bins.append((hi, len(expected)))
        else:
            bins[-1] = (bins[-1][0], len(expected))
    return bins


def chi2_fit(samples: np.ndarray, sigma: float) -> tuple[float, int, float]:
    """(χ², dof, p-value) of samples against the sampler's exact distribution."""
    table = gaussian_table(sigma)
    b = table.bound
    assert samples.min() >= -b and samples.max() <= b
    observed = np.bincount(samples + b, minlength=2 * b + 1).astype(np.float64)
    probs = np.array([float(table.probability(x)) for x in range(-b, b + 1)])
    expected = probs * len(samples)
    bins = merged_bins(expected)
    obs = np.array([observed[lo:hi].sum() for lo, hi in bins])
    exp = np.array([expected[lo:hi].sum() for lo, hi in bins])
    assert (exp >= 5).all() and obs.sum() == len(samples)
    chi2 = float(((obs - exp) ** 2 / exp).sum())
    dof = len(bins) - 1
    return chi2, dof, chi2_sf(chi2, dof)


@pytest.mark.parametrize("sigma", SIGMAS)
def test_gaussian_table_is_exactly_symmetric(sigma: float) -> None:
    t = gaussian_table(sigma)
    b = t.bound
    assert b == math.ceil(12 * sigma)
    probs = {x: t.probability(x) for x in range(-b - 2, b + 3)}
    assert all(probs[x] == probs[-x] for x in probs)  # exact rationals, not floats
    assert sum(probs.values()) == 1
    assert probs[b + 1] == probs[b + 2] == 0
    # zero counted once: P(0) = ρ(0)/S and P(±k) = ρ(k)/S, so P(1)/P(0) = ρ(1)
    assert float(probs[1] / probs[0]) == pytest.approx(math.exp(-1 / (2 * sigma**2)), rel=1e-12)


@pytest.mark.parametrize("sigma", SIGMAS)
def test_gaussian_table_matches_the_density(sigma: float) -> None:
    t = gaussian_table(sigma)
    b = t.bound
    rho = [math.exp(-(x * x) / (2 * sigma * sigma)) for x in range(-b, b + 1)]
    total = math.fsum(rho)
    for x in range(-b, b + 1):
        exact = rho[x + b] / total
        got = float(t.probability(x))
        # float64 agrees to ~1e-13 relative wherever the value is above the table's unit
        if exact > 2.0**-100:
            assert got == pytest.approx(exact, rel=1e-12), x
        else:
            assert abs(got - exact) <= 2.0**-128, x
    # mass beyond the cut, from the float series (its terms vanish long before x = 2B)
    beyond = 2 * math.fsum(math.exp(-(x * x) / (2 * sigma * sigma)) for x in range(b + 1, 2 * b))
    assert t.tail_mass == pytest.approx(beyond / (total + beyond), rel=1e-9)
    assert t.distance == pytest.approx(b * 2.0**-128 + t.tail_mass)
    assert t.distance < 2.0**-100


def test_gaussian_figures_of_the_presets() -> None:
    # the figures docs/crypto.md and the docstring quote for σ = 3.2
    t = gaussian_table(3.2)
    assert t.bound == 39
    assert math.log2(t.tail_mass) == pytest.approx(-114.69, abs=0.01)
    assert math.log2(t.distance) < -114.6


@pytest.mark.parametrize("sigma", SIGMAS)
def test_gaussian_threshold_table_reaches_every_value(sigma: float) -> None:
    """Checked on the table and the lookup directly (±B has probability ~2^-104: no sampling)."""
    t = gaussian_table(sigma)
    b, th = t.bound, t.thresholds
    assert len(th) == b and all(u >= 1 for u in t.units) and sum(t.units) == 1 << 128
    assert th[0] > 0 and all(x < y for x, y in itertools.pairwise(th))
    assert th[-1] < 1 << 128  # a uniform 128-bit U can be >= the last threshold: |x| = B
    assert [(int(h) << 64) | int(w) for h, w in zip(t.hi, t.lo, strict=True)] == list(th)
    # U just below and at each threshold: the lookup, tie path included, is exact.
    us = [0, (1 << 128) - 1] + [u for k in range(b) for u in (th[k] - 1, th[k])]
    want = [0, b] + [v for k in range(b) for v in (k, k + 1)]
    words = np.array([u >> 64 for u in us], dtype=np.uint64)
    # the low word is asked for exactly where the high word ties a threshold's high word
    hi_set = {int(h) for h in t.hi}
    ties = [u for u in us if u >> 64 in hi_set]
    lows = iter([u & ((1 << 64) - 1) for u in ties])
    asked: list[int] = []

    def low_words(n: int) -> np.ndarray:
        asked.append(n)
        return np.array([next(lows) for _ in range(n)], dtype=np.uint64)

    assert gaussian_magnitudes(t, words, low_words).tolist() == want
    assert asked == [len(ties)]


class _ScriptedRng(CryptoRng):
    """A scripted keystream: ``segments`` of (length, byte value), the last one endless.

    Read as a stream (position by position), so it does not matter how it is chunked.
    """

    def __init__(self, *segments: tuple[int, int]) -> None:
        super().__init__(bytes(32))
        self.segments = segments
        self.pos = 0

    def _at(self, i: int) -> int:
        for length, value in self.segments[:-1]:
            if i < length:
                return value
            i -= length
        return self.segments[-1][1]

    def bytes(self, n: int) -> bytes:
        out = bytes(self._at(i) for i in range(self.pos, self.pos + n))
        self.pos += n
        return out


def _stream(count: int, words: int, signs: int, rest: int) -> _ScriptedRng:
    """Words of ``count`` samples all ``words`` bytes, then sign bytes, then the rest."""
    return _ScriptedRng((8 * count, words), ((count + 7) // 8, signs), (0, rest))


def test_gaussian_reachable_set_is_symmetric() -> None:
    """The extreme keystreams give exactly ±B: fails for the old float CDT ([−39, 26])."""
    sigma, b, n = 3.2, 39, 16
    seen = set()
    for words in (0x00, 0x80, 0xFF):
        for signs in (0x00, 0xFF):
            for rest in (0x00, 0xFF):
                seen |= set(_stream(n, words, signs, rest).discrete_gaussian(sigma, n).tolist())
    assert max(seen) == b and min(seen) == -b
    assert seen == {-x for x in seen}
    # the keystream order documented: words, then sign bytes (LSB first), then tie words
    assert _stream(3, 0xFF, 0x00, 0xFF).discrete_gaussian(sigma, 3).tolist() == [b] * 3
    assert _stream(3, 0xFF, 0x01, 0xFF).discrete_gaussian(sigma, 3).tolist() == [-b, b, b]
    # high words all ones tie the thresholds of |x| >= 30 (hi = 2^64 − 1): a zero low word
    # is below every one of them
    assert [int(h) == 2**64 - 1 for h in gaussian_table(sigma).hi].index(True) == 29
    assert _stream(3, 0xFF, 0x00, 0x00).discrete_gaussian(sigma, 3).tolist() == [29] * 3
    assert _stream(3, 0x00, 0xFF, 0xFF).discrete_gaussian(sigma, 3).tolist() == [0] * 3


def test_gaussian_samples_are_symmetric() -> None:
    """Counts of x and −x agree: Σ (n_k − n_−k)²/(n_k + n_−k) ~ χ²(pairs) given the totals."""
    sigma, n = 3.2, 1_000_000
    x = CryptoRng.from_seed("dg-symmetry/3.2").discrete_gaussian(sigma, n)
    t = gaussian_table(sigma)
    pos = np.bincount(x[x > 0], minlength=t.bound + 1)
    neg = np.bincount(-x[x < 0], minlength=t.bound + 1)
    # pairs with >= 10 expected draws each side, the rest merged into one tail pair
    last = max(k for k in range(1, t.bound + 1) if n * float(t.probability(k)) >= 10)
    p_pairs = [(int(pos[k]), int(neg[k])) for k in range(1, last)]
    p_pairs.append((int(pos[last:].sum()), int(neg[last:].sum())))
    chi2 = sum((a - c) ** 2 / (a + c) for a, c in p_pairs)
    assert chi2_sf(chi2, len(p_pairs)) > P_MIN, (chi2, len(p_pairs))


@pytest.mark.parametrize("sigma", SIGMAS)
def test_gaussian_chi2_goodness_of_fit(sigma: float) -> None:
    x = CryptoRng.from_seed(f"dg-chi2/{sigma}").discrete_gaussian(sigma, 1_000_000)
    assert x.dtype == np.int64 and x.shape == (1_000_000,)
    chi2, dof, p = chi2_fit(x, sigma)
    assert p > P_MIN, (chi2, dof, p)


def test_gaussian_chi2_has_power() -> None:
    """The same test rejects a σ 1.5 % too wide, and a sampler that lost its sign."""
    wide = CryptoRng.from_seed("dg-chi2/wide").discrete_gaussian(3.25, 1_000_000)
    assert chi2_fit(np.clip(wide, -39, 39), 3.2)[2] < 1e-10
    folded = np.abs(CryptoRng.from_seed("dg-chi2/folded").discrete_gaussian(3.2, 1_000_000))
    assert chi2_fit(folded, 3.2)[2] < 1e-10


def test_gaussian_probability_is_a_fraction() -> None:
    t = gaussian_table(3.2)
    assert isinstance(t.probability(3), Fraction)
    assert t.probability(3) == Fraction(t.units[3], 2 << 128)
    with pytest.raises(ValueError, match="sigma"):
        gaussian_table(0.0)
    with pytest.raises(ValueError, match="tail"):
        gaussian_table(3.2, 0.0)

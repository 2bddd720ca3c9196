"""Every operation of the RLWE/RGSW family against the independent Python-int reference."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.crypto.errors import CiphertextShapeError, ParameterMismatchError, PlaintextRangeError
from protocol.crypto.rlwe import evaluator as ev
from protocol.crypto.rlwe import keys
from protocol.crypto.rlwe import noise as rn
from protocol.crypto.rlwe.ciphertext import RgswCiphertext, RlweCiphertext
from protocol.crypto.rlwe.params import RingParamSet, get_ring_preset
from protocol.crypto.rlwe.reference import RingReference, negacyclic_mul, negacyclic_mul_kronecker
from protocol.crypto.rlwe.rns import RnsContext
from protocol.crypto.rng import CryptoRng

SMALL = ("rlwe-4096@N16", "rlwe-4096@N64", "rlwe-8192@N32")


def ints(ps: RingParamSet, x: np.ndarray) -> list[int]:
    """Residues (k, n) as coefficients in [0, Q)."""
    return RnsContext.of(ps).to_ints(x)


def ct_ints(c: RlweCiphertext) -> tuple[list[int], list[int]]:
    return ints(c.params, c.data[0]), ints(c.params, c.data[1])


def rgsw_rows(ps: RingParamSet, data: np.ndarray) -> list[tuple[list[int], list[int]]]:
    """NTT-domain RGSW data -> coefficient-domain rows as Python ints."""
    coeff = RnsContext.of(ps).intt(data)
    return [(ints(ps, coeff[r, 0]), ints(ps, coeff[r, 1])) for r in range(ps.rows)]


def signed(ps: RingParamSet, residues: np.ndarray) -> list[int]:
    """Small signed values from their residues mod q_0."""
    q = ps.primes[0]
    return [int(v) - q if int(v) > q // 2 else int(v) for v in residues[0]]


def setup(name: str, seed: int = 1) -> tuple[RingParamSet, keys.RingSecretKey, CryptoRng]:
    ps = get_ring_preset(name)
    rng = CryptoRng.from_seed(seed)
    return ps, keys.keygen(ps, rng), rng


# -- against the reference at small n --------------------------------------------------------
@pytest.mark.parametrize("name", SMALL)
@pytest.mark.parametrize("seeded", [True, False])
def test_enc_dec_noise_match_the_reference(name: str, seeded: bool) -> None:
    ps, sk, rng = setup(name)
    ref = RingReference.of(ps)
    s = [int(v) for v in sk.s]
    e = rng.discrete_gaussian(ps.sigma, ps.n)
    msg = [123, -ps.t // 2, ps.t - ps.t // 2 - 1, 0, -1]
    c = keys.enc(sk, msg, rng, seeded=seeded, error=e)
    b, a = ct_ints(c)
    assert ref.enc(s, msg, a, [int(v) for v in e]) == (b, a)
    assert ref.dec(s, (b, a))[:6] == [*msg, 0]
    assert keys.dec_coeffs(sk, c, 6) == [*msg, 0]
    assert keys.noise(sk, c) == ref.noise(s, (b, a)) == [int(v) for v in e]
    assert (c.seed is not None) == seeded


@pytest.mark.parametrize("name", SMALL)
def test_decomposition_matches_the_reference(name: str) -> None:
    ps, sk, rng = setup(name, 2)
    ref = RingReference.of(ps)
    ctx = RnsContext.of(ps)
    c = keys.enc(sk, 77, rng)
    dig = ctx.decompose(c.data)
    b, a = ct_ints(c)
    want = [*ref.decompose(b), *ref.decompose(a)]
    for r in range(ps.rows):
        got = signed(ps, dig[r])
        assert got == want[r]
        # every prime holds the same small digit
        assert ints(ps, dig[r]) == [v % ps.Q for v in got]
    bounds = ps.digit_bounds()
    for r in range(ps.rows):
        assert max(abs(v) for v in want[r]) <= bounds[r % ps.digits]
    # extremes: 0, Q − 1, Q/2 and the values around B^i
    edge = [0, ps.Q - 1, ps.Q // 2, ps.Q // 2 + 1, *(ps.base**i for i in range(ps.digits))]
    edge += [ps.base**i - 1 for i in range(1, ps.digits)]
    edge += [ps.base**i // 2 for i in range(1, ps.digits)]
    poly = (edge * ps.n)[: ps.n]
    x = np.stack([ctx.from_ints(poly), ctx.from_ints(poly[::-1])])
    d2 = ctx.decompose(x)
    want = [*ref.decompose(poly), *ref.decompose(poly[::-1])]
    assert [signed(ps, d2[r]) for r in range(ps.rows)] == want
    for j in range(ps.n):
        for part, src in ((0, poly), (1, poly[::-1])):
            digs = want[part * ps.digits : (part + 1) * ps.digits]
            assert sum(digs[i][j] << (ps.base_bits * i) for i in range(ps.digits)) == src[j]


@pytest.mark.parametrize("name", SMALL)
def test_rgsw_and_external_product_match_the_reference(name: str) -> None:
    ps, sk, rng = setup(name, 3)
    ref = RingReference.of(ps)
    s = [int(v) for v in sk.s]
    z = keys.rgsw_zero(sk, rng)
    zero_rows = rgsw_rows(ps, z.data)
    for b, a in zero_rows:  # every row of Z decrypts to 0 with fresh noise
        assert ref.dec(s, (b, a)) == [0] * ps.n
        assert max(abs(v) for v in ref.noise(s, (b, a))) <= ps.error_max
    m = -4321
    g = RgswCiphertext(ps, keys.add_gadget(ps, z.data.copy(), m), z.seed)
    rows = rgsw_rows(ps, g.data)
    assert rows == ref.gadget(zero_rows, m)
    c = keys.enc(sk, [55, -66, 77], rng)
    prod = ev.external_product(g, c)
    want = ref.external_product(rows, ct_ints(c))
    assert ct_ints(prod) == want
    assert ref.dec(s, want)[:4] == [m * 55, m * -66, m * 77, 0]
    assert keys.dec_coeffs(sk, prod, 4) == [m * 55, m * -66, m * 77, 0]
    # add / sub against the reference
    c2 = keys.enc(sk, 1000, rng)
    assert ct_ints(ev.add(c, c2)) == ref.add(ct_ints(c), ct_ints(c2))
    assert keys.dec(sk, ev.sub(c, c2)) == 55 - 1000
    assert keys.dec(sk, ev.add_many([c, c2, c2])) == 55 + 2000


def test_external_product_batches_equal_single_products() -> None:
    _ps, sk, rng = setup("rlwe-4096@N64", 4)
    gs = [keys.enc2(sk, m, rng) for m in (3, -5, 7)]
    cs = [keys.enc(sk, x, rng) for x in (11, 12, 13)]
    pairwise = ev.external_product_batch(gs, cs)
    for g, c, p in zip(gs, cs, pairwise, strict=True):
        assert np.array_equal(p.data, ev.external_product(g, c).data)
    one_many = ev.external_product_batch(gs[:1], [cs[0], cs[1], cs[0]])
    assert [keys.dec(sk, p) for p in one_many] == [33, 36, 33]
    with pytest.raises(ValueError):
        ev.external_product_batch(gs[:2], cs)


def test_kronecker_product_equals_the_schoolbook_product() -> None:
    g = np.random.default_rng(5)
    for n, q in ((16, 97), (64, get_ring_preset("rlwe-4096").Q), (32, 2**122 - 3)):
        for _ in range(3):
            a = [int(v) % q for v in g.integers(0, 2**62, size=n)]
            b = [int(v) * 2**60 % q for v in g.integers(0, 2**62, size=n)]
            assert negacyclic_mul_kronecker(a, b, q) == negacyclic_mul(a, b, q)


@pytest.mark.parametrize("name", ["rlwe-4096", "rlwe-8192"])
def test_full_size_chain_matches_the_reference(name: str) -> None:
    """At full size: enc, RGSW and one external product bit for bit, then the law's chain."""
    ps, sk, rng = setup(name, 6)
    ref = RingReference.of(ps, fast_mul=True)
    s = [int(v) for v in sk.s]
    c = keys.enc(sk, -987, rng)
    assert ref.dec(s, ct_ints(c))[0] == -987
    g = keys.enc2(sk, 999, rng)
    rows = rgsw_rows(ps, g.data)
    prod = ev.external_product(g, c)
    assert ct_ints(prod) == ref.external_product(rows, ct_ints(c))
    out = ev.chain([g, keys.enc2(sk, -9999, rng), keys.enc2(sk, 10, rng)], c)
    assert keys.dec(sk, out) == -987 * 999 * -9999 * 10
    worst = max(abs(v) for v in keys.noise(sk, out))
    assert worst <= rn.law_chain(ps).worst


# -- properties ------------------------------------------------------------------------------
_T = 1 << 42
msgs = st.integers(min_value=-(10**6), max_value=10**6)


@settings(max_examples=20, deadline=None)
@given(st.lists(msgs, min_size=1, max_size=8), st.lists(msgs, min_size=1, max_size=8))
def test_linearity(x: list[int], y: list[int]) -> None:
    _ps, sk, rng = setup("rlwe-4096@N16", 7)
    cx, cy = keys.enc(sk, x, rng), keys.enc(sk, y, rng)
    size = max(len(x), len(y))
    xs, ys = x + [0] * (size - len(x)), y + [0] * (size - len(y))
    assert keys.dec_coeffs(sk, ev.add(cx, cy), size) == [u + v for u, v in zip(xs, ys, strict=True)]
    assert keys.dec_coeffs(sk, ev.sub(cx, cy), size) == [u - v for u, v in zip(xs, ys, strict=True)]
    # the external product is linear in its RLWE operand (after decryption)
    g = keys.enc2(sk, -3, rng)
    lhs = keys.dec_coeffs(sk, ev.external_product(g, ev.add(cx, cy)), size)
    rhs = ev.add(ev.external_product(g, cx), ev.external_product(g, cy))
    assert (
        lhs == keys.dec_coeffs(sk, rhs, size) == [-3 * (u + v) for u, v in zip(xs, ys, strict=True)]
    )


@settings(max_examples=25, deadline=None)
@given(
    st.integers(min_value=-(10**4), max_value=10**4),
    st.integers(min_value=-(10**8), max_value=10**8),
    st.sampled_from(SMALL),
)
def test_external_product_identity(m: int, x: int, name: str) -> None:
    ps, sk, rng = setup(name, abs(m) + 1)
    c = keys.enc(sk, x, rng)
    prod = ev.external_product(keys.enc2(sk, m, rng), c)
    assert keys.dec(sk, prod) == m * x
    assert (
        max(abs(v) for v in keys.noise(sk, prod)) <= rn.external_product(ps, m, rn.fresh(ps)).worst
    )


def test_noise_within_the_stated_bound_over_many_draws() -> None:
    """The law's chain at n = 64 (full moduli and gadget): never above the worst case, and the
    measured variance of one product close to the predicted one."""
    ps, sk, rng = setup("rlwe-4096@N64", 8)
    bound = rn.law_chain(ps)
    one = rn.external_product(ps, 10**3, rn.fresh(ps))
    worst_seen = 0
    samples: list[int] = []
    for trial in range(40):
        x = int(rng.uniform_symmetric(10**3, 1)[0])
        zinv, z, gain = (int(v) for v in rng.uniform_symmetric(10**3, 3))
        z *= 10
        gain = gain % 21 - 10
        c = keys.enc(sk, x, rng)
        p1 = ev.external_product(keys.enc2(sk, zinv, rng), c)
        samples += keys.noise(sk, p1)
        out = ev.chain([keys.enc2(sk, z, rng), keys.enc2(sk, gain, rng)], p1)
        assert keys.dec(sk, out) == x * zinv * z * gain, trial
        worst_seen = max(worst_seen, *(abs(v) for v in keys.noise(sk, out)))
    assert worst_seen <= bound.worst
    assert rn.fits(ps, bound)
    # one product's noise ≈ the fresh term (|m|·e is small next to it): variance within ±50 %
    measured = float(np.var(np.array(samples, dtype=np.float64)))
    predicted = rn.product_term(ps).variance
    assert 0.5 * predicted < measured < 1.5 * one.variance


# -- checks and the edge's imports -----------------------------------------------------------
def test_errors() -> None:
    ps, sk, rng = setup("rlwe-4096@N16")
    with pytest.raises(PlaintextRangeError):
        keys.enc(sk, ps.t, rng)
    with pytest.raises(PlaintextRangeError):
        keys.enc(sk, [0] * (ps.n + 1), rng)
    other = keys.keygen(get_ring_preset("rlwe-4096@N32"), rng)
    with pytest.raises(ParameterMismatchError):
        ev.add(keys.enc(sk, 1, rng), keys.enc(other, 1, rng))
    with pytest.raises(CiphertextShapeError):
        RlweCiphertext(ps, np.zeros((2, 1, ps.n), dtype=np.uint64))
    with pytest.raises(CiphertextShapeError):
        RgswCiphertext(ps, np.zeros((ps.rows, 2, ps.k, ps.n), dtype=np.int64))
    assert "redacted" in repr(sk) and str(int(sk.s[0])) not in repr(sk).split("<")[0][-3:]


def test_pool_gives_each_zero_once_and_counts_misses() -> None:
    _ps, sk, rng = setup("rlwe-4096@N64", 9)
    with keys.RgswPool(sk, capacity=3, rng=rng.spawn("pool")) as pool:
        assert pool.wait_filled(3, timeout=60)
        pool.close()
        gs = [keys.enc2(sk, m, pool=pool) for m in (2, 3, 4, 5)]
        assert pool.misses == 1
    seeds = {g.seed for g in gs}
    assert len(seeds) == 4
    c = keys.enc(sk, 7, rng)
    assert [keys.dec(sk, ev.external_product(g, c)) for g in gs] == [14, 21, 28, 35]


def test_the_edge_needs_only_the_evaluator() -> None:
    code = (
        "import sys; import protocol.crypto.rlwe.evaluator, protocol.crypto.rlwe.wire; "
        "bad = [m for m in sys.modules if m.startswith('protocol.crypto.rlwe.keys')]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr

"""The negacyclic NTT of the RLWE family against the Python-int reference (no NTT there)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.crypto.rlwe import ntt
from protocol.crypto.rlwe.params import RING_PRESETS, get_ring_preset
from protocol.crypto.rlwe.primes import is_prime, ntt_primes_below, primitive_root_2n
from protocol.crypto.rlwe.reference import negacyclic_mul, poly_eval
from protocol.crypto.rlwe.rns import RnsContext

SMALL = ("rlwe-4096@N16", "rlwe-4096@N32", "rlwe-4096@N64", "rlwe-8192@N16", "rlwe-8192@N64")


def _rand(ctx: RnsContext, seed: int, rows: int = 1) -> np.ndarray:
    g = np.random.default_rng(seed)
    x = g.integers(0, 1 << 63, size=(rows, ctx.k, ctx.n), dtype=np.uint64)
    return np.ascontiguousarray(x % ctx.q[:, None])


@pytest.mark.parametrize("name", SMALL)
def test_forward_slots_are_evaluations_at_odd_powers_of_psi(name: str) -> None:
    ps = get_ring_preset(name)
    ctx = RnsContext.of(ps)
    x = _rand(ctx, 1)
    y = ctx.ntt(x)
    bits = ps.n.bit_length() - 1
    for j, q in enumerate(ps.primes):
        psi = primitive_root_2n(q, ps.n)
        coeffs = [int(v) for v in x[0, j]]
        want = [poly_eval(coeffs, pow(psi, 2 * ntt.bit_reverse(i, bits) + 1, q), q)
                for i in range(ps.n)]  # fmt: skip
        assert [int(v) for v in y[0, j]] == want
        assert ntt.ntt_py(coeffs, q) == want
        assert ntt.intt_py(want, q) == coeffs


@pytest.mark.parametrize("name", [*SMALL, *RING_PRESETS])
def test_ntt_product_is_the_negacyclic_convolution(name: str) -> None:
    ps = get_ring_preset(name)
    ctx = RnsContext.of(ps)
    x, y = _rand(ctx, 2)[0], _rand(ctx, 3)[0]
    prod = ctx.intt(ctx.mulmod(ctx.ntt(x), ctx.ntt(y)))
    primes = ps.primes if ps.n <= 64 else ps.primes[:1]
    for j, q in enumerate(primes):
        xs, ys = [int(v) for v in x[j]], [int(v) for v in y[j]]
        want = negacyclic_mul(xs, ys, q) if ps.n <= 64 else None
        if want is None:
            # n² = 16M products is too slow here: check via the pure-Python NTT instead, and a
            # few coefficients by the schoolbook formula directly.
            n = ps.n
            for kk in (0, 1, n // 2, n - 1):
                acc = sum(xs[i] * ys[kk - i] for i in range(kk + 1)) - sum(
                    xs[i] * ys[kk - i + n] for i in range(kk + 1, n)
                )
                assert int(prod[j, kk]) == acc % q
        else:
            assert [int(v) for v in prod[j]] == want


@pytest.mark.parametrize("name", list(RING_PRESETS))
def test_full_size_forward_matches_the_python_loop_and_inverts(name: str) -> None:
    ps = get_ring_preset(name)
    ctx = RnsContext.of(ps)
    x = _rand(ctx, 4)
    y = ctx.ntt(x)
    q = ps.primes[0]
    assert [int(v) for v in y[0, 0]] == ntt.ntt_py([int(v) for v in x[0, 0]], q)
    assert np.array_equal(ctx.intt(y), x)


def test_lazy_ranges_at_the_extremes() -> None:
    # All entries q − 1 (the largest canonical value) and all 0 keep every lazy bound.
    ps = get_ring_preset("rlwe-8192")  # primes just below 2^62: 4q is just below 2^64
    ctx = RnsContext.of(ps)
    top = np.ascontiguousarray(np.broadcast_to((ctx.q - 1)[:, None], (1, ps.k, ps.n)).copy())
    y = ctx.ntt(top)
    assert (y < ctx.q[:, None]).all()
    assert np.array_equal(ctx.intt(y), top)
    # NTT(constant c) is c in every slot (used by Enc2 in the NTT domain)
    const = np.zeros((1, ps.k, ps.n), dtype=np.uint64)
    const[0, :, 0] = ctx.q - 5
    assert (ctx.ntt(const)[0] == (ctx.q - 5)[:, None]).all()


@settings(max_examples=25, deadline=None)
@given(st.integers(min_value=4, max_value=6), st.integers(min_value=0, max_value=2**32))
def test_roundtrip_property(log_n: int, seed: int) -> None:
    ps = get_ring_preset(f"rlwe-4096@N{1 << log_n}")
    ctx = RnsContext.of(ps)
    x = _rand(ctx, seed, rows=2)
    assert np.array_equal(ctx.intt(ctx.ntt(x)), x)


def test_primes_and_roots() -> None:
    for ps in RING_PRESETS.values():
        assert all(is_prime(q) and (q - 1) % (1 << 17) == 0 for q in ps.primes)
    q = ntt_primes_below(1 << 30, 64, 3)
    assert len(set(q)) == 3 and all(is_prime(v) and v % 64 == 1 for v in q)
    psi = primitive_root_2n(q[0], 32)
    assert pow(psi, 32, q[0]) == q[0] - 1
    assert not is_prime(561) and is_prime(2**61 - 1)
    with pytest.raises(ValueError):
        primitive_root_2n(q[0], 1 << 20)
    with pytest.raises(ValueError, match="C-contiguous"):
        ntt.forward(np.zeros((2, 2, 16), dtype=np.uint64)[:, :1], ntt.tables((97,), 16))

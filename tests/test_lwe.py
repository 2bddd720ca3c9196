"""Tests of protocol.crypto.lwe: the homomorphic properties on every preset and both paths."""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Final

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol.crypto import kernels
from protocol.crypto import noise as nz
from protocol.crypto.errors import (
    CiphertextShapeError,
    ModulusRangeError,
    ParameterMismatchError,
    PlaintextRangeError,
)
from protocol.crypto.lwe import Ciphertext, Context, Enc2Ciphertext
from protocol.crypto.params import PRESETS, get_preset
from protocol.crypto.ring import LimbRing, U64Ring
from protocol.crypto.rng import CryptoRng
from protocol.crypto.secret import SecretContext

#: every preset at a small key length (same p, L, base and error), on both arithmetic paths
SMALL: Final = [f"{name}@N10" for name in PRESETS if name.startswith("paper")] + [
    "fast@N16",
    "u64@N16",
]
CASES: Final = [(name, limbs) for name in SMALL for limbs in (False, True)]
PROPERTY: Final = settings(
    max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)


@lru_cache(maxsize=32)
def context(name: str, limbs: bool) -> Context:
    """One Context per (preset, path)."""
    return SecretContext(get_preset(name), prefer_limbs=limbs)


def z_p(p: int) -> st.SearchStrategy[int]:
    """Integers of Z_p = [−⌊p/2⌋, p − ⌊p/2⌋)."""
    return st.integers(min_value=-(p // 2), max_value=p - p // 2 - 1)


@st.composite
def case_and_messages(draw: st.DrawFn, size: int = 4) -> tuple[Context, int, list[int]]:
    """A (context, seed, messages in Z_p)."""
    name, limbs = draw(st.sampled_from(CASES))
    ctx = context(name, limbs)
    seed = draw(st.integers(min_value=0, max_value=2**32))
    msgs = draw(st.lists(z_p(ctx.params.p), min_size=1, max_size=size))
    return ctx, seed, msgs


# -- properties -----------------------------------------------------------------------------
@PROPERTY
@given(case_and_messages())
def test_dec_enc_is_identity(case: tuple[Context, int, list[int]]) -> None:
    ctx, seed, msgs = case
    rng = CryptoRng.from_seed(seed)
    sk = ctx.keygen(rng)
    c = ctx.enc(sk, msgs, rng)
    got, e = ctx.dec_with_noise(sk, c)
    assert got.tolist() == msgs
    assert int(np.abs(e).max()) <= ctx.params.error_max


@PROPERTY
@given(st.sampled_from(CASES), st.integers(0, 2**32), st.data())
def test_addition_is_homomorphic(case: tuple[str, bool], seed: int, data: st.DataObject) -> None:
    ctx = context(*case)
    p = ctx.params.p
    m1 = data.draw(st.lists(z_p(p), min_size=1, max_size=4))
    # m1 + m2 must stay in Z_p
    m2 = [data.draw(st.integers(-(p // 2) - min(a, 0), p - p // 2 - 1 - max(a, 0))) for a in m1]
    rng = CryptoRng.from_seed(seed)
    sk = ctx.keygen(rng)
    c1, c2 = ctx.enc(sk, m1, rng), ctx.enc(sk, m2, rng)
    assert ctx.dec(sk, ctx.add(c1, c2)).tolist() == [a + b for a, b in zip(m1, m2, strict=True)]
    assert ctx.dec(sk, ctx.sub(ctx.add(c1, c2), c2)).tolist() == m1
    e = ctx.noise(sk, ctx.add(c1, c2))
    assert int(np.abs(e).max()) <= nz.add(nz.fresh(ctx.params), nz.fresh(ctx.params)).worst


@PROPERTY
@given(st.sampled_from(CASES), st.integers(0, 2**32), st.data())
def test_enc2_mult_enc_is_product(case: tuple[str, bool], seed: int, data: st.DataObject) -> None:
    ctx = context(*case)
    ps = ctx.params
    p = ps.p
    # The multiplier amplifies the fresh noise (|m1|·error_max + rows·digit_max·error_max must
    # stay below L/2) and |m1·m2| < p/2 keeps the product in Z_p.
    m1_max = min(p // 2 - 1, (ps.L // 2 - 1 - nz.mult_term(ps).worst) // ps.error_max)
    m1 = data.draw(st.lists(st.integers(-m1_max, m1_max), min_size=1, max_size=3))
    limits = [(p // 2 - 1) // max(1, abs(a)) for a in m1]
    m2 = [data.draw(st.integers(-lim, lim)) for lim in limits]
    rng = CryptoRng.from_seed(seed)
    sk = ctx.keygen(rng)
    out = ctx.mult(ctx.enc2(sk, m1, rng), ctx.enc(sk, m2, rng))
    got, e = ctx.dec_with_noise(sk, out)
    assert got.tolist() == [a * b for a, b in zip(m1, m2, strict=True)]
    bound = nz.mult(ctx.params, max(abs(a) for a in m1), nz.fresh(ctx.params))
    assert int(np.abs(e).max()) <= bound.worst


@PROPERTY
@given(st.sampled_from(CASES), st.integers(0, 2**32), st.integers(1, 3), st.data())
def test_chains_within_budget_decrypt(
    case: tuple[str, bool], seed: int, depth: int, data: st.DataObject
) -> None:
    ctx = context(*case)
    ps = ctx.params
    term = nz.mult_term(ps).worst
    x = data.draw(st.integers(-10, 10))
    bound, product, ms = nz.fresh(ps), 10, []
    for _ in range(depth):
        # the largest next multiplier the noise budget and Z_p still allow
        cap = min(10**4, (ps.L // 2 - 1 - term) // bound.worst, (ps.p // 2 - 1) // product)
        if cap < 1:
            break
        m = data.draw(st.integers(-cap, cap))
        ms.append(m)
        bound, product = nz.mult(ps, cap, bound), product * cap
    assert 2 * bound.worst < ps.L
    rng = CryptoRng.from_seed(seed)
    sk = ctx.keygen(rng)
    c = ctx.enc(sk, [x], rng)
    for m in ms:
        c = ctx.mult(ctx.enc2(sk, [m], rng), c)
    got, e = ctx.dec_with_noise(sk, c)
    assert got.tolist() == [x * math.prod(ms)]
    assert abs(int(e[0])) <= bound.worst


@pytest.mark.parametrize("name", ["paper", "paper-N30", "u64"])
def test_full_size_roundtrip(name: str) -> None:
    for limbs in (False, True):
        ctx = SecretContext(get_preset(name), prefer_limbs=limbs)
        rng = CryptoRng.from_seed(f"full/{name}")
        sk = ctx.keygen(rng)
        m = np.array([3, -4, 0, 100], dtype=np.int64)
        c = ctx.enc(sk, m, rng)
        assert ctx.dec(sk, c).tolist() == m.tolist()
        out = ctx.mult(ctx.enc2(sk, [5, 6, 7, -8], rng), c)
        assert ctx.dec(sk, out).tolist() == [15, -24, 0, -800]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper-N60", "paper-N90", "paper-N120", "fast"])
def test_full_size_roundtrip_slow(name: str) -> None:
    for limbs in (False, True):
        ctx = SecretContext(get_preset(name), prefer_limbs=limbs)
        rng = CryptoRng.from_seed(f"full/{name}")
        sk = ctx.keygen(rng)
        c = ctx.enc(sk, [3, -4], rng)
        assert ctx.dec(sk, c).tolist() == [3, -4]
        out = ctx.mult(ctx.enc2(sk, [1000, -10_000], rng), c)
        assert ctx.dec(sk, out).tolist() == [3000, 40_000]


def test_paths_are_bit_identical_for_power_of_two_q() -> None:
    # U64Ring and LimbRing draw the same keystream bytes for q = 2^64: same ciphertexts.
    a, b = (
        SecretContext(get_preset("u64@N16")),
        SecretContext(get_preset("u64@N16"), prefer_limbs=True),
    )
    assert isinstance(a.ring, U64Ring) and isinstance(b.ring, LimbRing)
    ra, rb = CryptoRng.from_seed(9), CryptoRng.from_seed(9)
    ska, skb = a.keygen(ra), b.keygen(rb)
    ca, cb = a.enc(ska, [1, -2, 3], ra), b.enc(skb, [1, -2, 3], rb)
    assert a.to_ints(ca).tolist() == b.to_ints(cb).tolist()
    ma, mb = a.enc2(ska, [4, 5, 6], ra), b.enc2(skb, [4, 5, 6], rb)
    assert a.to_ints(ma).tolist() == b.to_ints(mb).tolist()
    assert a.to_ints(a.mult(ma, ca)).tolist() == b.to_ints(b.mult(mb, cb)).tolist()
    assert (a.digits(ca) == b.digits(cb)).all()


def test_digits_recompose_in_row_order_of_R() -> None:
    ctx = context("paper", False)
    ps = ctx.params
    rng = CryptoRng.from_seed(4)
    sk = ctx.keygen(rng)
    c = ctx.enc(sk, [42], rng)
    d = ctx.digits(c)[0]
    assert d.shape == (ps.rows,)
    assert d.min() >= 0 and d.max() <= 9
    entries = ctx.to_ints(c)[0]
    n1 = ps.n + 1
    for j in range(n1):
        assert sum(int(d[i * n1 + j]) * 10**i for i in range(ps.n_digits)) == entries[j]


# -- bad input -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def paper() -> tuple[Context, object, CryptoRng]:
    ctx = context("paper", False)
    rng = CryptoRng.from_seed("bad-input")
    return ctx, ctx.keygen(rng), rng


def test_message_outside_zp(paper: tuple) -> None:
    ctx, sk, rng = paper
    p = ctx.params.p  # 10^13: Z_p = [−5·10^12, 5·10^12)
    with pytest.raises(PlaintextRangeError, match=r"message 5000000000000 outside Z_p"):
        ctx.enc(sk, [0, p // 2], rng)
    with pytest.raises(PlaintextRangeError, match=r"-5000000000001 .*p = 10000000000000"):
        ctx.enc(sk, [-(p // 2) - 1], rng)
    with pytest.raises(PlaintextRangeError, match="5000000000000"):
        ctx.enc2(sk, [p // 2], rng)
    with pytest.raises(PlaintextRangeError, match=str(2**70)):
        ctx.enc(sk, [2**70], rng)  # beyond int64: the Python-int path checks it too


def test_float_message(paper: tuple) -> None:
    ctx, sk, rng = paper
    with pytest.raises(PlaintextRangeError, match="float64"):
        ctx.enc(sk, [1.5], rng)
    with pytest.raises(PlaintextRangeError, match="float64"):
        ctx.enc2(sk, np.array([2.0]), rng)
    with pytest.raises(PlaintextRangeError, match="integers"):
        ctx.enc(sk, ["x"], rng)


def test_ciphertext_of_wrong_shape(paper: tuple) -> None:
    ctx, sk, rng = paper
    with pytest.raises(CiphertextShapeError, match=r"N\+1 = 11 .*\(1, 3\)"):
        ctx.dec(sk, ctx.ciphertext_from_ints([[1, 2, 3]]))
    c = ctx.enc(sk, [1, 2], rng)
    with pytest.raises(CiphertextShapeError, match=r"\(2,\) and \(3,\)"):
        ctx.add(c, ctx.enc(sk, [1, 2, 3], rng))
    bad_enc2 = ctx.enc2_from_ints(np.zeros((2, 5, 11), dtype=object))
    with pytest.raises(CiphertextShapeError, match=r"\(264, 11\)"):
        ctx.mult(bad_enc2, c)
    with pytest.raises(CiphertextShapeError, match=r"Enc2 \(1,\) and Enc \(2,\)"):
        ctx.mult(ctx.enc2(sk, [1], rng), c)


def test_ciphertext_of_another_parameter_set(paper: tuple) -> None:
    ctx, sk, rng = paper
    other = context("paper-N30@N10", False)
    sk2 = other.keygen(rng)
    c2 = other.enc(sk2, [1], rng)
    with pytest.raises(ParameterMismatchError, match=r"'paper-N30@N10' used with 'paper'"):
        ctx.dec(sk, c2)
    with pytest.raises(ParameterMismatchError):
        ctx.mult(other.enc2(sk2, [1], rng), ctx.enc(sk, [1], rng))
    with pytest.raises(ParameterMismatchError):
        ctx.add(ctx.enc(sk, [1], rng), Ciphertext(other.params, c2.data))


@pytest.mark.parametrize("name", ["paper", "paper-N30"])  # q = 2^(16K) fills its bytes exactly
def test_entry_outside_zq_from_bytes(name: str) -> None:
    ring = context(name, False).ring
    q = ring.q
    good = ring.to_bytes(ring.from_ints([0, q - 1]))
    assert ring.to_ints(ring.from_bytes(good, (2,))).tolist() == [0, q - 1]
    bad = good[: ring.width] + q.to_bytes(ring.width, "little")
    with pytest.raises(ModulusRangeError, match=rf"entry 1 = {q} lies outside Z_q, q = {q}"):
        ring.from_bytes(bad, (2,))
    with pytest.raises(ModulusRangeError, match=rf"expected {2 * ring.width} bytes"):
        ring.from_bytes(good[:-1], (2,))


def test_entry_outside_zq_u64_ring() -> None:
    ring = U64Ring(2**40)  # below 2^64 the uint64 path must refuse entries >= q as well
    bad = (2**40).to_bytes(8, "little")
    with pytest.raises(ModulusRangeError, match=str(2**40)):
        ring.from_bytes(bad, (1,))


def test_secret_key_repr_is_redacted(paper: tuple) -> None:
    _, sk, _ = paper
    assert "redacted" in repr(sk)


def test_enc2_ciphertext_shape() -> None:
    ctx = context("paper", False)
    rng = CryptoRng.from_seed(2)
    sk = ctx.keygen(rng)
    m = ctx.enc2(sk, [[1, 2], [3, 4]], rng)
    assert isinstance(m, Enc2Ciphertext)
    assert m.shape == (2, 2)
    assert ctx.ring.shape(m.data) == (2, 2, 264, 11)


@pytest.mark.parametrize("name", ["paper", "paper-N30@N12", "fast@N12", "u64@N12"])
def test_one_pass_and_prepared_products_are_identical(name: str, restore_kernels: None) -> None:
    # Both forms of ×_C compute D(c)·M mod q exactly: the same ciphertext, bit for bit. The
    # packed form is built where the one-pass product is not compiled: numpy's path here.
    kernels.set_enabled(False)
    ctx = SecretContext.for_preset(name)
    rng = CryptoRng.from_seed(f"forms/{name}")
    sk = ctx.keygen(rng)
    c = ctx.enc(sk, [3, -4, 5], rng)
    cold = ctx.enc2(sk, 7, rng)
    warm = ctx.prepare_multiplier(Enc2Ciphertext(cold.params, cold.data))
    assert ctx.prepare_multiplier(warm) is warm
    a = ctx.mult_shared(cold, c)
    b = ctx.mult_shared(warm, c)
    assert np.array_equal(a.data, b.data)
    assert ctx.dec(sk, a).tolist() == [21, -28, 35]
    many = ctx.enc2(sk, [2, 3, 4], rng)
    assert ctx.dec(sk, ctx.mult(many, c)).tolist() == [6, -12, 20]
    assert ctx.dec(sk, ctx.mult(ctx.prepare_multiplier(many), c)).tolist() == [6, -12, 20]


def test_shared_multiplier_must_encrypt_one_integer(paper: tuple) -> None:
    ctx, sk, rng = paper
    with pytest.raises(CiphertextShapeError, match="one integer"):
        ctx.mult_shared(ctx.enc2(sk, [1, 2], rng), ctx.enc(sk, [1, 2], rng))


@pytest.mark.parametrize("kernels_on", [True, False])
@pytest.mark.parametrize("name", ["paper@N4", "paper", "fast@N3", "u64@N8"])
def test_mult_many_is_mult_shared_pair_by_pair(
    name: str, kernels_on: bool, restore_kernels: None
) -> None:
    kernels.set_enabled(kernels_on)
    ctx = SecretContext.for_preset(name)
    rng = CryptoRng.from_seed(f"mult-many/{name}")
    sk = ctx.keygen(rng)
    pairs = [
        (ctx.enc2(sk, 3, rng), ctx.enc(sk, [5, -6], rng)),
        (ctx.enc2(sk, -7, rng), ctx.enc(sk, 11, rng)),
        (ctx.enc2(sk, 2, rng), ctx.enc(sk, [[1, 2], [3, -4]], rng)),
    ]
    many = ctx.mult_many(pairs)
    for (m1, c2), got in zip(pairs, many, strict=True):
        want = ctx.mult_shared(m1, c2)
        assert got.data.shape == want.data.shape
        assert np.array_equal(got.data, want.data)  # bit for bit, not just the same plaintext
    assert ctx.dec(sk, many[2]).tolist() == [[2, 4], [6, -8]]
    with pytest.raises(CiphertextShapeError):
        ctx.mult_many([(ctx.enc2(sk, [1, 2], rng), ctx.enc(sk, [1, 2], rng))])
    assert ctx.mult_many([]) == []

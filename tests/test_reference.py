"""Tests of protocol.crypto.reference and cross-checks of the vectorised paths against it."""

from __future__ import annotations

import random
from functools import lru_cache
from typing import Final

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.crypto.lwe import Context
from protocol.crypto.params import PRESETS, ParamSet, get_preset
from protocol.crypto.reference import Reference, cmod, round_div
from protocol.crypto.rng import CryptoRng
from protocol.crypto.secret import SecretContext, SecretKey

SMALL: Final = [f"{name}@N10" for name in PRESETS if name.startswith("paper")] + [
    "fast@N16",
    "u64@N16",
]
CASES: Final = [(name, limbs) for name in SMALL for limbs in (False, True)]


@lru_cache(maxsize=32)
def context(name: str, limbs: bool) -> Context:
    """One Context per (preset, path)."""
    return SecretContext(get_preset(name), prefer_limbs=limbs)


def ctx_key(ctx: Context, sk_ref: list[int]) -> SecretKey:
    """The Context's SecretKey for a Reference key (centred ints)."""
    if ctx.params.secret == "uniform":
        return SecretKey(ctx.params, ctx.ring.from_ints(sk_ref), small=False)
    return SecretKey(ctx.params, np.array(sk_ref, dtype=np.int64), small=True)


def ref_key(ctx: Context, sk: SecretKey) -> list[int]:
    """A Context key as centred ints for the Reference."""
    q = ctx.params.q
    return [cmod(v, q) for v in sk.ints(ctx.ring)]


# -- the helpers, in numbers -------------------------------------------------------------
def test_cmod_is_centred() -> None:
    assert [cmod(a, 10) for a in (-6, -5, -1, 0, 4, 5, 6, 15)] == [4, -5, -1, 0, 4, -5, -4, -5]
    assert cmod(10**24 - 1, 10**24) == -1


@given(st.integers(-(10**30), 10**30), st.integers(1, 10**15))
def test_cmod_range(a: int, q: int) -> None:
    r = cmod(a, q)
    assert -q / 2 <= r < q / 2
    assert (r - a) % q == 0


def test_round_div_rounds_half_up() -> None:
    assert [round_div(a, 10) for a in (-16, -15, -14, -5, -4, 4, 5, 14, 15)] == [
        -2,
        -1,
        -1,
        0,
        0,
        0,
        1,
        1,
        2,
    ]


def test_reference_roundtrip_every_preset() -> None:
    rnd = random.Random(5)
    for name in SMALL:
        ps = get_preset(name)
        ref = Reference(ps, rnd)
        sk = ref.keygen()
        c1, c2 = ref.enc(sk, 12), ref.enc(sk, -7)
        assert ref.dec(sk, c1) == 12
        assert abs(ref.noise(sk, c1)) <= ps.error_max
        assert ref.dec(sk, ref.add(c1, c2)) == 5
        assert ref.dec(sk, ref.mult(ref.enc2(sk, 9), c2)) == -63


# -- cross-checks ---------------------------------------------------------------------------
@pytest.mark.parametrize(("name", "limbs"), CASES)
def test_fast_path_ciphertexts_decrypt_with_reference(name: str, limbs: bool) -> None:
    ctx = context(name, limbs)
    ref = Reference(ctx.params, random.Random(1))
    rng = CryptoRng.from_seed(f"to-ref/{name}")
    sk = ctx.keygen(rng)
    skr = ref_key(ctx, sk)
    msgs = [0, 1, -1, 123, -(ctx.params.p // 2), ctx.params.p - ctx.params.p // 2 - 1]
    c = ctx.to_ints(ctx.enc(sk, msgs, rng))
    assert [ref.dec(skr, row) for row in c] == msgs
    e = ctx.noise(sk, ctx.ciphertext_from_ints(c))
    assert [ref.noise(skr, row) for row in c] == [int(v) for v in e]


@pytest.mark.parametrize(("name", "limbs"), CASES)
def test_reference_ciphertexts_decrypt_with_fast_path(name: str, limbs: bool) -> None:
    ctx = context(name, limbs)
    ref = Reference(ctx.params, random.Random(2))
    skr = ref.keygen()
    sk = ctx_key(ctx, skr)
    msgs = [0, 7, -7, 99_999]
    c = ctx.ciphertext_from_ints([ref.enc(skr, m) for m in msgs])
    assert ctx.dec(sk, c).tolist() == msgs
    m2 = ctx.enc2_from_ints([ref.enc2(skr, 3)])
    out = ctx.mult(m2, ctx.ciphertext_from_ints([ref.enc(skr, -11)]))
    assert ctx.dec(sk, out).tolist() == [-33]


@pytest.mark.parametrize(("name", "limbs"), CASES)
def test_mult_is_bit_identical_to_reference(name: str, limbs: bool) -> None:
    ctx = context(name, limbs)
    ps = ctx.params
    ref = Reference(ps)
    rng = CryptoRng.from_seed(f"mult/{name}")
    sk = ctx.keygen(rng)
    c = ctx.enc(sk, [5, -6], rng)
    m = ctx.enc2(sk, [-3, 4], rng)
    c_ints, m_ints = ctx.to_ints(c), ctx.to_ints(m)
    d = ctx.digits(c)
    out = ctx.to_ints(ctx.mult(m, c))
    q = ps.q
    for k in range(2):
        row = [int(v) for v in c_ints[k]]
        assert [int(v) for v in d[k]] == ref.decompose(row)
        mat = [[int(v) for v in r] for r in m_ints[k]]
        assert [v % q for v in ref.mult(mat, row)] == [int(v) for v in out[k]]


@settings(max_examples=25, deadline=None)
@given(st.sampled_from(CASES), st.lists(st.integers(0, 2**200), min_size=1, max_size=4))
def test_digits_match_reference_on_any_entries(case: tuple[str, bool], raw: list[int]) -> None:
    ctx = context(*case)
    ps = ctx.params
    n1 = ps.n + 1
    row = [(raw[k % len(raw)] * (k + 1)) % ps.q for k in range(n1)]
    row[0] = ps.q - 1  # the largest entry exercises the top digit
    d = ctx.digits(ctx.ciphertext_from_ints([row]))[0]
    assert [int(v) for v in d] == Reference(ps).decompose(row)
    assert int(np.abs(d).max()) <= ps.digit_max


def test_balanced_top_digit_rule_when_q_is_not_a_power_of_B() -> None:
    # q = 9·10^23 < 10^24: the top balanced digit keeps its carry and may exceed ⌊B/2⌋
    ps = ParamSet(
        name="balanced9",
        n=4,
        p=9 * 10**12,
        L=10**11,
        base=10,
        digits="balanced",
        error="uniform",
        error_bound=100,
    )
    assert ps.n_digits == 24 and ps.digit_max == 9
    ctx = SecretContext(ps)
    ref = Reference(ps)
    rows = [[ps.q - 1, 10**23 * 8 + 6 * 10**22, 5 * 10**23, 1, 0]]
    d = ctx.digits(ctx.ciphertext_from_ints(rows))[0]
    assert [int(v) for v in d] == ref.decompose(rows[0])
    top = [int(v) for v in d[23 * 5 : 24 * 5]]
    assert top == [9, 9, 5, 0, 0]  # 8.6·10^23 carries into 9; q − 1 = 8.99…·10^23 into 9
    assert max(abs(v) for v in d[: 23 * 5]) <= 5

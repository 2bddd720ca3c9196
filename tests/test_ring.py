"""Property tests of protocol.crypto.ring against Python-int arithmetic, on both paths.

Every operation of both rings (U64Ring where q = 2^k <= 2^64, LimbRing for every modulus) is
checked entry by entry against the same equation on Python's arbitrary-precision integers,
including the fused hot paths that protocol.crypto.lwe uses, and the samplers are checked to
read the keystream exactly as the documented rejection rule does (golden vectors depend on it).
"""

from __future__ import annotations

import warnings
from functools import cache
from typing import Final

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol.crypto.errors import ModulusRangeError, ParameterError
from protocol.crypto.ring import LIMB_BITS, LimbRing, Ring, U64Ring
from protocol.crypto.rng import CryptoRng

MODULI: Final = [10**24, 10**25, 2**40, 2**64, 2**96, 2**128, 3 * 10**20 + 7]
#: (name, ring) for every modulus on the limb path and, where q = 2^k <= 2^64, on uint64
RINGS: Final = [(f"limb:{q}", q, False) for q in MODULI] + [
    (f"u64:{q}", q, True) for q in MODULI if q & (q - 1) == 0 and q <= 2**64
]
IDS: Final = [name for name, _, _ in RINGS]
#: (L, p) with L·p = q that Dec must handle exactly; 3·10^20 + 7 = 1291 · 232378001549186677
SCALES: Final[dict[int, list[tuple[int, int]]]] = {
    10**24: [(10**11, 10**13), (10**12, 10**12)],
    10**25: [(10**12, 10**13)],
    2**40: [(2**20, 2**20), (2, 2**39)],
    2**64: [(2**40, 2**24)],
    2**96: [(2**54, 2**42), (2**45, 2**51)],
    3 * 10**20 + 7: [(1291, 232378001549186677), (232378001549186677, 1291)],
}
BASES: Final = [2, 7, 10, 16, 2**16]
PROPERTY: Final = settings(
    max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)


@cache
def ring_of(q: int, u64: bool) -> Ring:
    """One ring per (modulus, path)."""
    return U64Ring(q) if u64 else LimbRing(q)


def n_digits(q: int, base: int) -> int:
    """The smallest l with base^l >= q."""
    length, power = 1, base
    while power < q:
        power *= base
        length += 1
    return length


@st.composite
def elements(draw: st.DrawFn, q: int, min_size: int = 1, max_size: int = 12) -> list[int]:
    """Entries of Z_q: uniform ones mixed with the boundaries 0, 1, q/2 ± 1 and q − 1."""
    edges = sorted({0, 1, q // 2 - 1, q // 2, (q + 1) // 2, q - 2, q - 1})
    one = st.one_of(st.integers(0, q - 1), st.sampled_from(edges))
    return draw(st.lists(one, min_size=min_size, max_size=max_size))


@st.composite
def ring_and_values(draw: st.DrawFn) -> tuple[Ring, list[int]]:
    """A ring and entries of its Z_q."""
    _, q, u64 = draw(st.sampled_from(RINGS))
    return ring_of(q, u64), draw(elements(q))


def ints(ring: Ring, x: np.ndarray) -> list[int]:
    """Entries of an element array as a flat list of Python ints."""
    return [int(v) for v in ring.to_ints(x).reshape(-1)]


def canonical(ring: Ring, x: np.ndarray) -> None:
    """x is a valid element array: right dtype, and (limbs) every limb in [0, 2^16)."""
    ring.check(x)
    if isinstance(ring, LimbRing):
        assert x.min(initial=0) >= 0 and x.max(initial=0) < 1 << LIMB_BITS
    assert all(0 <= v < ring.q for v in ints(ring, x))


# -- element-wise arithmetic -------------------------------------------------------------
@PROPERTY
@given(st.data())
def test_add_sub(data: st.DataObject) -> None:
    ring, a = data.draw(ring_and_values())
    b = data.draw(elements(ring.q, len(a), len(a)))
    xa, xb = ring.from_ints(a), ring.from_ints(b)
    q = ring.q
    s, d = ring.add(xa, xb), ring.sub(xa, xb)
    canonical(ring, s)
    canonical(ring, d)
    assert ints(ring, s) == [(u + v) % q for u, v in zip(a, b, strict=True)]
    assert ints(ring, d) == [(u - v) % q for u, v in zip(a, b, strict=True)]


int64s = st.one_of(
    st.integers(-(2**63), 2**63 - 1),
    st.integers(-(2**16), 2**16),
    st.sampled_from([-(2**63), 2**63 - 1, -1, 0, 1, 2**31, -(2**47)]),
)


@PROPERTY
@given(st.data())
def test_mul_small_and_from_signed(data: st.DataObject) -> None:
    ring, a = data.draw(ring_and_values())
    s = data.draw(st.lists(int64s, min_size=len(a), max_size=len(a)))
    q = ring.q
    prod = ring.mul_small(ring.from_ints(a), np.array(s, dtype=np.int64))
    canonical(ring, prod)
    assert ints(ring, prod) == [(u * v) % q for u, v in zip(a, s, strict=True)]
    scalar = ring.mul_small(ring.from_ints(a), s[0])
    assert ints(ring, scalar) == [(u * s[0]) % q for u in a]
    b = data.draw(elements(q, len(a), len(a)))
    fused = ring.muladd_small(ring.from_ints(b), ring.from_ints(a), np.array(s, dtype=np.int64))
    canonical(ring, fused)
    assert ints(ring, fused) == [(w + u * v) % q for w, u, v in zip(b, a, s, strict=True)]
    signed = ring.from_signed(np.array(s, dtype=np.int64))
    canonical(ring, signed)
    assert ints(ring, signed) == [v % q for v in s]


#: (a, b) pairs of uint64 scalars whose sum, difference or b·s overflows 64 bits
WRAPPING: Final = [
    (2**64 - 1, 1),
    (2**64 - 1, 2**64 - 1),
    (2**63, 2**63),
    (0, 1),
    (1, 2**64 - 1),
    (12345, 2**63 + 99),
]


@pytest.mark.parametrize("q", [2**64, 2**40])
@pytest.mark.parametrize(("a", "b"), WRAPPING)
def test_u64_scalar_arithmetic_wraps_without_warnings(q: int, a: int, b: int) -> None:
    """One ciphertext's b and A·sk are numpy uint64 *scalars*: numpy warns when scalar
    arithmetic overflows (arrays wrap silently), so U64Ring must wrap them without a warning."""
    ring = U64Ring(q)
    xa, xb = ring.from_ints([a])[0], ring.from_ints([b])[0]  # as a row's b is indexed out
    assert all(type(v) is np.uint64 for v in (xa, xb))  # numpy scalars, not 0-d arrays
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s, d = ring.add(xa, xb), ring.sub(xa, xb)
        fused = [(v, ring.muladd_small(xa, xb, v)) for v in (3, -1, 2**63 - 1, -(2**63))]
    assert int(s) == (a + b) % 2**64 % q
    assert int(d) == (a - b) % 2**64 % q
    for v, r in fused:
        assert int(r) == (a + b * v) % 2**64 % q


@PROPERTY
@given(st.data())
def test_dot_big_and_small_key(data: st.DataObject) -> None:
    _, q, u64 = data.draw(st.sampled_from(RINGS))
    ring = ring_of(q, u64)
    n = data.draw(st.integers(1, 40))
    rows = data.draw(st.integers(1, 5))
    a = [data.draw(elements(q, n, n)) for _ in range(rows)]
    key = data.draw(elements(q, n, n))
    small = data.draw(st.lists(st.integers(-40, 40), min_size=n, max_size=n))
    xa = ring.from_ints(a)
    big = ring.dot(xa, ring.from_ints(key), small_key=False)
    canonical(ring, big)
    assert ints(ring, big) == [sum(u * k for u, k in zip(r, key, strict=True)) % q for r in a]
    sm = ring.dot(xa, np.array(small, dtype=np.int64), small_key=True)
    assert ints(ring, sm) == [sum(u * k for u, k in zip(r, small, strict=True)) % q for r in a]
    plan = ring.prepare_key(np.array(small, dtype=np.int64), True)
    assert ints(ring, ring.dot_prepared(xa, plan)) == ints(ring, sm)


def reference_digits(x: int, q: int, base: int, count: int, balanced: bool) -> list[int]:
    """Base-B digits of x in [0, q): unsigned, or balanced with carries (top wraps if B^l = q)."""
    ds, v = [], x
    for _ in range(count):
        v, d = divmod(v, base)
        ds.append(d)
    if not balanced:
        return ds
    half, carry, out = (base + 1) // 2, 0, []
    wrap = base**count == q
    for i, d in enumerate(ds):
        v = d + carry
        carry = 0
        if (i < count - 1 or wrap) and v >= half:
            v -= base
            carry = 1
        out.append(v)
    return out


@PROPERTY
@given(st.data(), st.sampled_from(BASES), st.booleans(), st.sampled_from([0, 1, -1]))
def test_digits(data: st.DataObject, base: int, balanced: bool, extra: int) -> None:
    ring, a = data.draw(ring_and_values())
    q = ring.q
    # l digits (what the scheme uses), one more, and one fewer (truncated: legacy path)
    count = max(1, n_digits(q, base) + extra)
    d = ring.digits(ring.from_ints(a), base, count, balanced)
    assert d.shape == (len(a), count) and d.dtype == np.int64
    for row, x in zip(d.tolist(), a, strict=True):
        assert row == reference_digits(x, q, base, count, balanced)
        if base**count >= q:
            assert sum(v * base**i for i, v in enumerate(row)) % q == x


@PROPERTY
@given(st.data())
def test_combine(data: st.DataObject) -> None:
    _, q, u64 = data.draw(st.sampled_from(RINGS))
    ring = ring_of(q, u64)
    r, c = data.draw(st.integers(1, 30)), data.draw(st.integers(1, 4))
    dmax = data.draw(st.sampled_from([1, 9, 2**15]))
    d = data.draw(st.lists(st.integers(-dmax, dmax), min_size=r, max_size=r))
    m = [data.draw(elements(q, c, c)) for _ in range(r)]
    xm = ring.from_ints(m)
    want = [sum(d[i] * m[i][j] for i in range(r)) % q for j in range(c)]
    out = ring.combine(np.array(d, dtype=np.int64), xm)
    canonical(ring, out)
    assert ints(ring, out) == want
    if isinstance(ring, LimbRing):
        assert ints(ring, ring.combine(np.array(d), xm.astype(np.float64))) == want


def reference_mult(
    m: list[list[int]], c: list[int], q: int, base: int, length: int, balanced: bool
) -> list[int]:
    """D(c)·M mod q on Python ints, M with l·C rows in digit-major order (the rows of R)."""
    cols = len(c)
    digits = [reference_digits(v, q, base, length, balanced) for v in c]
    d_major = [digits[j][i] for i in range(length) for j in range(cols)]
    return [sum(d_major[r] * m[r][k] for r in range(length * cols)) % q for k in range(cols)]


@PROPERTY
@given(st.data(), st.sampled_from([2, 10, 2**16]), st.booleans())
def test_packed_mult_matches_python(data: st.DataObject, base: int, balanced: bool) -> None:
    # The ×_C form: an Enc2-shaped matrix (l·C rows in digit-major order) times D(c).
    _, q, u64 = data.draw(st.sampled_from(RINGS))
    ring = ring_of(q, u64)
    cols = data.draw(st.integers(1, 5))
    length = n_digits(q, base)
    rows = length * cols
    m = [data.draw(elements(q, cols, cols)) for _ in range(rows)]
    c = data.draw(elements(q, cols, cols))
    xm, xc = ring.from_ints(m), ring.from_ints(c)
    want = reference_mult(m, c, q, base, length, balanced)
    dmax = max(base - 1, (base + 1) // 2)
    packed = ring.pack_matrix(xm, dmax, length)
    if packed is None:
        assert isinstance(ring, U64Ring) or rows * dmax * (2**32 - 1) >= 2**62
        return
    entry_major = ring.digits(xc, base, length, balanced)
    assert ints(ring, ring.combine_packed(entry_major, packed)) == want
    out = ring.mult_packed(xc, base, length, balanced, packed)
    canonical(ring, out)
    assert ints(ring, out) == want


@PROPERTY
@given(st.data(), st.sampled_from([2, 10, 2**16]), st.booleans(), st.integers(1, 3))
def test_one_pass_mult_matches_python(
    data: st.DataObject, base: int, balanced: bool, batch: int
) -> None:
    # ×_C without a packed form: one matrix, several ciphertexts, on storage-form matrices.
    _, q, u64 = data.draw(st.sampled_from(RINGS))
    ring = ring_of(q, u64)
    cols = data.draw(st.integers(1, 5))
    length = n_digits(q, base)
    rows = length * cols
    m = [data.draw(elements(q, cols, cols)) for _ in range(rows)]
    cs = [data.draw(elements(q, cols, cols)) for _ in range(batch)]
    xm, xc = ring.compact(ring.from_ints(m)), ring.from_ints(cs)
    want = [reference_mult(m, c, q, base, length, balanced) for c in cs]
    out = ring.mult_cold(xc, base, length, balanced, xm)
    canonical(ring, out)
    assert out.shape == xc.shape
    assert [ints(ring, row) for row in out] == want
    if isinstance(ring, LimbRing):  # int64 working limbs give the same products
        assert ints(ring, ring.mult_cold(xc, base, length, balanced, xm.astype(np.int64))) == [
            v for row in want for v in row
        ]


@pytest.mark.parametrize("q", [10**24, 10**25, 2**96, 3 * 10**20 + 7])
def test_limb_storage_form_is_uint16_and_exact(q: int) -> None:
    ring = LimbRing(q)
    vals = [0, 1, q // 2, q - 1]
    x = ring.from_ints(vals)
    u = ring.compact(x)
    assert u.dtype == np.uint16 and ints(ring, u) == vals
    ring.check(u)
    assert ring.compact(u) is u
    back = ring.from_bytes(ring.to_bytes(u), (4,), compact=True)
    assert back.dtype == np.uint16 and not back.flags.writeable  # a view of the bytes
    assert ints(ring, back) == vals


@pytest.mark.parametrize("q", [10**24, 10**25, 3 * 10**20 + 7])
def test_from_bytes_settles_ties_on_the_top_word_exactly(q: int) -> None:
    # Entries whose top 32-bit word (or top limb) equals q's: valid just below q, refused at q.
    ring = LimbRing(q)
    width = ring.width
    top_shift = 16 * (ring.K - 2) if ring.K % 2 == 0 else 16 * (ring.K - 1)
    tie_low = (q >> top_shift) << top_shift  # same top word as q, lowest below it
    for compact in (False, True):
        good = [tie_low, q - 1, 5]
        data = b"".join(v.to_bytes(width, "little") for v in good)
        assert ints(ring, ring.from_bytes(data, (3,), compact=compact)) == good
        bad = [tie_low, 7, q]
        data = b"".join(v.to_bytes(width, "little") for v in bad)
        with pytest.raises(ModulusRangeError, match=f"entry 2 = {q} "):
            ring.from_bytes(data, (3,), compact=compact)


# -- Dec ------------------------------------------------------------------------------------
def reference_round(x: int, q: int, lscale: int, p: int) -> tuple[int, int]:
    """Centre x, m = ⌈x/L⌋ half up, centred in Z_p, and the noise x − L·m."""
    c = x - q if x >= (q + 1) // 2 else x
    m = (2 * c + lscale) // (2 * lscale)
    noise = c - m * lscale
    return (m - p if 2 * m >= p else m), noise


def round_cases() -> list[tuple[int, bool, int, int]]:
    """(q, u64, L, p) for every ring with an exact Dec."""
    return [(q, u64, lscale, p) for _, q, u64 in RINGS for lscale, p in SCALES.get(q, [])]


@st.composite
def phases(draw: st.DrawFn, q: int, lscale: int) -> list[int]:
    """Phases around every rounding boundary: ties k·L ± L/2, ±q/2, 0, q − 1 and uniform."""
    k = draw(st.integers(-(q // lscale) // 2 - 1, (q // lscale) // 2 + 1))
    delta = draw(st.sampled_from([-1, 0, 1]))
    around = [k * lscale + lscale // 2 + delta, k * lscale - lscale // 2 + delta, k * lscale]
    edges = [0, 1, q - 1, q // 2, q // 2 - 1, (q + 1) // 2, lscale // 2, q - lscale // 2]
    rand = draw(st.lists(st.integers(0, q - 1), max_size=6))
    return [v % q for v in around + edges + rand]


@PROPERTY
@given(st.data())
def test_round_div(data: st.DataObject) -> None:
    q, u64, lscale, p = data.draw(st.sampled_from(round_cases()))
    ring = ring_of(q, u64)
    x = data.draw(phases(q, lscale))
    m, e = ring.round_div(ring.from_ints(x), lscale, p)
    assert m.dtype == np.int64 and e.dtype == np.int64
    for v, mi, ei in zip(x, m.tolist(), e.tolist(), strict=True):
        assert (mi, ei) == reference_round(v, q, lscale, p), v


def test_round_div_refuses_inexact_parameters() -> None:
    ring = ring_of(2**128, False)
    with pytest.raises(ParameterError):
        ring.round_div(ring.zeros((1,)), 2**59, 2**69)
    with pytest.raises(ParameterError):
        ring.round_div(ring.zeros((1,)), 2**76, 2**52)
    with pytest.raises(ParameterError):
        ring_of(2**64, True).round_div(ring_of(2**64, True).zeros((1,)), 10, 2**60)


@PROPERTY
@given(st.data())
def test_phase_and_phase_round(data: st.DataObject) -> None:
    # Dec in one pass: b + A·sk, then the rounding, against Python ints.
    q, u64, lscale, p = data.draw(st.sampled_from(round_cases()))
    ring = ring_of(q, u64)
    n = data.draw(st.integers(1, 20))
    small = data.draw(st.booleans())
    if small:
        key = data.draw(st.lists(st.integers(-2, 2), min_size=n, max_size=n))
        xkey = np.array(key, dtype=np.int64)
    else:
        key = data.draw(elements(q, n, n))
        xkey = ring.from_ints(key)
    rows = [data.draw(elements(q, n + 1, n + 1)) for _ in range(data.draw(st.integers(1, 4)))]
    plan = ring.prepare_key(xkey, small)
    xc = ring.from_ints(rows)
    ph = [(r[0] + sum(a * k for a, k in zip(r[1:], key, strict=True))) % q for r in rows]
    got = ring.phase(xc, plan)
    canonical(ring, got)
    assert ints(ring, got) == ph
    m, e = ring.phase_round(xc, plan, lscale, p)
    assert list(zip(m.tolist(), e.tolist(), strict=True)) == [
        reference_round(v, q, lscale, p) for v in ph
    ]


@PROPERTY
@given(st.data())
def test_enc_rows_is_the_equation_and_reads_the_stream_in_order(data: st.DataObject) -> None:
    q, u64, lscale, p = data.draw(st.sampled_from(round_cases()))
    ring = ring_of(q, u64)
    n, count = data.draw(st.integers(1, 12)), data.draw(st.integers(1, 4))
    seed = data.draw(st.integers(0, 2**32))
    small = data.draw(st.booleans())
    rng_k = CryptoRng.from_seed(seed)
    key = rng_k.ternary(n) if small else ring.uniform((n,), rng_k)
    key_ints = [int(v) for v in key] if small else ints(ring, key)
    m = data.draw(st.lists(st.integers(-(p // 2), p - p // 2 - 1), min_size=count, max_size=count))
    big = max(0, lscale // 2 - 1)  # the largest error a parameter set may inject
    err = st.one_of(st.integers(-1000, 1000), st.integers(-big, big), st.sampled_from([-big, big]))
    errs = data.draw(st.lists(err, min_size=count, max_size=count))
    rng = CryptoRng.from_seed(seed + 1)
    out = ring.enc_rows(
        (count,),
        n,
        ring.prepare_key(key, small),
        np.array(m),
        lscale,
        lambda k: np.array(errs[:k], dtype=np.int64),
        rng,
    )
    canonical(ring, out)
    assert ring.shape(out) == (count, n + 1)
    # Same A as uniform() from the same stream position, and the same position afterwards.
    twin = CryptoRng.from_seed(seed + 1)
    a = ring.uniform((count, n), twin)
    if ring.extra_dims:
        assert (out[:, 1:, :] == a).all()
    else:
        assert (out[:, 1:] == a).all()
    assert rng.bytes(16) == twin.bytes(16)
    rows = ring.to_ints(out).tolist()
    for row, mi, ei in zip(rows, m, errs, strict=True):
        ask = sum(int(u) * k for u, k in zip(row[1:], key_ints, strict=True))
        assert int(row[0]) == (-ask + lscale * mi + ei) % q


# -- sampling and bytes ---------------------------------------------------------------------
def reference_uniform(q: int, n: int, rng: CryptoRng) -> list[int]:
    """The documented sampler: rounds of 2·missing + 16 candidates, top limb masked, < q kept."""
    K = max(1, -(-(q - 1).bit_length() // LIMB_BITS))
    top = (1 << ((q - 1).bit_length() - LIMB_BITS * (K - 1))) - 1
    out: list[int] = []
    while len(out) < n:
        m = 2 * (n - len(out)) + 16
        words = rng.uint16(m * K).reshape(m, K).tolist()
        for w in words:
            w[-1] &= top
            v = sum(x << (LIMB_BITS * t) for t, x in enumerate(w))
            if v < q:
                out.append(v)
    return out[:n]


@settings(max_examples=10, deadline=None)
@given(st.sampled_from([q for q in MODULI if q & (q - 1)]), st.integers(0, 2000), st.integers())
def test_uniform_reads_the_documented_stream(q: int, n: int, seed: int) -> None:
    ring = ring_of(q, False)
    a, b = CryptoRng.from_seed(seed), CryptoRng.from_seed(seed)
    got = ring.uniform((n,), a)
    canonical(ring, got)
    assert ints(ring, got) == reference_uniform(q, n, b)
    assert a.bytes(16) == b.bytes(16)


@pytest.mark.parametrize("q", [q for q in MODULI if q & (q - 1) == 0])
def test_uniform_power_of_two_reads_k_limbs_per_entry(q: int) -> None:
    ring = ring_of(q, False)
    K = ring.K  # type: ignore[attr-defined]
    a, b = CryptoRng.from_seed(5), CryptoRng.from_seed(5)
    n = 40_000  # several keystream chunks
    got = ring.uniform((n,), a)
    words = b.uint16(n * K).reshape(n, K).astype(object)
    want = [sum(int(x) << (LIMB_BITS * t) for t, x in enumerate(w)) % q for w in words]
    assert ints(ring, got) == want
    if q == 2**64:  # K = 4 limbs are one uint64 word: both paths read the same bytes
        c = CryptoRng.from_seed(5)
        assert ints(ring_of(q, True), ring_of(q, True).uniform((n,), c)) == want


@PROPERTY
@given(ring_and_values())
def test_bytes_roundtrip(case: tuple[Ring, list[int]]) -> None:
    ring, a = case
    x = ring.from_ints(a)
    data = ring.to_bytes(x)
    assert len(data) == ring.width * len(a)
    assert data == b"".join(v.to_bytes(ring.width, "little") for v in a)
    back = ring.from_bytes(data, (len(a),))
    ring.check(back)
    assert ints(ring, back) == a


@pytest.mark.parametrize(("name", "q", "u64"), RINGS, ids=IDS)
def test_from_bytes_refuses_entries_outside_zq(name: str, q: int, u64: bool) -> None:
    ring = ring_of(q, u64)
    width = ring.width
    if q == 1 << (8 * width):
        # every byte string is an element: nothing to refuse
        top = (1 << (8 * width)) - 1
        assert ints(ring, ring.from_bytes(top.to_bytes(width, "little"), (1,))) == [top]
        return
    for bad in (q, q + 1, (1 << (8 * width)) - 1):
        data = (5).to_bytes(width, "little") + bad.to_bytes(width, "little")
        with pytest.raises(ModulusRangeError, match=f"entry 1 = {bad} "):
            ring.from_bytes(data, (2,))
    ok = (q - 1).to_bytes(width, "little")
    assert ints(ring, ring.from_bytes(ok, (1,))) == [q - 1]
    with pytest.raises(ModulusRangeError):
        ring.from_bytes(ok[:-1], (1,))

"""protocol/crypto/kernels.py: the compiled loops return bit for bit what numpy returns."""

from __future__ import annotations

import os
import subprocess
import sys
from typing import Final

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_ring import n_digits  # the smallest l with base^l >= q

from protocol.crypto import kernels
from protocol.crypto.ring import LimbRing

PROPERTY: Final = settings(
    max_examples=25,
    deadline=None,
    # restore_kernels (tests/conftest.py) only has to act once, after the last example
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
#: the paper's moduli and a few the kernels must not special-case (odd, 2^96, 2^128)
MODULI: Final = [10**24, 10**25, 3 * 10**20 + 7, 2**96, 2**128 - 159]

pytestmark = pytest.mark.skipif(not kernels.enabled(), reason="numba kernels unavailable here")


def both_paths(fn):  # type: ignore[no-untyped-def]
    """fn() with the kernels off and on."""
    kernels.set_enabled(False)
    off = fn()
    kernels.set_enabled(True)
    on = fn()
    return off, on


@pytest.mark.parametrize("dmax", [1, 9, 300, 4_095, 4_096, 5_000, 32_767, 32_768, 32_769, 2**20])
def test_limb_gemv_is_the_integer_product(dmax: int) -> None:
    # int32 row blocks below 2^31; int32 products summed in int64 where blocks would be short
    # (base-2^16 digits); the int64 loop once one product would overflow int32.
    rng = np.random.default_rng(dmax)
    rows, span = 1000, 37
    m = rng.integers(0, 1 << 16, size=(rows, span), dtype=np.uint16)
    d = rng.integers(-dmax, dmax + 1, size=(3, rows), dtype=np.int64)
    d[:, :4] = [dmax, -dmax, 0, dmax]  # the extremes are present
    want = d @ m.astype(np.int64)
    np.testing.assert_array_equal(kernels.limb_gemv(m, d, dmax), want)


def test_limb_gemv_reads_read_only_and_unaligned_views() -> None:
    # Wire blocks are views of received bytes: read-only, at any offset.
    rng = np.random.default_rng(7)
    m = rng.integers(0, 1 << 16, size=(50, 12), dtype=np.uint16)
    raw = b"\x00" + m.tobytes()
    view = np.frombuffer(raw, dtype="<u2", offset=1).reshape(50, 12)
    assert not view.flags.writeable and not view.flags.aligned
    d = rng.integers(-9, 10, size=(2, 50), dtype=np.int64)
    np.testing.assert_array_equal(kernels.limb_gemv(view, d, 9), d @ m.astype(np.int64))


@PROPERTY
@given(st.data(), st.sampled_from(MODULI), st.sampled_from([3, 7, 10, 1000, 10**6]))
def test_digits_match_the_numpy_path(
    restore_kernels: None, data: st.DataObject, q: int, base: int
) -> None:
    ring = LimbRing(q)
    vals = data.draw(
        st.lists(
            st.one_of(st.integers(0, q - 1), st.sampled_from([0, 1, q // 2, q - 2, q - 1])),
            min_size=1,
            max_size=20,
        )
    )
    balanced = data.draw(st.booleans())
    count = n_digits(q, base) + data.draw(st.sampled_from([0, 1]))
    x = ring.from_ints(vals)
    off, on = both_paths(lambda: ring.digits(x, base, count, balanced))
    np.testing.assert_array_equal(on, off)
    for row, v in zip(on.tolist(), vals, strict=True):
        assert sum(dg * base**i for i, dg in enumerate(row)) % q == v


@PROPERTY
@given(st.data(), st.sampled_from(MODULI), st.sampled_from([2, 10, 2**16]), st.booleans())
def test_one_pass_mult_matches_the_numpy_path(
    restore_kernels: None, data: st.DataObject, q: int, base: int, balanced: bool
) -> None:
    ring = LimbRing(q)
    cols = data.draw(st.integers(1, 6))
    batch = data.draw(st.integers(1, 3))
    length = n_digits(q, base)
    ent = st.one_of(st.integers(0, q - 1), st.sampled_from([0, 1, q - 1]))
    m = [data.draw(st.lists(ent, min_size=cols, max_size=cols)) for _ in range(length * cols)]
    cs = [data.draw(st.lists(ent, min_size=cols, max_size=cols)) for _ in range(batch)]
    xm, xc = ring.compact(ring.from_ints(m)), ring.from_ints(cs)
    off, on = both_paths(lambda: ring.mult_cold(xc, base, length, balanced, xm))
    np.testing.assert_array_equal(on, off)


def test_paper_sized_mult_is_exact(restore_kernels: None) -> None:
    # One Enc2-shaped matrix at the paper's modulus and base (3025 × 121 at N = 120; here
    # N = 30 to stay quick): both paths agree and equal Python ints on sampled columns.
    q, base, cols = 10**25, 10, 31
    ring = LimbRing(q)
    length = n_digits(q, base)
    rng = np.random.default_rng(1)
    m = [[int(v) % q for v in rng.integers(0, 2**62, size=cols)] for _ in range(length * cols)]
    c = [[int(v) % q for v in rng.integers(0, 2**62, size=cols)]]
    xm, xc = ring.compact(ring.from_ints(m)), ring.from_ints(c)
    off, on = both_paths(lambda: ring.mult_cold(xc, base, length, False, xm))
    np.testing.assert_array_equal(on, off)
    digits = [[(v // base**i) % base for i in range(length)] for v in c[0]]
    d_major = [digits[j][i] for i in range(length) for j in range(cols)]
    for k in (0, cols // 2, cols - 1):
        want = sum(d_major[r] * m[r][k] for r in range(length * cols)) % q
        assert int(ring.to_ints(on[0, k])) == want


def limbs_mod(z: np.ndarray, q: int, K: int) -> np.ndarray:
    """The canonical K limbs of Σ_t z_t·2^(16t) mod q, row by row, on Python ints."""
    out = []
    for row in z:
        v = sum(int(x) << (16 * t) for t, x in enumerate(row)) % q
        out.append([(v >> (16 * j)) & 0xFFFF for j in range(K)])
    return np.array(out, dtype=np.int64).reshape(len(z), K)


#: odd moduli just above and below limb boundaries, where a fold barely shrinks the value
REDUCE_MODULI: Final = [
    *MODULI,
    3,
    65_537,
    2**64 + 13,
    2**79 + 1,
    2**80 - 65,
    7 * 10**24 + 1,
    2**17,
    2**64,
    2**95,
]


@pytest.mark.parametrize("q", REDUCE_MODULI)
@pytest.mark.parametrize("bits", [16, 33, 47, 62])
def test_reduction_is_the_integer_residue(restore_kernels: None, q: int, bits: int) -> None:
    # Signed limb sums up to 2^62, shorter and longer than q's K limbs, both paths.
    ring = LimbRing(q)
    rng = np.random.default_rng(q % 1000 + bits)
    for cols in sorted({1, ring.K, ring.K + 1, 2 * ring.K + 3}):
        z = rng.integers(-(1 << bits) + 1, 1 << bits, size=(200, cols), dtype=np.int64)
        z[0], z[1], z[2] = (1 << bits) - 1, -(1 << bits) + 1, 0  # the extremes and zero
        want = limbs_mod(z, q, ring.K)
        off, on = both_paths(lambda z=z: ring._reduce(z.copy(), bits))
        np.testing.assert_array_equal(on, want)
        np.testing.assert_array_equal(off, want)


def test_reduction_table_must_cover_the_limbs() -> None:
    ring = LimbRing(10**24)
    with pytest.raises(ValueError, match="does not cover"):
        kernels.reduce_rows(np.zeros((1, 8), dtype=np.int64), ring._fold_table(8), ring._qk, ring.q)


@pytest.mark.parametrize("q", [10**24, 10**25, 3 * 10**20 + 7, 2**80 - 65, 65_537])
def test_entry_check_finds_the_first_entry_at_or_above_q(restore_kernels: None, q: int) -> None:
    # Entries below q pass; q itself, q + 1 and values tying q's top limbs are found where
    # planted, in read-only views of bytes as the decoder hands them out.
    ring = LimbRing(q)
    rng = np.random.default_rng(q % 997)
    vals = [int(v) % q for v in rng.integers(0, 2**62, size=400)]
    vals[:3] = [q - 1, 0, q - 1 - (q - 1) % (1 << 16)]  # a top-limb tie below q
    base = ring.compact(ring.from_ints(vals))
    for bad_at, bad in [(None, None), (0, q), (250, q + 1), (399, 2 ** (16 * ring.K) - 1)]:
        u = base.copy()
        if bad_at is not None:
            u[bad_at] = [(bad >> (16 * j)) & 0xFFFF for j in range(ring.K)]
        raw = b"\0" + u.tobytes()  # odd offset: unaligned, as msgpack leaves bins
        view = np.frombuffer(raw, dtype="<u2", offset=1).reshape(u.shape)
        off, on = both_paths(lambda view=view: ring._first_ge_q(view))
        assert on == off == (-1 if bad_at is None else bad_at)


def test_env_var_turns_the_kernels_off() -> None:
    code = "from protocol.crypto import kernels; print(kernels.enabled(), kernels.warm_up())"
    env = {**os.environ, kernels.ENV_VAR: "numpy"}
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "False"]


def test_encrypting_and_decrypting_never_load_numba() -> None:
    # An agent only encrypts and decrypts: the kernels (and numba's ≈ 115 MiB) stay unloaded
    # until something asks for ×_C, as the edge does at start.
    code = (
        "import sys\n"
        "from protocol.crypto import kernels\n"
        "from protocol.crypto.rng import CryptoRng\n"
        "from protocol.crypto.secret import SecretContext\n"
        "ctx = SecretContext.for_preset('paper'); rng = CryptoRng.from_seed(1)\n"
        "sk = ctx.keygen(rng)\n"
        "c, c2 = ctx.enc(sk, [3, -4], rng), ctx.enc2(sk, 5, rng)\n"
        "assert ctx.dec(sk, c).tolist() == [3, -4]\n"
        "print('numba' in sys.modules, kernels.ready())\n"
        "assert ctx.dec(sk, ctx.mult_shared(c2, c)).tolist() == [15, -20]\n"
        "print('numba' in sys.modules, kernels.ready())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "False", "True", "True"]


def test_kernels_load_from_numbas_cache_in_a_new_process() -> None:
    # Every edge process (and worker) warms the kernels up before it announces itself: from
    # the on-disk cache that is about 1 s, compiled afresh about 7 s, which edge restarts and
    # replica take-overs cannot afford. A kernel that calls another jitted closure is never
    # cached, so this fails the moment one does.
    code = (
        "from protocol.crypto import kernels\n"
        "kernels.warm_up()\n"
        "print(sum(sum(f.stats.cache_misses.values()) for f in kernels._state['kernels'].values()))"
    )
    runs = [
        subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180)
        for _ in range(2)
    ]
    assert all(r.returncode == 0 for r in runs), runs[-1].stderr
    assert runs[1].stdout.split() == ["0"]  # the second process compiled nothing


def test_set_enabled_reports_the_previous_setting(restore_kernels: None) -> None:
    assert kernels.set_enabled(False) is True
    assert kernels.enabled() is False
    assert kernels.set_enabled(True) is False
    assert kernels.enabled() is True

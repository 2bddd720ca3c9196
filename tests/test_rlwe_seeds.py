"""Seeded parts reveal nothing about m, and the wire layout round-trips with the stated sizes.

RGSW(m) adds m·B^i to the ``a`` part of rows d … 2d−1. Were those rows regenerable from a seed
the receiver holds, a_row − expand(seed) would be the constant m·B^i in every NTT slot and give
m away. :func:`attack` is that receiver: given only the wire bytes, it subtracts the expansion
of every seed in them (for every row index) from every ``a`` part in them and looks for a
constant difference. It must recover nothing from our RGSWs — and it does recover m from an
RGSW built the leaky way, which shows the test would catch the mistake.
"""

from __future__ import annotations

import numpy as np
import pytest

from protocol.crypto.errors import CiphertextShapeError, ModulusRangeError
from protocol.crypto.rlwe import evaluator as ev
from protocol.crypto.rlwe import keys, wire
from protocol.crypto.rlwe.ciphertext import SEED_BYTES, RgswCiphertext, expand_a
from protocol.crypto.rlwe.params import RING_PRESETS, RingParamSet, get_ring_preset
from protocol.crypto.rlwe.rns import RnsContext
from protocol.crypto.rng import CryptoRng

NAME = "rlwe-4096@N64"


def attack(ps: RingParamSet, blob: bytes, seeded: bool) -> set[int]:
    """Every m the receiver can read off (a − expand(seed, r)) being a constant m·B^i."""
    g = wire.rgsw_from_bytes(ps, blob, seeded)
    if g.seed is None:
        return set()
    found = set()
    q0 = ps.primes[0]
    for row in range(ps.rows):
        for r in range(ps.rows):
            diff = (g.data[row, 1].astype(object) - expand_a(ps, g.seed, r).astype(object)) % q0
            first = diff[0, 0]
            if first != 0 and (diff[0] == first).all():
                i = row % ps.digits
                g_i = pow(ps.base, i, q0)
                m = int(first) * pow(g_i, -1, q0) % q0
                found.add(m - q0 if m > q0 // 2 else m)
    return found


def test_seeded_rgsw_rows_carry_no_m_and_the_attack_finds_nothing() -> None:
    ps = get_ring_preset(NAME)
    rng = CryptoRng.from_seed(1)
    sk = keys.keygen(ps, rng)
    for m in (5, -77, 1234):
        g = keys.enc2(sk, m, rng)
        blob = wire.rgsw_to_bytes(g, seeded=True)
        assert len(blob) == wire.rgsw_bytes(ps, seeded=True)
        assert attack(ps, blob, seeded=True) == set()
        back = wire.rgsw_from_bytes(ps, blob, seeded=True)
        assert np.array_equal(back.data, g.data)  # the seeded a parts are exactly expand(seed)
        d = ps.digits
        for r in range(d, ps.rows):  # the rows carrying m·B^i are not any seed's expansion
            assert all(
                not np.array_equal(g.data[r, 1], expand_a(ps, g.seed, i)) for i in range(ps.rows)
            )


def test_the_attack_catches_a_leaky_rgsw() -> None:
    """The mistake the test guards against: all rows' a from the seed, then m·B^i added."""
    ps = get_ring_preset(NAME)
    rng = CryptoRng.from_seed(2)
    sk = keys.keygen(ps, rng)
    z = keys.rgsw_zero(sk, rng)
    leaky = z.data.copy()
    ctx = RnsContext.of(ps)
    for r in range(ps.rows):  # rebuild every row with a = expand(seed, r)
        a_hat = expand_a(ps, z.seed, r)
        b_hat = ctx.sub(
            leaky[r, 0], ctx.sub(ctx.mulmod(a_hat, sk.s_hat), ctx.mulmod(leaky[r, 1], sk.s_hat))
        )
        leaky[r] = np.stack([b_hat, a_hat])
    m = -4242
    g = RgswCiphertext(ps, keys.add_gadget(ps, leaky, m), z.seed)
    c = keys.enc(sk, 3, rng)
    assert keys.dec(sk, ev.external_product(g, c)) == 3 * m  # a valid RGSW ...
    assert attack(ps, wire.rgsw_to_bytes(g, seeded=True), seeded=True) == {m}  # ... that leaks


def test_seeds_do_not_depend_on_m() -> None:
    ps = get_ring_preset(NAME)
    sk = keys.keygen(ps, CryptoRng.from_seed(3))
    blobs = {}
    for m in (0, 1, -999):
        g = keys.enc2(sk, m, CryptoRng.from_seed(4))  # the same randomness, another m
        blob = wire.rgsw_to_bytes(g, seeded=True)
        d, poly = ps.digits, wire.poly_bytes(ps)
        blobs[m] = blob[d * poly : d * poly + SEED_BYTES]
    assert blobs[0] == blobs[1] == blobs[-999]


@pytest.mark.parametrize("seeded", [True, False])
def test_rlwe_wire_roundtrip(seeded: bool) -> None:
    ps = get_ring_preset(NAME)
    rng = CryptoRng.from_seed(5)
    sk = keys.keygen(ps, rng)
    c = keys.enc(sk, [9, -8, 7], rng, seeded=seeded)
    blob = wire.rlwe_to_bytes(c)
    assert len(blob) == wire.rlwe_bytes(ps, seeded=seeded)
    back = wire.rlwe_from_bytes(ps, blob, seeded)
    assert np.array_equal(back.data, c.data)
    assert keys.dec_coeffs(sk, back, 3) == [9, -8, 7]
    g = keys.enc2(sk, 6, rng)
    full = wire.rgsw_from_bytes(ps, wire.rgsw_to_bytes(g, seeded=False), False)
    assert keys.dec(sk, ev.external_product(full, back)) == 54


def test_wire_refuses_bad_input() -> None:
    ps = get_ring_preset(NAME)
    with pytest.raises(CiphertextShapeError):
        wire.rlwe_from_bytes(ps, b"\0" * 10, False)
    bad = np.full((2, ps.k, ps.n), 2**63, dtype="<u8").tobytes()
    with pytest.raises(ModulusRangeError):
        wire.rlwe_from_bytes(ps, bad, False)
    rng = CryptoRng.from_seed(6)
    sk = keys.keygen(ps, rng)
    with pytest.raises(ValueError, match="no seed"):
        wire.rlwe_to_bytes(keys.enc(sk, 1, rng, seeded=False), seeded=True)


def test_sizes_of_the_presets() -> None:
    for ps in RING_PRESETS.values():
        s = wire.sizes(ps)
        poly = 8 * ps.k * ps.n
        assert s["rlwe"] == 2 * poly and s["rlwe_seeded"] == poly + 32
        assert s["rgsw"] == 4 * ps.digits * poly and s["rgsw_seeded"] == 3 * ps.digits * poly + 32
        assert s["rgsw_packed"] < s["rgsw"] and s["rlwe_seeded_packed"] < s["rlwe_seeded"]
    std = wire.sizes(get_ring_preset("rlwe-4096"))
    assert std["rgsw"] == 1 << 20 and std["rlwe_seeded"] == 65568

"""The packed law on the ring family (docs/crypto.md §7.9): exact slots, noise within its bound."""

from __future__ import annotations

import numpy as np
import pytest

from protocol.crypto.rlwe import keys
from protocol.crypto.rlwe import noise as rn
from protocol.crypto.rlwe.params import get_ring_preset
from protocol.crypto.rlwe.secret import RingSecretContext
from protocol.crypto.rng import CryptoRng

Z_MAX, ZI_MAX, GAIN_MAX, E_MAX = 10**4 - 1, 10**3 - 1, 10, 10**4 - 1


def _packed_chain(ctx, sk, rng, z, zi, e, mu, y, c1, c2, g):
    """A ⊠ (z̄_x + z̄_y·X) ⊠ z̃̄ ⊠ c̄1 / c̄2 and Ḡ ⊠ A, one edge, slots as the agent lays them."""
    a = ctx.enc_poly(sk, [[e, 0, mu, 0, y]], rng)
    a = ctx.ciphertext(a.data[0])
    zz, zzi = ctx.enc2_poly(sk, [list(z), [zi]], rng)
    k1, k2, kg = (ctx.enc2(sk, v, rng) for v in (c1, c2, g))
    t, upd = ctx.mult_many([(zz, a), (kg, a)])
    (p,) = ctx.mult_many([(zzi, t)])
    grad, comp = ctx.mult_many([(k1, p), (k2, p)])
    both = ctx.ciphertext(np.stack([grad.data, comp.data, upd.data]))
    return ctx.dec_slots_with_noise(sk, both, [(0, [0, 1]), (1, [2, 3]), (2, [4])])


def _expected(z, zi, e, mu, y, c1, c2, g):
    return [c1 * z[0] * zi * e, c1 * z[1] * zi * e, c2 * z[0] * zi * mu, c2 * z[1] * zi * mu, g * y]


def test_packed_chain_margin_is_documented() -> None:
    """§7.9's table: the margin of one edge, of a triangle agent (2 edges) and of 9 edges."""
    want = {"rlwe-4096": (5.72, 4.72, 2.56), "rlwe-8192": (6.10, 5.10, 2.93)}
    for name, margins in want.items():
        ps = get_ring_preset(name)
        for edges, m_want in zip((1, 2, 9), margins, strict=True):
            bound = rn.packed_law_chain(ps, edges=edges)
            assert rn.margin_bits(ps, bound) == pytest.approx(m_want, abs=0.01)
            assert rn.margin_bits(ps, bound) >= rn.MIN_MARGIN_BITS and rn.fits(ps, bound)
    assert rn.packed_bounds(rn.LAW_CHAIN) == rn.PACKED_LAW_CHAIN


def test_enc2_poly_of_a_constant_is_enc2_bit_for_bit() -> None:
    ps = get_ring_preset("rlwe-4096@N32")
    sk = keys.keygen(ps, CryptoRng.from_seed(3))
    a = keys.enc2(sk, -1234, CryptoRng.from_seed(4))
    b = keys.enc2_poly(sk, [-1234], CryptoRng.from_seed(4))
    assert np.array_equal(a.data, b.data) and a.seed == b.seed


def test_enc2_poly_is_z_plus_m_times_g() -> None:
    """RGSW(M) − RGSW(0) from the same Z is M·B^i on rows i (b) and d + i (a), NTT domain."""
    from protocol.crypto.rlwe.rns import RnsContext

    ps = get_ring_preset("rlwe-4096@N32")
    sk = keys.keygen(ps, CryptoRng.from_seed(3))
    coeffs = [0, 0, 0, 9999, -9999]
    z = keys.enc2(sk, 0, CryptoRng.from_seed(6)).data
    m = keys.enc2_poly(sk, coeffs, CryptoRng.from_seed(6)).data
    ctx = RnsContext.of(ps)
    d = ps.digits
    for i in range(d):
        poly = [
            [(v << (ps.base_bits * i)) % q for v in coeffs + [0] * (ps.n - 5)] for q in ps.primes
        ]
        want = ctx.ntt(np.array(poly, dtype=np.uint64))
        assert np.array_equal(ctx.sub(m[i, 0], z[i, 0]), want)
        assert np.array_equal(ctx.sub(m[d + i, 1], z[d + i, 1]), want)
        assert np.array_equal(m[i, 1], z[i, 1]) and np.array_equal(m[d + i, 0], z[d + i, 0])


def test_packed_chain_noise_within_bound_over_many_draws() -> None:
    """Extreme and random multipliers at n = 64: every slot exact, |noise| <= the bound."""
    ctx = RingSecretContext.for_preset("rlwe-4096@N64")
    rng = CryptoRng.from_seed(11)
    sk = ctx.keygen(rng)
    bound = rn.packed_law_chain(ctx.params).worst
    draw = np.random.default_rng(5)
    worst_seen = 0
    for i in range(60):
        if i < 4:  # the extremes of every multiplier, both signs
            s = 1 if i % 2 else -1
            z, zi, e, mu = (s * Z_MAX, -s * Z_MAX), ZI_MAX, s * E_MAX, -s * E_MAX
        else:
            z = tuple(int(v) for v in draw.integers(-Z_MAX, Z_MAX + 1, 2))
            zi = int(draw.integers(1, ZI_MAX + 1))
            e, mu = (int(v) for v in draw.integers(-E_MAX, E_MAX + 1, 2))
        c1, c2, g = (int(v) for v in draw.integers(-GAIN_MAX, GAIN_MAX + 1, 3))
        y = int(draw.integers(-(10**6), 10**6))
        ms, es = _packed_chain(ctx, sk, rng, z, zi, e, mu, y, c1, c2, g)
        assert ms.tolist() == _expected(z, zi, e, mu, y, c1, c2, g)
        worst_seen = max(worst_seen, *(abs(int(v)) for v in es[:4]))
    assert 0 < worst_seen <= bound


def test_packed_chain_at_full_size() -> None:
    """rlwe-4096 itself, extreme multipliers: exact, noise within the 2^64.6 bound."""
    ctx = RingSecretContext.for_preset("rlwe-4096")
    rng = CryptoRng.from_seed(12)
    sk = ctx.keygen(rng)
    bound = rn.packed_law_chain(ctx.params).worst
    for s in (1, -1):
        z, zi, e, mu = (s * Z_MAX, s * Z_MAX), ZI_MAX, E_MAX, -E_MAX
        args = (z, zi, e, mu, 999_999, 10, -10, 100)
        ms, es = _packed_chain(ctx, sk, rng, *args)
        assert ms.tolist() == _expected(*args)
        assert max(abs(int(v)) for v in es) <= bound < ctx.params.delta // 2


def test_agent_step_noise_within_the_packed_bound_over_many_steps() -> None:
    """The agent's own packed steps (2 edges summed): exact, every noise within §7.9's bound."""
    from agent_client.encrypted import EncryptedAgent
    from heform.bench.step import _measurements
    from protocol.control.encoding import Encoding
    from protocol.control.scenario import paper_scenario
    from protocol.evaluate import evaluate_step

    ps = get_ring_preset("rlwe-4096@N64")
    law = paper_scenario().agent_law(0)
    agent = EncryptedAgent(law, ps, rng=CryptoRng.from_seed(9))
    bound = rn.packed_law_chain(ps, edges=len(law.edges)).worst
    assert Encoding().chain_noise_worst(ps, len(law.edges)) == bound
    worst = 0
    for m in _measurements(40):
        inputs, private = agent.prepare(m)
        out = evaluate_step(agent.ctx, agent.eval_keys, inputs)
        _ints, noises = agent.decrypt_step(out, private)
        agent.finish(out, private)
        at = 0
        for pe in private.edges:
            worst = max(worst, *(abs(int(v)) for v in noises[at : at + 2]))
            at += 2
            if pe.expect_comp is not None:
                worst = max(worst, *(abs(int(v)) for v in noises[at : at + 2]))
                at += 3
    assert agent.decrypt_errors == 0 and agent.rejected_results == 0
    assert 0 < worst <= bound

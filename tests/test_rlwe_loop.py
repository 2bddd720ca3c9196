"""The encrypted law on the Ring-LWE/RGSW family (issue 20, slice 1): the in-process loop.

The ring family runs behind the LWE Context's interface (protocol/crypto/rlwe/batch.py and
secret.py, docs/crypto.md §7.8). Decryptions are exact on both families, so the loop's integers,
and with them the whole trajectory, are the same as on the paper's preset.
"""

from __future__ import annotations

import numpy as np
import pytest

from heform.inprocess import EncryptedController
from protocol.control.encoding import Encoding, noise_scale, plaintext_modulus
from protocol.control.quantizers import PlaintextOverflowError
from protocol.control.scenario import paper_scenario
from protocol.crypto.errors import CiphertextShapeError, ParameterMismatchError
from protocol.crypto.lwe import Context
from protocol.crypto.rlwe import evaluator, keys
from protocol.crypto.rlwe.batch import RingCiphertext, RingEnc2Ciphertext
from protocol.crypto.rlwe.params import get_ring_preset
from protocol.crypto.rlwe.secret import RingSecretContext
from protocol.crypto.rng import CryptoRng
from sim.runner import run

SMALL = "rlwe-4096@N64"


@pytest.fixture(scope="module")
def ring() -> tuple[RingSecretContext, keys.RingSecretKey, CryptoRng]:
    ctx, rng = RingSecretContext.for_preset(SMALL), CryptoRng.from_seed(7)
    return ctx, ctx.keygen(rng), rng


def test_message_shapes_and_round_trip(ring) -> None:
    ctx, sk, rng = ring
    c = ctx.enc(sk, [[1, -2], [3, 4]], rng)
    g = ctx.enc2(sk, [5, -6], rng)
    assert isinstance(c, RingCiphertext) and c.shape == (2, 2)
    assert isinstance(g, RingEnc2Ciphertext) and g.shape == (2,)
    assert ctx.enc(sk, 9, rng).shape == ()
    assert ctx.dec(sk, c).tolist() == [[1, -2], [3, 4]]
    m, e = ctx.dec_with_noise(sk, ctx.add(c, c))
    assert m.tolist() == [[2, -4], [6, 8]]
    assert all(abs(int(v)) <= 2 * ctx.params.error_max for v in e.reshape(-1))
    assert ctx.dec(sk, ctx.sub(c, c)).tolist() == [[0, 0], [0, 0]]


def test_mult_many_is_the_external_product_bit_for_bit(ring) -> None:
    ctx, sk, rng = ring
    x = ctx.enc(sk, [7, -3], rng)
    y = ctx.enc(sk, 11, rng)
    g1, g2 = ctx.enc2(sk, -999, rng), ctx.enc2(sk, 10, rng)
    a, b, c = ctx.mult_many([(g1, x), (g2, x), (g2, y)])
    assert ctx.dec(sk, a).tolist() == [-6993, 2997]
    assert ctx.dec(sk, b).tolist() == [70, -30]
    assert int(ctx.dec(sk, c)) == 110
    ps = ctx.params
    cases = ((g1, x.data[0], a.data[0]), (g1, x.data[1], a.data[1]), (g2, y.data, c.data))
    for gg, cc, got in cases:
        want = evaluator.external_product(
            keys.RgswCiphertext(ps, gg.data), keys.RlweCiphertext(ps, np.ascontiguousarray(cc))
        ).data
        assert np.array_equal(got, want)
    both = ctx.mult(ctx.enc2_ciphertext(np.stack([g1.data, g2.data])), x)
    assert np.array_equal(both.data[0], a.data[0]) and np.array_equal(both.data[1], b.data[1])


def test_operand_checks(ring) -> None:
    ctx, sk, rng = ring
    c = ctx.enc(sk, [1, 2], rng)
    with pytest.raises(CiphertextShapeError):
        ctx.mult_many([(ctx.enc2(sk, [1, 2], rng), c)])  # a shared multiplier encrypts one integer
    with pytest.raises(CiphertextShapeError):
        ctx.add(c, ctx.enc(sk, 1, rng))
    other = RingSecretContext.for_preset("rlwe-4096@N32")
    with pytest.raises(ParameterMismatchError):
        ctx.add(c, other.enc(other.keygen(rng), [1, 2], rng))
    lwe = Context.for_preset("paper")
    with pytest.raises(ParameterMismatchError):
        ctx.add(c, lwe.ciphertext(np.zeros((2, 11), dtype=np.uint64)))


def test_encoding_fits_t_and_delta() -> None:
    """The default encoding's products stay below t/2 = 2^41 and its chain below Δ/2."""
    ps = get_ring_preset("rlwe-4096")
    gains = paper_scenario().agent_law(0).gains
    assert plaintext_modulus(ps) == 1 << 42 and noise_scale(ps) == ps.delta
    enc = Encoding()
    enc.check(ps, gains)
    assert enc.compensation_product_bound < ps.t // 2
    assert 2 * enc.chain_noise_worst(ps) < ps.delta
    with pytest.raises(PlaintextOverflowError):
        Encoding(sp_z=5).check(ps, gains)  # c̄2·z̄·z̃̄·μ̄ up to 10^13 > 2^41


def _summary(preset: str, steps: int) -> tuple[dict, dict]:
    scenario = paper_scenario(steps=steps)
    ctrl = EncryptedController(scenario, preset=preset, key_seed=3)
    try:
        res = run(scenario, ctrl, "kinematic", 0)
    finally:
        ctrl.close()
    return res.summary, ctrl.metrics()


def test_small_ring_loop_matches_the_paper_preset_exactly() -> None:
    """rlwe-4096@N64 and paper decrypt the same integers: the same μ̂ and distances."""
    ring_s, ring_m = _summary(SMALL, 40)
    paper_s, _ = _summary("paper", 40)
    assert ring_m["decrypt_errors"] == 0 and ring_m["rejected_results"] == 0
    assert ring_s["mu_hat_final"] == paper_s["mu_hat_final"]
    assert ring_s["final_distances"] == paper_s["final_distances"]
    assert ring_m["preset"] == SMALL


def test_small_ring_loop_converges() -> None:
    s, m = _summary(SMALL, 300)
    assert m["decrypt_errors"] == 0 and m["rejected_results"] == 0
    assert s["distance_error_final_max"] < 1e-4
    assert s["mu_hat_max_abs_diff_vs_plain"] < 1e-3
    assert m["noise_bits_used_max"] < m["noise_bits_budget"] - 2


@pytest.mark.slow
def test_rlwe_4096_simulate_converges_like_the_plaintext_run() -> None:
    """`heform simulate --preset rlwe-4096`: the paper's triangle, 300 steps (≈ 60 s)."""
    s, m = _summary("rlwe-4096", 300)
    assert m["decrypt_errors"] == 0 and m["rejected_results"] == 0
    assert m["security_bits"] > 90
    assert s["distance_error_final_max"] < 1e-4
    assert s["mu_hat_max_abs_diff_vs_plain"] < 1e-3
    for label, mu in s["mismatch"].items():
        assert abs(s["mu_hat_final"][label] - mu) < 1e-3


def test_decryption_leaves_the_ciphertext_alone(ring) -> None:
    ctx, sk, rng = ring
    c = ctx.enc(sk, 5, rng)
    before = c.data.copy()
    ctx.dec_with_noise(sk, c)
    assert np.array_equal(c.data, before)

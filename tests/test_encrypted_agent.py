"""Tests of agent_client.encrypted: the agent's half of the encrypted law, end to end in process."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from agent_client.encrypted import (
    NOISE_WARN_FRACTION,
    EncryptedAgent,
    NoiseWatch,
)
from heform.inprocess import EncryptedController
from protocol.control.encoding import Encoding
from protocol.control.law import ControlGains
from protocol.control.quantizers import PlaintextOverflowError, quantize_log
from protocol.control.scenario import build_scenario, paper_scenario
from protocol.crypto.params import ParamSet, get_preset
from protocol.crypto.rng import CryptoRng
from protocol.crypto.secret import SecretContext
from sim.runner import run


@pytest.fixture(scope="module")
def paper_run():
    """The paper's scenario, encrypted (`paper` preset, evolve), kinematic world."""
    sc = paper_scenario()
    ctrl = EncryptedController(sc, "paper", "evolve", key_seed=11)
    return run(sc, ctrl, "kinematic", 0), ctrl


def test_paper_scenario_tracks_plaintext(paper_run) -> None:
    res, _ = paper_run
    s = res.summary
    assert s["steps"] == 300
    assert s["mu_hat_max_abs_diff_vs_plain"] <= 2e-3
    assert s["mu_hat_final"]["1-2"] == pytest.approx(0.1, abs=1e-3)
    assert s["mu_hat_final"]["3-1"] == pytest.approx(0.1, abs=1e-3)
    assert s["mu_hat_final"]["2-3"] == pytest.approx(0.0, abs=1e-3)
    assert s["distance_error_final_max"] < 1e-3
    assert s["decrypt_errors"] == 0
    assert 0 < s["noise_bits_used_max"] < math.log2(get_preset("paper").L / 2)


def test_paper_scenario_final_sides(paper_run) -> None:
    res, _ = paper_run
    d = res.summary["final_distances"]
    assert (d["1-2"], d["2-3"], d["3-1"]) == pytest.approx((0.8, 0.8, 0.9), abs=1e-3)


def test_evolve_reports_noise_growth(paper_run) -> None:
    _, ctrl = paper_run
    m = ctrl.metrics()
    assert m["noise_growth_per_step"] > 0
    assert m["predicted_first_wrong_decryption_step"] > 10_000  # far beyond the 300 steps run
    assert m["noise_warning_step"] is None


def _drift_speeds(graph: str, mu: float, steps: int) -> dict[bool, float]:
    speeds = {}
    for estimator in (True, False):
        sc = build_scenario(graph, [f"1-2={mu}"], steps=steps, estimator=estimator)
        ctrl = EncryptedController(sc, "paper", "refresh", key_seed=3)
        speeds[estimator] = run(sc, ctrl, "kinematic", 0, compare_with_plain=False).summary[
            "centroid_speed_final"
        ]
    return speeds


def test_estimator_stops_the_drift_encrypted() -> None:
    speeds = _drift_speeds("triangle", 0.05, 250)
    assert speeds[False] > 1e-3  # a mismatch without estimator makes the formation travel
    assert speeds[True] < 1e-4


@pytest.mark.slow
@pytest.mark.parametrize(
    ("graph", "mu", "steps"),
    [
        ("triangle", -0.08, 300),
        ("square-diagonal", 0.05, 600),
        ("square-diagonal", -0.08, 600),
    ],
)
def test_estimator_stops_the_drift_encrypted_more(graph: str, mu: float, steps: int) -> None:
    speeds = _drift_speeds(graph, mu, steps)
    assert speeds[False] > 1e-3
    assert speeds[True] < 1e-4


@pytest.mark.slow
def test_paper_scenario_pymunk_world() -> None:
    sc = paper_scenario()
    res = run(sc, EncryptedController(sc, "paper", "evolve", key_seed=2), "pymunk", 0)
    s = res.summary
    assert s["mu_hat_max_abs_diff_vs_plain"] <= 2e-3
    assert s["mu_hat_final"]["1-2"] == pytest.approx(0.1, abs=2e-3)
    assert s["decrypt_errors"] == 0


def test_refresh_and_evolve_agree() -> None:
    sc = paper_scenario(steps=60)
    a = run(
        sc,
        EncryptedController(sc, "paper", "evolve", key_seed=4),
        "kinematic",
        0,
        compare_with_plain=False,
    )
    b = run(
        sc,
        EncryptedController(sc, "paper", "refresh", key_seed=4),
        "kinematic",
        0,
        compare_with_plain=False,
    )
    # Same integers are encrypted either way; only the ciphertext noise differs.
    assert np.array_equal(a.mu_hat, b.mu_hat)


def test_fast_preset_runs_the_same_law() -> None:
    sc = paper_scenario(steps=80)
    res = run(sc, EncryptedController(sc, "fast@N64", "evolve", key_seed=5), "kinematic", 0)
    assert res.summary["mu_hat_max_abs_diff_vs_plain"] <= 2e-3
    assert res.summary["decrypt_errors"] == 0


def test_agent_refuses_overflowing_preset() -> None:
    sc = paper_scenario()
    with pytest.raises(PlaintextOverflowError):
        EncryptedAgent(sc.agent_law(0), get_preset("u64"))


def test_agent_never_prints_its_key() -> None:
    sc = paper_scenario()
    agent = EncryptedAgent(sc.agent_law(0), get_preset("paper"), rng=CryptoRng.from_seed(1))
    assert "redacted" in repr(agent._sk)
    assert "sk" not in repr(agent)


def test_security_note_is_logged(caplog: pytest.LogCaptureFixture) -> None:
    sc = paper_scenario(steps=1)
    with caplog.at_level(logging.WARNING, logger="heform.agent"):
        EncryptedController(sc, "paper", key_seed=1)
    assert "DEMONSTRATION PARAMETERS" in caplog.text


# -- the estimator loop alone ---------------------------------------------------------------
def _estimator_loop(ps: ParamSet, mode: str, steps: int, seed: int):
    """ξ̄̄ ← Enc2(1) ×_C ξ̄̄ + Enc2(Ḡ) ×_C Enc(ȳ); yields (t, Dec ξ, exact ξ, |noise|)."""
    ctx = SecretContext(ps)
    rng = CryptoRng.from_seed(seed)
    sk = ctx.keygen(rng)
    one, gain = ctx.enc2(sk, 1, rng), ctx.enc2(sk, 10, rng)
    gen = np.random.default_rng(seed)
    xi_int = 0
    xi = ctx.enc(sk, 0, rng)
    for t in range(1, steps + 1):
        # A bounded input keeps ξ̄̄ inside Z_p: ȳ pulls the state back towards zero.
        y = int(np.clip(-xi_int // 10 + gen.integers(-50, 51), -(10**4), 10**4))
        xi = ctx.add(ctx.mult(one, xi), ctx.mult(gain, ctx.enc(sk, y, rng)))
        xi_int += 10 * y
        got, noise = ctx.dec_with_noise(sk, xi)
        yield t, int(got), xi_int, int(abs(noise))
        if mode == "refresh":
            xi = ctx.enc(sk, int(got), rng)


@pytest.mark.slow
def test_refresh_runs_100k_steps_with_bounded_noise() -> None:
    ps = get_preset("paper")
    noises, errors = [], 0
    for _t, got, exact, noise in _estimator_loop(ps, "refresh", 100_000, seed=9):
        errors += got != exact
        noises.append(noise)
    n = np.asarray(noises, dtype=float)
    assert errors == 0
    first, last = n[:10_000].max(), n[-10_000:].max()
    assert last < 1.5 * first  # noise does not grow with the horizon
    assert n.max() < ps.L / 2 / 1e3


def test_refresh_noise_does_not_grow_short() -> None:
    ps = get_preset("paper")
    noise = np.array([x[3] for x in _estimator_loop(ps, "refresh", 2000, seed=3)], dtype=float)
    assert noise[-500:].max() < 1.5 * noise[:500].max()


def test_evolve_noise_grows_and_warns_before_failure(caplog: pytest.LogCaptureFixture) -> None:
    # A deliberately small L so the evolve state runs out of budget within the test.
    ps = ParamSet(name="small-L", n=10, p=10**7, L=10**6, base=10, error_bound=100)
    watch = NoiseWatch(budget=ps.L // 2)
    failure = None
    with caplog.at_level(logging.WARNING, logger="heform.agent"):
        for t, got, exact, noise in _estimator_loop(ps, "evolve", 50_000, seed=1):
            if got != exact:
                failure = t
                break
            watch.record(t, noise)
    assert failure is not None, "the small budget should be exhausted within 50 000 steps"
    assert watch.warned_at is not None and watch.warned_at < failure
    assert "predicted first wrong decryption" in caplog.text
    predicted = watch.predicted_failure_step()
    assert predicted is not None and predicted <= failure  # worst-rate extrapolation is early
    assert NOISE_WARN_FRACTION < 1


def test_gains_that_overflow_are_refused_before_the_run() -> None:
    sc = paper_scenario().with_changes(gains=ControlGains(kappa=1.0, ts=0.1))
    with pytest.raises(PlaintextOverflowError):
        EncryptedController(sc, "paper", encoding=Encoding(s2=1e-10), key_seed=1)


def test_noise_watch_rate_is_the_worst_ratio_of_its_record() -> None:
    watch = NoiseWatch(budget=10**6)
    for step, noise in [(0, 50), (1, 30), (2, 100), (5, 200), (10, 90)]:
        watch.record(step, noise)
    assert watch.growth_per_step() == pytest.approx(50.0, rel=1e-12)  # 100 / 2
    assert watch.predicted_failure_step() == 10**6 // 50
    assert NoiseWatch(budget=10).growth_per_step() == 0.0


def test_one_quantizer_call_per_kind_gives_the_per_edge_integers() -> None:
    # prepare quantizes every edge at once; the integers it expects back must be those that
    # quantizing each edge on its own gives (the quantizers are element-wise).
    sc = build_scenario("rigid:10")
    from sim.runner import make_world

    m = make_world(sc, "pymunk", 0).measure()[3]
    law = sc.agent_law(3)
    agent = EncryptedAgent(law, get_preset("paper@N4"), rng=CryptoRng.from_seed(5))
    _, private = agent.prepare(m)
    enc, errors = agent.encoding, law.distance_errors(m)
    assert len(private.edges) == len(law.edges) == 6
    for pe, e in zip(private.edges, law.edges, strict=True):
        z = law.z(m, e)
        z_bar, s_z = quantize_log(z, enc.sp_z)
        zi_bar, s_zi = quantize_log(np.array([1.0 / math.hypot(*z)]), enc.sp_zinv)
        e_bar, s_e = quantize_log(np.array([errors[e.edge]]), enc.sp_e)
        c1 = agent._c1_bar
        assert pe.expect_grad == [c1 * int(zc) * int(zi_bar[0]) * int(e_bar[0]) for zc in z_bar]
        want = agent._s_c1[0] * s_z * s_zi[0] * s_e[0]
        np.testing.assert_array_equal(pe.scale_grad, want)
    agent.close()

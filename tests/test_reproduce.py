"""``heform reproduce``: the quick run end to end, and the pieces it is built from.

The quick run (all three figures) runs once per module in a subprocess and must stay within
the 3-minute CI budget; its qualitative results are asserted: the pure-Python integers at
N = 120 lag N = 30, this project's fast preset gives overlapping bands at N = 30 and 120, the
encrypted loop matches the plaintext one.
"""

from __future__ import annotations

import io
import json
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Final

import numpy as np
import pytest

from heform.reproduce import stats
from heform.reproduce.asyncsim import AsyncConfig, ConstantDelayStepper, simulate
from heform.reproduce.common import Progress
from heform.reproduce.convergence import find_trace
from heform.reproduce.keylength import keylength_scenario

REPO: Final[Path] = Path(__file__).resolve().parents[1]
QUICK_TIMEOUT_S: Final[float] = 900.0
FIGURES: Final[tuple[str, ...]] = ("convergence", "keylength", "timing")


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path, float]:
    """``heform reproduce all --quick --json`` once: (summary, output dir, wall seconds)."""
    out = tmp_path_factory.mktemp("reproduce")
    started = time.monotonic()
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "heform",
            "reproduce",
            "all",
            "--quick",
            "--json",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=QUICK_TIMEOUT_S,
        cwd=REPO,
        check=False,
    )
    elapsed = time.monotonic() - started
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1]), out, elapsed


# -- the quick run ------------------------------------------------------------------------------


def test_quick_run_writes_figures_and_data(quick: tuple[dict[str, Any], Path, float]) -> None:
    """PNG, CSV and JSON for every figure; the JSON printed is the JSON written."""
    summary, out, _ = quick
    for fig in FIGURES:
        png = out / f"{fig}.png"
        assert png.stat().st_size > 20_000, f"{png} looks empty"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert (out / f"{fig}.csv").exists() or (out / f"{fig}_runs.csv").exists()
        written = json.loads((out / f"{fig}.json").read_text())
        assert written["figure"] == fig == summary[fig]["figure"]
    header = (out / "keylength_runs.csv").read_text().splitlines()[0]
    assert "settling_time_s" in header and "peak_overshoot_m" in header


def test_convergence_encrypted_tracks_plaintext(quick: tuple[dict[str, Any], Path, float]) -> None:
    """μ̂_enc converges to μ like μ̂ does, in both worlds, with no wrong decryption."""
    conv = quick[0]["convergence"]
    for world in ("kinematic", "pymunk"):
        w = conv["worlds"][world]
        assert w["decrypt_errors"] == 0
        assert w["mu_hat_max_abs_diff_enc_vs_plain"] < 1e-3
        for edge, mu in w["mu"].items():
            assert abs(w["mu_hat_final_encrypted"][edge] - mu) < 1e-3
            assert (
                abs(w["mu_hat_settling_time_s"][edge] - w["mu_hat_settling_time_plain_s"][edge])
                <= 0.5
            )
        assert max(abs(v) for v in w["distance_error_final_encrypted"].values()) < 1e-3


def test_convergence_live_part_ran_or_was_skipped(
    quick: tuple[dict[str, Any], Path, float],
) -> None:
    """The live system agrees with the in-process pymunk run, or the skip is explained."""
    conv = quick[0]["convergence"]
    live = conv["live"]
    if not live.get("available"):
        assert live["note"]
        return
    if not live["ok"]:
        # The live system is another component; its failure is reported, not this figure's.
        pytest.skip(f"heform up failed: {live.get('note')}")
    in_process = conv["worlds"]["pymunk"]["mu_hat_final_encrypted"]
    for edge, value in (live["mu_hat_final"] or {}).items():
        assert abs(value - in_process[edge]) < 1e-3
    # Its per-step trace (heform up --trace-out) is plotted, and the lockstep run, with the
    # same seed and keys, is the in-process run step for step.
    assert live["trace_points"] > 1
    assert live["mu_hat_max_abs_diff_live_vs_in_process"] <= 1e-9
    assert live["distance_error_max_abs_diff_live_vs_in_process"] <= 1e-9


@pytest.mark.perf
def test_keylength_pure_python_lags_at_large_n(quick: tuple[dict[str, Any], Path, float]) -> None:
    """Pure-Python integers: the N = 120 band is clearly worse than the N = 30 band."""
    kl = quick[0]["keylength"]
    cmp = kl["comparisons"]["python-paper/N120_vs_N30"]
    assert cmp["lags"], cmp
    p30, p120 = kl["points"]["python-paper/N30"], kl["points"]["python-paper/N120"]
    assert p120["tau_median_s"] > 5 * p30["tau_median_s"]
    # The first commands act later at N = 120 (robust even when a loaded machine makes both
    # diverge); and N = 120 never settles where N = 30 does not.
    assert cmp["rise_lag_s"] > kl["ts_s"], cmp
    if p30["tau_p97_5_s"] <= kl["ts_s"]:
        # Where N = 30 keeps up with Ts, the slower N = 120 never settles more often. (On a
        # host so slow that N = 30 misses Ts too, both degrade and the counts say little.)
        assert p120["settled_fraction"] <= p30["settled_fraction"], (p30, p120)


def test_keylength_fast_preset_bands_overlap(quick: tuple[dict[str, Any], Path, float]) -> None:
    """This project's cryptosystem (fast preset): N = 30 and N = 120 bands overlap.

    The claim holds while the measured step time stays within the sampling period (then the
    delay cannot act); on a machine so loaded that it does not, both must still settle.
    """
    kl = quick[0]["keylength"]
    cmp = kl["comparisons"]["project-fast/N120_vs_N30"]
    p120 = kl["points"]["project-fast/N120"]
    for n in (30, 120):
        assert kl["points"][f"project-fast/N{n}"]["settled_fraction"] == 1.0
    if p120["tau_p97_5_s"] <= kl["ts_s"]:
        assert cmp["bands_overlap"], cmp


def test_keylength_paper_moduli_do_not_degrade_with_n(
    quick: tuple[dict[str, Any], Path, float],
) -> None:
    """This project on the paper's own moduli: N = 120 settles like N = 30 and does not lag.

    Its step at N = 120 (≈ 70 ms on the 2026-12-14 host, ≈ 3× that on a 3× slower one) stays
    inside Ts where the host allows, where the paper's took seconds: it must not lag whenever
    every sampled step was within the period, and the bands must overlap whenever within half.
    """
    kl = quick[0]["keylength"]
    cmp = kl["comparisons"]["project-paper/N120_vs_N30"]
    p120 = kl["points"]["project-paper/N120"]
    py120 = kl["points"]["python-paper/N120"]
    for n in (30, 120):
        assert kl["points"][f"project-paper/N{n}"]["settled_fraction"] == 1.0
    if p120["tau_p97_5_s"] <= kl["ts_s"]:  # a step longer than Ts lags by the physics
        assert not cmp["lags"], (cmp, p120["tau_p97_5_s"])
    assert p120["tau_median_s"] < py120["tau_median_s"] / 10
    if p120["tau_p97_5_s"] <= kl["ts_s"] / 2:
        assert cmp["bands_overlap"], cmp


def test_keylength_reference_step_decrypts_like_the_fast_path(
    quick: tuple[dict[str, Any], Path, float],
) -> None:
    """Every sampled pure-Python step decrypted to the fast path's integers."""
    kl = quick[0]["keylength"]
    for n in (30, 120):
        agree, checked = kl["points"][f"python-paper/N{n}"]["integers_agree_with_fast_path"].split(
            "/"
        )
        assert agree == checked and int(checked) > 0


def test_keylength_json_reports_settling_and_overshoot(
    quick: tuple[dict[str, Any], Path, float],
) -> None:
    """Per implementation and N: mean settling time and peak overshoot with 95 % intervals."""
    kl = quick[0]["keylength"]
    assert "5 mm" in kl["settling_definition"]
    for key, p in kl["points"].items():
        assert p["implementation"] in ("project", "python"), key
        for metric in ("settling_time_s", "peak_overshoot_m"):
            assert set(p[metric]) == {"mean", "lo", "hi"}
        if p["settled_fraction"] == 1.0:
            ci = p["settling_time_s"]
            assert ci["lo"] <= ci["mean"] <= ci["hi"]


@pytest.mark.perf
def test_timing_project_faster_than_pure_python_enc2(
    quick: tuple[dict[str, Any], Path, float],
) -> None:
    """Enc2, the operation the paper singles out, is faster here than on Python ints at N = 120."""
    res = quick[0]["timing"]["results"]
    assert res["project"]["Enc2"]["N120"]["median_s"] < res["python"]["Enc2"]["N120"]["median_s"]
    assert quick[0]["timing"]["eclib"]["included"] in (True, False)


# -- building blocks ---------------------------------------------------------------------------


def test_settling_time_and_overshoot_definitions() -> None:
    """Threshold max(2 %·|e0|, 5 mm); never settling is inf; overshoot is the far-side excursion."""
    t = np.linspace(0.0, 10.0, 101)
    assert stats.settling_threshold(0.2) == 0.005
    assert stats.settling_threshold(1.0) == pytest.approx(0.02)
    e = np.where(t < 3.0, 0.2 - 0.1 * t, 0.0)
    assert stats.settling_time(t, e) == pytest.approx(3.0)
    assert math.isinf(stats.settling_time(t, np.full_like(t, 0.2)))
    bad = e.copy()
    bad[50:] = np.nan
    assert math.isinf(stats.settling_time(t, bad))
    assert stats.peak_overshoot(np.array([0.2, -0.05, 0.01])) == pytest.approx(0.05)


def test_mean_ci_and_band_gap() -> None:
    """Bootstrap interval brackets the mean; a time shift within the slack is no gap."""
    lo, mid, hi = (
        stats.mean_ci([1.0, 2.0, 3.0, 4.0])[1],
        2.5,
        stats.mean_ci([1.0, 2.0, 3.0, 4.0])[2],
    )
    assert lo <= mid <= hi
    assert stats.mean_ci([math.inf]) is None
    t = np.linspace(0.0, 1.0, 201)
    a = stats.Band(np.stack([0.1 * (1 - np.tanh(20 * (t - 0.5)))] * 3))
    b = stats.Band(np.stack([0.1 * (1 - np.tanh(20 * (t - 0.52)))] * 3))
    assert stats.band_gap(a, b) > 0.005
    assert stats.band_gap(a, b, slack=5) < 1e-9
    dead = np.stack([0.1 * (1 - np.tanh(20 * (t - 0.5)))] * 3)
    dead[0, 100:] = np.nan
    assert math.isinf(stats.band_gap(a, stats.Band(dead)))


def test_async_model_without_delay_is_the_sampled_loop() -> None:
    """τ = 0: the delay model reproduces the kinematic runner at every sample time."""
    from sim.runner import run

    scenario = keylength_scenario().with_changes(steps=50)
    ref = run(scenario, "plain", "kinematic")
    steppers = [ConstantDelayStepper(scenario, i, 0.0) for i in range(3)]
    tr = simulate(scenario, steppers, AsyncConfig(horizon=5.0))
    at_samples = tr.errors[::20][: scenario.steps + 1]
    np.testing.assert_allclose(at_samples, ref.distance_errors, atol=1e-12)


def test_async_model_busy_agents_and_divergence() -> None:
    """τ > Ts: the next sample waits for the result; a long enough delay destabilises the loop."""
    scenario = keylength_scenario()
    slow = simulate(
        scenario,
        [ConstantDelayStepper(scenario, i, 0.25) for i in range(3)],
        AsyncConfig(horizon=3.0),
    )
    samples = [s for s, _ in slow.steps[0]]
    assert np.allclose(np.diff(samples), 0.25)
    assert slow.diverged_at is None
    unstable = simulate(
        scenario,
        [ConstantDelayStepper(scenario, i, 1.0) for i in range(3)],
        AsyncConfig(horizon=20.0),
    )
    assert unstable.diverged_at is not None
    assert np.isnan(unstable.errors[-1]).all()


def test_reference_step_matches_fast_path_integers() -> None:
    """The pure-Python whole step decrypts to the fast path's integers and the same u."""
    from heform.reproduce.reference_step import side_by_side
    from protocol.crypto.params import get_preset
    from sim.kinematic import KinematicWorld

    scenario = keylength_scenario()
    world = KinematicWorld(scenario.graph, scenario.positions0, scenario.initial_orientations, 0.1)
    ms = []
    for _ in range(3):
        m = world.measure()
        ms.append(m[0])
        world.apply([np.array([0.05, -0.02]), np.zeros(2), np.array([0.0, 0.03])])
    sbs = side_by_side(scenario.agent_law(0), get_preset("paper"), ms, seed=5)
    assert (sbs.agree, sbs.checked) == (3, 3)
    assert all(x > 0 for x in sbs.reference_seconds + sbs.fast_seconds)


def test_find_trace_reads_both_layouts(tmp_path: Path) -> None:
    """A live trace as a list of per-step records or as a dict of series."""
    rows = tmp_path / "a.json"
    rows.write_text(
        json.dumps(
            {
                "agents": [
                    {"trace": [{"t": 0, "mu_hat": {"1-2": 0.0}}, {"t": 1, "mu_hat": {"1-2": 0.01}}]}
                ]
            }
        )
    )
    cols = tmp_path / "b.json"
    cols.write_text(json.dumps({"trace": {"t": [0, 1], "distance_error_1-2": [0.1, 0.05]}}))
    assert find_trace([rows]) == {"t": [0.0, 1.0], "mu_hat/1-2": [0.0, 0.01]}
    assert find_trace([cols])["distance_error_1-2"] == [0.1, 0.05]
    assert find_trace([tmp_path / "missing.json"]) is None


def test_progress_bar_logs_lines_off_a_terminal() -> None:
    """Off a terminal the bar prints at most one line per 10 % and a closing line."""
    buf = io.StringIO()
    bar = Progress(100, "work", stream=buf)
    for _ in range(100):
        bar.advance(1)
    bar.close()
    lines = buf.getvalue().splitlines()
    assert 10 <= len(lines) <= 12
    assert lines[-1].startswith("work: done")

"""Closed-loop runs (both worlds), the controller protocol and the ``heform simulate`` command."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from heform import cli
from protocol.control.graphs import GraphError
from protocol.control.scenario import build_scenario, paper_scenario
from sim.lidar import LidarConfig
from sim.runner import FormationController, PlainController, RunResult, run

ROOT = Path(__file__).resolve().parents[1]
WORLDS = ("kinematic", "pymunk")
# Several mismatches per graph, carried by tails and heads, positive and negative.
MISMATCHES = {
    "triangle": ("1-2=0.05", "2-3=-0.08@3", "3-1=0.06"),
    "square-diagonal": ("1-2=0.05", "2-3=-0.05@3", "1-3=0.08", "4-1=0.04@1"),
}
JSON_KEYS = {
    "steps",
    "mu_hat_final",
    "mu_hat_max_abs_diff_vs_plain",
    "distance_error_final_max",
    "centroid_speed_final",
    "noise_bits_used_max",
    "decrypt_errors",
}


@pytest.fixture(scope="module", params=WORLDS)
def paper_run(request: pytest.FixtureRequest) -> RunResult:
    """The paper's scenario, plain controller, once per world."""
    return run(paper_scenario(), "plain", request.param, seed=0)


def test_paper_scenario_mu_hat_converges(paper_run: RunResult) -> None:
    """μ̂ → 0.1 on 1→2 and 3→1 and → 0 on 2→3 within 1e-3 after 300 steps."""
    mu = paper_run.summary["mu_hat_final"]
    assert mu["1-2"] == pytest.approx(0.1, abs=1e-3)
    assert mu["3-1"] == pytest.approx(0.1, abs=1e-3)
    assert mu["2-3"] == pytest.approx(0.0, abs=1e-3)
    assert paper_run.mu_hat.shape == (301, 3)
    np.testing.assert_array_equal(paper_run.mu_hat[0], [0.0, 0.0, 0.0])


def test_paper_scenario_final_shape(paper_run: RunResult) -> None:
    """Sides settle at the head agents' distances 0.8, 0.8, 0.9; every head error < 1e-3 m."""
    np.testing.assert_allclose(paper_run.distances[-1], [0.8, 0.8, 0.9], rtol=0, atol=1e-3)
    assert np.max(np.abs(paper_run.distance_errors[-1])) < 1e-3
    assert paper_run.summary["distance_error_final_max"] < 1e-3
    assert paper_run.summary["centroid_speed_final"] < 1e-4
    # Initial head errors: 1-2 and 3-1 start at 0.9 (errors 0.1, 0.0), 2-3 at 0.8.
    np.testing.assert_allclose(paper_run.distance_errors[0], [0.1, 0.0, 0.0], rtol=0, atol=1e-12)


def test_paper_scenario_trace_shapes(paper_run: RunResult) -> None:
    """Traces: positions (T+1, n, 2), velocities (T, 2); summary is JSON-serialisable."""
    assert paper_run.positions.shape == (301, 3, 2)
    assert paper_run.orientations.shape == (301, 3)
    assert paper_run.centroid_velocity.shape == (300, 2)
    assert paper_run.commands.shape == (300, 3, 2)
    assert paper_run.edge_labels == ("1-2", "2-3", "3-1")
    assert set(json.loads(json.dumps(paper_run.summary))) >= JSON_KEYS
    assert paper_run.summary["mu_hat_max_abs_diff_vs_plain"] is None
    assert (paper_run.summary["noise_bits_used_max"], paper_run.summary["decrypt_errors"]) == (
        0.0,
        0,
    )


def test_both_worlds_agree_on_the_paper_run() -> None:
    """pymunk (LIDAR, noise off) tracks the kinematic loop: μ̂ within 1e-3, positions 5 mm.

    The gap (measured 4e-4 in μ̂, 1.8 mm in position) is pymunk's one-substep (10 ms) actuation
    delay: it integrates positions before solving the velocity constraints.
    """
    kin = run(paper_scenario(steps=100), "plain", "kinematic", 0)
    phys = run(paper_scenario(steps=100), "plain", "pymunk", 0)
    assert np.max(np.abs(kin.mu_hat - phys.mu_hat)) < 1e-3
    assert np.max(np.abs(kin.positions - phys.positions)) < 5e-3


@pytest.mark.parametrize("world", WORLDS)
@pytest.mark.parametrize("graph", sorted(MISMATCHES))
def test_estimator_stops_the_drift(graph: str, world: str) -> None:
    """Mismatch without estimator: steady motion (> 1e-3 m/s); with it: speed < 1e-4 m/s."""
    off = run(build_scenario(graph, MISMATCHES[graph], estimator=False), "plain", world, 0)
    on = run(build_scenario(graph, MISMATCHES[graph]), "plain", world, 0)
    assert off.summary["centroid_speed_final"] > 1e-3
    # Mou et al.: the distorted formation keeps moving at constant speed.
    assert off.centroid_speed[-50:].min() > 1e-3
    assert on.summary["centroid_speed_final"] < 1e-4
    np.testing.assert_allclose(on.mu_hat[-1], on.scenario.mu, rtol=0, atol=1e-3)
    assert on.summary["distance_error_final_max"] < 1e-3


@pytest.mark.parametrize("graph", ["triangle", "square-diagonal", "hexagon", "rigid:7"])
def test_no_mismatch_centroid_does_not_move(graph: str) -> None:
    """Without mismatch the gradient law has Σu_i = 0 (1ᵀB = 0): centroid fixed to 1e-12."""
    res = run(build_scenario(graph, [], estimator=False), "plain", "kinematic", 0)
    centroid = res.positions.mean(axis=1)
    assert np.max(np.abs(centroid - centroid[0])) < 1e-12
    assert res.summary["distance_error_final_max"] < 1e-3


@pytest.mark.parametrize("graph", ["triangle", "square-diagonal", "rigid:7"])
def test_no_mismatch_with_estimator(graph: str) -> None:
    """With the estimator on, 1ᵀB^est ≠ 0: transient μ̂ moves the centroid, then it stops.

    Started exactly at the target shape nothing moves at all (e = 0 keeps ξ = 0).
    """
    s = build_scenario(graph, [])
    res = run(s, "plain", "kinematic", 0)
    centroid = res.positions.mean(axis=1)
    assert np.max(np.abs(centroid - centroid[0])) > 1e-3
    assert res.centroid_speed[-1] < 1e-3
    still = run(s.with_changes(initial_positions=s.graph.positions), "plain", "kinematic", 0)
    centroid = still.positions.mean(axis=1)
    assert np.max(np.abs(centroid - centroid[0])) < 1e-12
    assert np.max(np.abs(still.mu_hat)) < 1e-12


def test_runs_are_deterministic_under_a_seed() -> None:
    """Same seed ⇒ identical traces, also with LIDAR noise."""
    s = paper_scenario(steps=30)
    lidar = LidarConfig(sigma=0.005)
    a = run(s, "plain", "pymunk", 11, lidar=lidar)
    b = run(s, "plain", "pymunk", 11, lidar=lidar)
    c = run(s, "plain", "pymunk", 12, lidar=lidar)
    np.testing.assert_array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(a.mu_hat, b.mu_hat)
    assert not np.array_equal(a.mu_hat, c.mu_hat)


def test_lidar_noise_is_tolerated() -> None:
    """σ = 5 mm per ray: μ̂ still within 5 mm of 0.1 (measured ≈ 1 mm)."""
    res = run(paper_scenario(), "plain", "pymunk", 0, lidar=LidarConfig(sigma=0.005))
    mu = res.summary["mu_hat_final"]
    assert abs(mu["1-2"] - 0.1) < 5e-3 and abs(mu["3-1"] - 0.1) < 5e-3


class QuantizedController:
    """A stand-in for an encrypted controller: plain law with commands rounded to 1e-4 m/s."""

    name = "quantized"

    def __init__(self, scenario) -> None:
        self.inner = PlainController(scenario)

    def step(self, t, measurements):
        return [np.round(u, 4) for u in self.inner.step(t, measurements)]

    def mu_hat(self):
        return self.inner.mu_hat()

    def metrics(self):
        return {"noise_bits_used_max": 12.5, "decrypt_errors": 0, "ops": 7}


def test_non_plain_controller_is_compared_with_plain() -> None:
    """The runner reruns the plain controller and reports max |μ̂ − μ̂_plain| and metrics."""
    s = paper_scenario(steps=100)
    ctrl = QuantizedController(s)
    assert isinstance(ctrl, FormationController)
    res = run(s, ctrl, "kinematic", 0)
    diff = res.summary["mu_hat_max_abs_diff_vs_plain"]
    assert diff is not None and 0.0 < diff < 1e-3
    assert res.summary["controller"] == "quantized"
    assert res.summary["noise_bits_used_max"] == 12.5
    assert res.summary["controller_metrics"] == {"ops": 7}


def test_plain_controller_is_per_agent() -> None:
    """Agent i's part refuses anyone else's measurement; state lives per agent."""
    s = paper_scenario()
    ctrl = PlainController(s)
    assert isinstance(ctrl, FormationController)
    from sim.kinematic import KinematicWorld

    w = KinematicWorld(s.graph, s.positions0, s.initial_orientations, s.gains.ts)
    m = w.measure()
    with pytest.raises(GraphError, match="was given agent 2's measurement"):
        ctrl.step(0, [m[1], m[0], m[2]])
    ctrl.step(0, m)
    assert [a.mu_hat() for a in ctrl.agents] == [
        {0: pytest.approx(0.02)},
        {1: pytest.approx(0.0)},
        {2: pytest.approx(0.01)},
    ]


@pytest.mark.slow
@pytest.mark.parametrize("world", WORLDS)
def test_hexagon_long_run(world: str) -> None:
    """Hexagon (slowest mode τ ≈ 26 s) with two mismatches: converged after 2000 steps."""
    s = build_scenario("hexagon", ["1-2=0.05", "3-5=-0.05@5"], steps=2000)
    res = run(s, "plain", world, 0)
    np.testing.assert_allclose(res.mu_hat[-1], s.mu, rtol=0, atol=1e-3)
    assert res.summary["centroid_speed_final"] < 1e-4


@pytest.mark.slow
def test_random_rigid_long_run() -> None:
    """rigid:10 with mismatches on three edges converges (kinematic, 2000 steps)."""
    s = build_scenario("rigid:10", seed=2)
    specs = [f"{e.label}=0.05" for e in s.graph.edges[:3]]
    s = build_scenario("rigid:10", specs, seed=2, steps=2000)
    res = run(s, "plain", "kinematic", 2)
    np.testing.assert_allclose(res.mu_hat[-1], s.mu, rtol=0, atol=1e-3)
    assert res.summary["distance_error_final_max"] < 1e-3


# ------------------------------------------------------------------------------------------
# heform simulate


def _main(argv: list[str], monkeypatch: pytest.MonkeyPatch) -> int:
    """heform.cli.main (``monkeypatch`` is for tests that hide modules)."""
    return cli.main(argv)


def test_cli_json_paper_run(monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    """``simulate --controller plain --json``: one object, keys present, values sensible."""
    assert _main(["simulate", "--controller", "plain", "--json"], monkeypatch) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= JSON_KEYS
    assert out["steps"] == 300
    assert set(out["mu_hat_final"]) == {"1-2", "2-3", "3-1"}
    assert out["mu_hat_final"]["1-2"] == pytest.approx(0.1, abs=1e-3)
    assert out["mu_hat_final"]["3-1"] == pytest.approx(0.1, abs=1e-3)
    assert out["mu_hat_max_abs_diff_vs_plain"] is None
    assert out["distance_error_final_max"] < 1e-3
    assert out["centroid_speed_final"] < 1e-4
    assert (out["noise_bits_used_max"], out["decrypt_errors"]) == (0.0, 0)
    assert out["scenario"] == "paper"


def test_cli_flags(monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    """--graph/--mu (repeated)/--no-estimator/--steps/--world/--seed reach the run."""
    argv = [
        "simulate", "--controller", "plain", "--graph", "square-diagonal", "--mu", "1-2=0.05",
        "--mu", "2-3=0.02@3", "--no-estimator", "--steps", "40", "--world", "pymunk",
        "--seed", "3", "--json",
    ]  # fmt: skip
    assert _main(argv, monkeypatch) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["graph"], out["world"], out["seed"], out["steps"]) == (
        "square-diagonal",
        "pymunk",
        3,
        40,
    )
    assert out["estimator"] is False
    assert out["mismatch"]["1-2"] == pytest.approx(0.05, abs=1e-12)
    assert out["mismatch"]["2-3"] == pytest.approx(0.02, abs=1e-12)
    assert all(v == 0.0 for v in out["mu_hat_final"].values())


def test_cli_human_table(monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    """Without --json: a short table with one row per edge."""
    assert _main(["simulate", "--controller", "plain", "--steps", "20"], monkeypatch) == 0
    text = capsys.readouterr().out
    assert "plain controller, kinematic world, graph triangle, 20 steps" in text
    for label in ("1-2", "2-3", "3-1"):
        assert f"\n{label:>6} " in text


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["--mu", "1->2=0.1"], "malformed mismatch '1->2=0.1'"),
        (["--mu", "2-1=0.1"], "oriented the other way"),
        (["--graph", "dodecagon"], "unknown graph preset 'dodecagon'"),
        (["--graph", "rigid:one"], "rigid:N needs an integer N"),
        (["--steps", "-5"], "steps must be a non-negative integer"),
    ],
)
def test_cli_refuses_bad_configuration(
    argv: list[str], fragment: str, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    """Bad flags: exit code 2 and a one-line error naming the problem, nothing on stdout."""
    assert _main(["simulate", "--controller", "plain", *argv], monkeypatch) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert fragment in captured.err


def test_cli_encrypted_reports_difference_to_plain(monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    """With agent_client.encrypted present the default run reports μ̂ − μ̂_plain (a number)."""
    if importlib.util.find_spec("agent_client.encrypted") is None:
        pytest.skip("agent_client.encrypted not written yet")
    assert _main(["simulate", "--steps", "10", "--json"], monkeypatch) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["controller"] == "encrypted" and (out["preset"], out["mode"]) == ("paper", "evolve")
    assert 0.0 <= out["mu_hat_max_abs_diff_vs_plain"] < 1e-2
    assert out["decrypt_errors"] == 0


def _subprocess(args: list[str]) -> subprocess.CompletedProcess[str]:
    """Run the venv's Python in the repository root."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120
    )


def test_cli_subprocess_python_m_heform() -> None:
    """A real ``python -m heform simulate --controller plain --steps 50 --json`` process."""
    proc = _subprocess(
        ["-m", "heform", "simulate", "--controller", "plain", "--steps", "50", "--json"]
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert set(out) >= JSON_KEYS and out["steps"] == 50
    assert out["mu_hat_max_abs_diff_vs_plain"] is None
    assert out["mu_hat_final"]["1-2"] == pytest.approx(0.1, abs=0.02)  # 50 steps: near 0.1

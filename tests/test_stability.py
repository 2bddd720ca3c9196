"""Linearised stability of the discretised closed loop."""

from __future__ import annotations

import doctest
import math

import numpy as np
import pytest

from protocol.control import stability
from protocol.control.graphs import Edge, FormationGraph, get_graph
from protocol.control.law import ControlGains
from protocol.control.scenario import paper_scenario
from protocol.control.stability import (
    UnstableGainsError,
    check_gains,
    check_scenario,
    closed_loop_jacobian,
    numerical_jacobian,
)
from sim.runner import run

GRAPHS = ("triangle", "square-diagonal", "hexagon", "rigid:9")


def test_doctests() -> None:
    """Docstring examples run."""
    assert doctest.testmod(stability).failed == 0


@pytest.mark.parametrize("name", GRAPHS)
@pytest.mark.parametrize("estimator", [True, False])
def test_analytic_jacobian_matches_finite_differences(name: str, estimator: bool) -> None:
    """At and away from the target shape, with mismatch and c1 ≠ c2, to 1e-8."""
    g = get_graph(name)
    gains = ControlGains(c1=1.2, c2=0.6, kappa=1.5, ts=0.1)
    np.testing.assert_allclose(
        closed_loop_jacobian(g, gains, estimator=estimator),
        numerical_jacobian(g, gains, estimator=estimator),
        rtol=0,
        atol=1e-8,
    )
    rng = np.random.default_rng(5)
    kw = {
        "positions": g.positions + rng.normal(0, 0.05, size=g.positions.shape),
        "d_tail": np.asarray(g.desired_distances) - 0.07,
        "xi": rng.uniform(-0.1, 0.1, size=g.n_edges),
        "estimator": estimator,
    }
    np.testing.assert_allclose(
        closed_loop_jacobian(g, gains, **kw), numerical_jacobian(g, gains, **kw), rtol=0, atol=1e-8
    )


@pytest.mark.parametrize("name", GRAPHS)
def test_default_gains_are_stable_with_three_rigid_modes(name: str) -> None:
    """Spectral radius 1 (to 1e-12), exactly 3 unit modes, everything else decays."""
    report = check_gains(get_graph(name), ControlGains())
    assert report.spectral_radius == pytest.approx(1.0, abs=1e-12)
    assert report.unit_modes == 3 and report.marginal_modes == 0
    assert report.slowest_decaying < 1.0


def test_paper_triangle_slowest_mode() -> None:
    """Slowest decaying mode |λ| = 0.96837 per step: time constant ≈ 3.1 s (30 s run = 9.6 τ)."""
    report = check_scenario(paper_scenario())
    assert report.slowest_decaying == pytest.approx(0.968370, abs=1e-6)
    assert -0.1 / math.log(report.slowest_decaying) == pytest.approx(3.11, abs=0.01)


@pytest.mark.parametrize(
    ("gains", "fragment"),
    [
        (ControlGains(c1=100.0, c2=100.0), r"spectral radius 2\d\.\d+ > 1 \(c1=100"),
        (ControlGains(c1=7.0, c2=7.0), r"spectral radius 1\.\d+ > 1"),
        (ControlGains(kappa=20.0), r"Ts\*kappa = 2 >= 2"),
        (ControlGains(kappa=25.0, ts=0.1), r"Ts\*kappa = 2.5 >= 2"),
    ],
)
def test_unstable_gains_refused(gains: ControlGains, fragment: str) -> None:
    """Huge c1 or κ·Ts ≥ 2: UnstableGainsError with the offending numbers."""
    with pytest.raises(UnstableGainsError, match=fragment):
        check_gains(get_graph("triangle"), gains)


def test_without_estimator_kappa_is_irrelevant() -> None:
    """κ·Ts ≥ 2 only matters when the estimator runs."""
    assert check_gains(get_graph("triangle"), ControlGains(kappa=30.0), estimator=False)


def test_runner_refuses_unstable_gains_before_running() -> None:
    """run() checks the gains first and never steps an unstable loop."""
    bad = paper_scenario(gains=ControlGains(c1=100.0, c2=100.0))

    class Exploding:
        def step(self, t, measurements):  # pragma: no cover - must never be called
            raise AssertionError("ran an unstable loop")

        def mu_hat(self):  # pragma: no cover
            return {}

        def metrics(self):  # pragma: no cover
            return {}

    with pytest.raises(UnstableGainsError):
        run(bad, Exploding(), "kinematic", 0)


def test_marginal_modes_when_an_agent_heads_three_edges() -> None:
    """Agent 1 heading 3 edges leaves a continuum of (ξ, shape) equilibria: an extra unit mode."""
    sq = get_graph("square-diagonal")
    edges = (Edge(1, 0), Edge(2, 0), Edge(3, 0), Edge(1, 2), Edge(2, 3))
    g = FormationGraph(4, edges, sq.target_positions)
    assert g.head_counts[0] == 3
    report = check_gains(g, ControlGains())
    assert report.marginal_modes == 1
    assert report.spectral_radius == pytest.approx(1.0, abs=1e-12)

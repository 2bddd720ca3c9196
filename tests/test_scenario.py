"""Scenarios and the mismatch model."""

from __future__ import annotations

import doctest
import math

import numpy as np
import pytest

from protocol.control import scenario as scenario_mod
from protocol.control.graphs import GraphError, get_graph
from protocol.control.law import ControlGains
from protocol.control.scenario import (
    MismatchParseError,
    MismatchSpec,
    Scenario,
    ScenarioError,
    apply_mismatches,
    build_scenario,
    paper_scenario,
)


def test_doctests() -> None:
    """Docstring examples run."""
    assert doctest.testmod(scenario_mod).failed == 0


def test_paper_scenario() -> None:
    """Triangle, d* = 0.8, Ts = 0.1, 300 steps; agent 1 carries μ = 0.1 on 1→2 and 3→1."""
    s = paper_scenario()
    assert s.graph.name == "triangle" and s.steps == 300 and s.estimator
    assert s.gains == ControlGains(c1=1.0, c2=1.0, kappa=1.0, ts=0.1)
    np.testing.assert_allclose(s.d_tail, [0.7, 0.8, 0.8], rtol=0, atol=1e-12)
    np.testing.assert_allclose(s.d_head, [0.8, 0.8, 0.9], rtol=0, atol=1e-12)
    np.testing.assert_allclose(s.mu, [0.1, 0.0, 0.1], rtol=0, atol=1e-12)
    p = s.positions0
    dist = [np.linalg.norm(p[e.tail] - p[e.head]) for e in s.graph.edges]
    np.testing.assert_allclose(dist, [0.9, 0.8, 0.9], rtol=0, atol=1e-12)
    assert s.desired_distances(0) == {0: pytest.approx(0.7), 2: pytest.approx(0.9)}
    assert s.desired_distances(1) == {0: pytest.approx(0.8), 1: pytest.approx(0.8)}


def test_orientations_are_seeded_and_distinct() -> None:
    """Body frames differ between robots, reproducibly for a seed."""
    a, b, c = paper_scenario(seed=1), paper_scenario(seed=1), paper_scenario(seed=2)
    assert a.initial_orientations == b.initial_orientations != c.initial_orientations
    assert len(set(a.initial_orientations)) == 3
    assert all(-math.pi <= th < math.pi for th in a.initial_orientations)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("1-2=0.1", MismatchSpec(0, 1, 0.1, None)),
        (" 3 - 1 = -0.05 @ 1 ", MismatchSpec(2, 0, -0.05, 0)),
        ("2-3=1e-2@2", MismatchSpec(1, 2, 0.01, 1)),
        ("1-3=.5", MismatchSpec(0, 2, 0.5, None)),
    ],
)
def test_parse_mismatch(text: str, expected: MismatchSpec) -> None:
    """TAIL-HEAD=VALUE[@AGENT], 1-based."""
    assert MismatchSpec.parse(text) == expected


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("1-2", "malformed mismatch"),
        ("1->2=0.1", "malformed mismatch"),
        ("a-b=0.1", "malformed mismatch"),
        ("1-2=zero", "malformed mismatch"),
        ("1-2=0.1@", "malformed mismatch"),
        ("0-2=0.1", "numbered from 1"),
        ("1-2=0.1@3", "carrier agent 3 is not an end of edge 1-2"),
    ],
)
def test_parse_mismatch_errors(text: str, fragment: str) -> None:
    """Malformed specs raise MismatchParseError (a ScenarioError, a ValueError)."""
    with pytest.raises(MismatchParseError, match=fragment):
        MismatchSpec.parse(text)


def test_carrier_side() -> None:
    """Tail carries: d^tail = d* − μ; head carries: d^head = d* + μ; μ = d^head − d^tail."""
    g = get_graph("square-diagonal")
    d_tail, d_head = apply_mismatches(g, ["1-2=0.1", "2-3=0.05@3"])
    assert d_tail[0] == pytest.approx(0.7) and d_head[0] == pytest.approx(0.8)
    assert d_tail[1] == pytest.approx(0.8) and d_head[1] == pytest.approx(0.85)
    np.testing.assert_allclose(
        np.subtract(d_head, d_tail), [0.1, 0.05, 0, 0, 0], rtol=0, atol=1e-12
    )


@pytest.mark.parametrize(
    ("specs", "fragment"),
    [
        (["2-1=0.1"], "oriented the other way.*use 1-2"),
        (["1-4=0.1"], "has agents 1..3"),
        (["1-2=0.1", "1-2=0.2@2"], "already set by 1-2=0.1"),
        (["1-2=0.8"], "desired distances must be positive"),
    ],
)
def test_mismatch_refusals(specs: list[str], fragment: str) -> None:
    """Edges not in the graph, duplicates and non-positive distances are refused."""
    with pytest.raises(ScenarioError, match=fragment):
        build_scenario("triangle", specs)


def test_build_scenario_defaults() -> None:
    """Triangle defaults to the paper's mismatch; other graphs to none, seeded perturbed start."""
    assert build_scenario("triangle").mismatches == paper_scenario().mismatches
    assert np.all(build_scenario("triangle", []).mu == 0)
    s = build_scenario("hexagon", seed=3)
    assert np.all(s.mu == 0)
    offset = np.linalg.norm(s.positions0 - s.graph.positions, axis=1)
    assert 0 < offset.max() <= 0.1
    np.testing.assert_array_equal(s.positions0, build_scenario("hexagon", seed=3).positions0)


def test_scenario_validation() -> None:
    """Bad lengths, positions, steps and unknown graphs are refused with typed errors."""
    s = paper_scenario()
    with pytest.raises(ScenarioError, match="d_tail needs 3 distances"):
        s.with_changes(d_tail=(0.8, 0.8))
    with pytest.raises(ScenarioError, match="initial_positions must be 3 finite"):
        s.with_changes(initial_positions=((0, 0), (1, 0)))
    with pytest.raises(ScenarioError, match="steps must be a non-negative integer"):
        s.with_changes(steps=-1)
    with pytest.raises(ScenarioError, match="coincident"):
        s.with_changes(initial_positions=((0, 0), (0, 0), (1, 0)))
    with pytest.raises(GraphError, match="unknown graph preset 'nonagon'"):
        build_scenario("nonagon")
    assert isinstance(s.with_changes(steps=10), Scenario)


def test_agent_law_uses_own_distances() -> None:
    """Each agent's law holds only its own view of its edges."""
    s = paper_scenario()
    law1 = s.agent_law(0)
    assert {e.edge: (e.role, round(e.desired_distance, 12)) for e in law1.edges} == {
        0: ("tail", 0.7),
        2: ("head", 0.9),
    }
    assert s.agent_law(2).estimating_edges == (2,)

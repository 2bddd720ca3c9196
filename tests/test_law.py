"""The plaintext law: per-edge terms, per-agent sum vs stacked form, frames, equilibria."""

from __future__ import annotations

import doctest
import math

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.control import law
from protocol.control.graphs import FormationGraph, GraphError, get_graph
from protocol.control.law import (
    AgentLaw,
    AgentMeasurement,
    ControlGains,
    GainsError,
    PlainAgentController,
    compensation_term,
    edge_vector,
    estimator_step,
    gradient_term,
    rotation,
    stacked_command,
    stacked_estimator_step,
)

GRAPHS = ("triangle", "square-diagonal", "hexagon", "rigid:8")


def _measure(graph: FormationGraph, p: npt.NDArray, theta: npt.NDArray, i: int) -> AgentMeasurement:
    """Exact body-frame measurement of agent i."""
    r = rotation(float(theta[i]))
    return AgentMeasurement.from_mapping(i, {j: r.T @ (p[j] - p[i]) for j in graph.neighbours(i)})


def _laws(graph: FormationGraph, d_tail, d_head, gains: ControlGains) -> list[AgentLaw]:
    """Every agent's law from per-end desired distances."""
    out = []
    for i in range(graph.n_agents):
        desired = {
            k: (d_tail[k] if graph.edges[k].tail == i else d_head[k])
            for k in graph.incident_edges(i)
        }
        out.append(AgentLaw.build(graph, i, desired, gains))
    return out


def test_doctests() -> None:
    """Docstring examples run."""
    assert doctest.testmod(law).failed == 0


def test_edge_terms_by_hand() -> None:
    """c1·z·‖z‖⁻¹·e and c2·z·‖z‖⁻¹·μ̂ for a 3-4-5 edge."""
    z = np.array([3.0, 4.0])
    np.testing.assert_allclose(gradient_term(2.0, z, 0.5), [0.6, 0.8], rtol=0, atol=1e-15)
    np.testing.assert_allclose(compensation_term(0.5, z, 0.1), [0.03, 0.04], rtol=0, atol=1e-15)
    with pytest.raises(GraphError, match="no direction"):
        gradient_term(1.0, np.zeros(2), 0.1)


def test_edge_vector_roles() -> None:
    """z_k = p_tail − p_head: the tail negates its measurement, the head uses it as is."""
    r = np.array([1.0, -2.0])
    np.testing.assert_array_equal(edge_vector("tail", r), -r)
    np.testing.assert_array_equal(edge_vector("head", r), r)


def test_gains_validation_and_defaults() -> None:
    """Defaults c1 = c2 = κ = 1, Ts = 0.1; non-positive or non-finite gains refused."""
    assert ControlGains() == ControlGains(1.0, 1.0, 1.0, 0.1)
    for bad in ({"c1": 0.0}, {"c2": -1.0}, {"ts": math.inf}, {"kappa": math.nan}):
        with pytest.raises(GainsError):
            ControlGains(**bad)  # type: ignore[arg-type]


def test_estimator_step() -> None:
    """ξ(t+1) = ξ + Ts κ (e^tail − ξ)."""
    g = ControlGains(kappa=2.0, ts=0.1)
    assert estimator_step(0.05, 0.15, g) == pytest.approx(0.05 + 0.2 * 0.1, abs=1e-15)


@pytest.mark.parametrize("name", GRAPHS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_stacked_equals_per_agent_sum(name: str, seed: int) -> None:
    """Matrix law u = −c1(B⁺…e^tail + B⁻…e^head) + c2 B^est … μ̂ == per-agent sums, 1e-12."""
    g = get_graph(name, seed=seed)
    rng = np.random.default_rng(seed)
    p = g.positions + rng.normal(0.0, 0.1, size=g.positions.shape)
    theta = rng.uniform(-math.pi, math.pi, size=g.n_agents)
    d_star = np.asarray(g.desired_distances)
    d_tail = d_star - rng.uniform(-0.1, 0.1, size=g.n_edges)
    d_head = d_star + rng.uniform(-0.1, 0.1, size=g.n_edges)
    mu_hat = rng.uniform(-0.2, 0.2, size=g.n_edges)
    gains = ControlGains(c1=1.3, c2=0.7, kappa=0.9, ts=0.1)
    stacked = stacked_command(g, p, d_tail, d_head, mu_hat, gains)
    xi_next = stacked_estimator_step(g, p, d_tail, mu_hat, gains)
    for i, agent in enumerate(_laws(g, d_tail, d_head, gains)):
        m = _measure(g, p, theta, i)
        mu_i = {k: mu_hat[k] for k in agent.estimating_edges}
        u_world = rotation(float(theta[i])) @ agent.command(m, mu_i)
        np.testing.assert_allclose(u_world, stacked[i], rtol=0, atol=1e-12)
        summed = sum(t.contribution for t in agent.edge_terms(m, mu_i))
        np.testing.assert_allclose(summed, agent.command(m, mu_i), rtol=0, atol=1e-15)
        for k, v in agent.estimator_update(m, mu_i).items():
            assert v == pytest.approx(xi_next[k], abs=1e-12)


def test_edge_terms_structure() -> None:
    """Signs b_ik, compensation only on estimating edges, gradient from i's own distance."""
    g = get_graph("triangle")
    agent = AgentLaw.build(g, 0, {0: 0.7, 2: 0.9}, ControlGains())
    m = AgentMeasurement.from_mapping(0, {1: (1.0, 0.0), 2: (0.0, 1.0)})
    terms = {t.edge: t for t in agent.edge_terms(m, {0: 0.1})}
    assert (terms[0].sign, terms[2].sign) == (1, -1)
    np.testing.assert_array_equal(terms[0].z, [-1.0, 0.0])  # tail: z = −r
    np.testing.assert_array_equal(terms[2].z, [0.0, 1.0])  # head: z = r
    assert terms[0].distance_error == pytest.approx(0.3, abs=1e-15)
    assert terms[2].distance_error == pytest.approx(0.1, abs=1e-15)
    np.testing.assert_allclose(terms[0].compensation, [-0.1, 0.0], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(terms[2].compensation, [0.0, 0.0])
    # Tail behaves as if its error were e^tail − μ̂ = 0.2 (towards agent 2 along +x).
    np.testing.assert_allclose(terms[0].contribution, [0.2, 0.0], rtol=0, atol=1e-15)


@settings(max_examples=50, deadline=None)
@given(
    phi=st.floats(-math.pi, math.pi),
    seed=st.integers(0, 10_000),
    name=st.sampled_from(GRAPHS),
)
def test_rotation_equivariance(phi: float, seed: int, name: str) -> None:
    """Rotating an agent's body frame by φ rotates its command by −φ: law(Rᵀr) = Rᵀ law(r)."""
    g = get_graph(name, seed=seed % 5)
    rng = np.random.default_rng(seed)
    p = g.positions + rng.normal(0.0, 0.1, size=g.positions.shape)
    d = np.asarray(g.desired_distances)
    laws = _laws(g, d - 0.05, d, ControlGains())
    r_phi = rotation(phi)
    for i, agent in enumerate(laws):
        m = _measure(g, p, np.zeros(g.n_agents), i)
        rotated = AgentMeasurement.from_mapping(i, {j: r_phi.T @ v for j, v in m.relative.items()})
        mu = {k: 0.05 for k in agent.estimating_edges}
        np.testing.assert_allclose(
            agent.command(rotated, mu), r_phi.T @ agent.command(m, mu), rtol=0, atol=1e-12
        )


@pytest.mark.parametrize("name", GRAPHS)
def test_no_mismatch_commands_sum_to_zero(name: str) -> None:
    """Without mismatch and without compensation Σ_i u_i = 0 (1ᵀB = 0), to 1e-12."""
    g = get_graph(name)
    rng = np.random.default_rng(7)
    p = g.positions + rng.normal(0.0, 0.2, size=g.positions.shape)
    theta = rng.uniform(-math.pi, math.pi, size=g.n_agents)
    d = np.asarray(g.desired_distances)
    total = np.zeros(2)
    for i, agent in enumerate(_laws(g, d, d, ControlGains())):
        u = agent.command(_measure(g, p, theta, i), dict.fromkeys(agent.estimating_edges, 0.0))
        total += rotation(float(theta[i])) @ u
    np.testing.assert_allclose(total, [0.0, 0.0], rtol=0, atol=1e-12)


def _head_shape_triangle() -> npt.NDArray:
    """A triangle with sides 1-2 = 0.8, 2-3 = 0.8, 3-1 = 0.9 (the head distances)."""
    a, b, c = 0.8, 0.8, 0.9  # |p1p2|, |p2p3|, |p3p1|
    p1, p2 = np.zeros(2), np.array([a, 0.0])
    x = (a**2 + c**2 - b**2) / (2 * a)
    return np.array([p1, p2, [x, math.sqrt(c**2 - x**2)]])


def test_equilibrium_needs_c2_equal_c1() -> None:
    """At the head-distance shape with μ̂ = μ every command vanishes iff c2 = c1."""
    g = get_graph("triangle")
    d_tail, d_head = [0.7, 0.8, 0.8], [0.8, 0.8, 0.9]
    mu = np.subtract(d_head, d_tail)
    p = _head_shape_triangle()
    u = stacked_command(g, p, d_tail, d_head, mu, ControlGains())
    np.testing.assert_allclose(u, np.zeros((3, 2)), rtol=0, atol=1e-15)
    np.testing.assert_allclose(
        stacked_estimator_step(g, p, d_tail, mu, ControlGains()), mu, rtol=0, atol=1e-15
    )
    # c2 ≠ c1 leaves the tail of 1→2 with (c2 − c1)·μ̂ along z: not an equilibrium.
    u_bad = stacked_command(g, p, d_tail, d_head, mu, ControlGains(c2=0.5))
    assert np.linalg.norm(u_bad[0]) == pytest.approx(0.5 * 0.1, abs=1e-12)


def test_plain_agent_controller_timing() -> None:
    """u(t) uses μ̂(t) (ξ(0) = 0), then ξ advances by Ts κ e^tail."""
    g = get_graph("triangle")
    ctrl = PlainAgentController(AgentLaw.build(g, 0, {0: 0.7, 2: 0.9}, ControlGains()))
    m = AgentMeasurement.from_mapping(0, {1: (0.9, 0.0), 2: (0.0, 0.9)})
    np.testing.assert_allclose(ctrl.step(m), [0.2, 0.0], rtol=0, atol=1e-15)
    assert ctrl.mu_hat() == {0: pytest.approx(0.1 * 0.2, abs=1e-15)}
    off = PlainAgentController(
        AgentLaw.build(g, 0, {0: 0.7, 2: 0.9}, ControlGains()), estimator=False
    )
    off.step(m)
    assert off.mu_hat() == {0: 0.0}


def test_agent_law_refusals() -> None:
    """Wrong agent's measurement, missing neighbour, wrong distance keys."""
    g = get_graph("triangle")
    agent = AgentLaw.build(g, 0, {0: 0.8, 2: 0.8}, ControlGains())
    with pytest.raises(GraphError, match="was given agent 2's measurement"):
        agent.command(AgentMeasurement.from_mapping(1, {0: (1, 0), 2: (0, 1)}), {0: 0.0})
    with pytest.raises(GraphError, match="no measurement of neighbour 3"):
        agent.command(AgentMeasurement.from_mapping(0, {1: (1, 0)}), {0: 0.0})
    with pytest.raises(GraphError, match="needs desired distances for edges"):
        AgentLaw.build(g, 0, {0: 0.8}, ControlGains())


def test_measurement_is_frozen() -> None:
    """Measurements cannot be altered after the fact."""
    m = AgentMeasurement.from_mapping(0, {1: [1.0, 2.0]})
    with pytest.raises(ValueError):
        m.r(1)[0] = 3.0
    with pytest.raises(TypeError):
        m.relative[2] = np.zeros(2)  # type: ignore[index]

"""Formation graphs: presets, incidence matrices, rigidity and refusals."""

from __future__ import annotations

import doctest
import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.control import graphs
from protocol.control.graphs import Edge, FormationGraph, GraphError, get_graph, rigidity_matrix

PRESETS = ("triangle", "square-diagonal", "hexagon", "rigid:7")


def test_doctests() -> None:
    """Docstring examples run."""
    assert doctest.testmod(graphs).failed == 0


def test_triangle_is_the_papers_cyclic_triangle() -> None:
    """1→2, 2→3, 3→1 with all sides 0.8 m."""
    g = get_graph("triangle")
    assert g.n_agents == 3
    assert [(e.tail, e.head) for e in g.edges] == [(0, 1), (1, 2), (2, 0)]
    np.testing.assert_allclose(g.desired_distances, [0.8, 0.8, 0.8], rtol=0, atol=1e-12)
    assert g.edge_labels == ("1-2", "2-3", "3-1")


def test_square_diagonal_and_hexagon_shapes() -> None:
    """Square side 0.8 plus diagonal; hexagon side 0.8 with 2n − 3 = 9 edges."""
    sq = get_graph("square-diagonal")
    assert (sq.n_agents, sq.n_edges) == (4, 5)
    np.testing.assert_allclose(sorted(sq.desired_distances), [0.8] * 4 + [0.8 * math.sqrt(2)])
    hx = get_graph("hexagon")
    assert (hx.n_agents, hx.n_edges) == (6, 9)
    np.testing.assert_allclose(sorted(hx.desired_distances)[:6], [0.8] * 6, atol=1e-12)
    np.testing.assert_allclose(sorted(hx.desired_distances)[6:], [0.8 * math.sqrt(3)] * 3)


@pytest.mark.parametrize("name", PRESETS)
def test_incidence_matrices(name: str) -> None:
    """B has +1 at the tail and −1 at the head, 1ᵀB = 0; B^est keeps only the tails."""
    g = get_graph(name)
    b, best = g.incidence, g.incidence_est
    assert b.shape == (g.n_agents, g.n_edges) == best.shape
    np.testing.assert_array_equal(b.sum(axis=0), np.zeros(g.n_edges))
    np.testing.assert_array_equal(best.sum(axis=0), np.ones(g.n_edges))
    for k, e in enumerate(g.edges):
        assert (b[e.tail, k], b[e.head, k], best[e.tail, k], best[e.head, k]) == (1, -1, 1, 0)
    with pytest.raises(ValueError):
        b[0, 0] = 5.0  # cached matrices are read-only


@pytest.mark.parametrize("name", PRESETS)
def test_minimally_and_infinitesimally_rigid(name: str) -> None:
    """|E| = 2n − 3 and rank R = 2n − 3 at the target shape."""
    g = get_graph(name)
    assert g.n_edges == 2 * g.n_agents - 3
    assert np.linalg.matrix_rank(g.rigidity) == 2 * g.n_agents - 3


@pytest.mark.parametrize("name", PRESETS)
def test_neighbour_queries(name: str) -> None:
    """neighbours / incident_edges / estimating_edges agree with the edge list."""
    g = get_graph(name)
    for i in range(g.n_agents):
        inc = g.incident_edges(i)
        assert set(g.neighbours(i)) == {g.edges[k].other(i) for k in inc}
        assert set(g.estimating_edges(i)) == {k for k in inc if g.edges[k].tail == i}
    assert sum(len(g.estimating_edges(i)) for i in range(g.n_agents)) == g.n_edges


def test_triangle_agent_one_queries() -> None:
    """Agent 1 estimates 1→2 and heads 3→1."""
    g = get_graph("triangle")
    assert g.neighbours(0) == (1, 2)
    assert g.incident_edges(0) == (0, 2)
    assert g.estimating_edges(0) == (0,)


@settings(max_examples=30, deadline=None)
@given(n=st.integers(2, 14), seed=st.integers(0, 2**31 - 1))
def test_random_rigid_properties(n: int, seed: int) -> None:
    """rigid:N is minimally rigid, well spread (pairs ≥ 0.5 m) and each agent heads ≤ 2 edges."""
    g = get_graph(f"rigid:{n}", seed=seed)
    assert g.n_agents == n and g.n_edges == 2 * n - 3
    assert np.linalg.matrix_rank(g.rigidity) == 2 * n - 3
    p = g.positions
    for a, b in itertools.combinations(range(n), 2):
        assert np.linalg.norm(p[a] - p[b]) >= 0.5 - 1e-12
    assert max(g.head_counts) <= 2
    # Not degenerate: the normalised rigidity matrix keeps a healthy smallest singular value.
    unit_rows = g.rigidity / np.linalg.norm(g.rigidity, axis=1, keepdims=True)
    s = np.linalg.svd(unit_rows, compute_uv=False)
    assert s[2 * n - 4] > 1e-3


def test_random_rigid_is_seeded() -> None:
    """Same seed, same graph; another seed, another shape."""
    a, b, c = (get_graph("rigid:6", seed=s) for s in (3, 3, 4))
    assert a == b
    assert a.target_positions != c.target_positions


@pytest.mark.parametrize(
    ("make", "fragment"),
    [
        (lambda: Edge(1, 1), "self-loop on agent 2"),
        (lambda: Edge(-1, 0), "negative agent index"),
        (
            lambda: FormationGraph(
                3, (Edge(0, 1), Edge(1, 2), Edge(0, 1)), ((0, 0), (1, 0), (0, 1))
            ),
            "duplicate edge 1-2",
        ),
        (
            lambda: FormationGraph(
                3, (Edge(0, 1), Edge(1, 2), Edge(1, 0)), ((0, 0), (1, 0), (0, 1))
            ),
            "duplicate edge 2-1",
        ),
        (
            lambda: FormationGraph(3, (Edge(0, 1), Edge(1, 3)), ((0, 0), (1, 0), (0, 1))),
            "outside 0..2",
        ),
        # A square without its diagonal flexes: rank 4 < 5.
        (
            lambda: FormationGraph(
                4,
                (Edge(0, 1), Edge(1, 2), Edge(2, 3), Edge(3, 0)),
                ((0, 0), (1, 0), (1, 1), (0, 1)),
            ),
            "rank R = 4 < 2n-3 = 5",
        ),
        # Collinear triangle: three edges but infinitesimally flexible.
        (
            lambda: FormationGraph(
                3, (Edge(0, 1), Edge(1, 2), Edge(2, 0)), ((0, 0), (1, 0), (2, 0))
            ),
            "rank R = 2 < 2n-3 = 3",
        ),
        (
            lambda: FormationGraph(2, (Edge(0, 1),), ((0, 0), (0, 0))),
            "coincident ends",
        ),
        (lambda: get_graph("pentagram"), "unknown graph preset 'pentagram'"),
        (lambda: get_graph("rigid:x"), "rigid:N needs an integer N"),
        (lambda: get_graph("rigid:1"), "rigid:N needs N >= 2, got 1"),
    ],
)
def test_refusals(make: object, fragment: str) -> None:
    """Bad graphs raise GraphError (a ValueError) naming the numbers."""
    with pytest.raises(GraphError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
        make()  # type: ignore[operator]


def test_edge_index_hints_orientation() -> None:
    """Asking for 2-1 on the triangle points at 1-2."""
    g = get_graph("triangle")
    assert g.edge_index(2, 0) == 2
    with pytest.raises(GraphError, match=r"oriented the other way.*use 1-2"):
        g.edge_index(1, 0)


def test_rigidity_matrix_rows() -> None:
    """Row k is z_kᵀ at the tail and −z_kᵀ at the head."""
    p = np.array([[0.0, 0.0], [2.0, 1.0]])
    np.testing.assert_array_equal(rigidity_matrix([Edge(0, 1)], p), [[-2.0, -1.0, 2.0, 1.0]])

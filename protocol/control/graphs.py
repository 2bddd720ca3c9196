"""Formation graphs: directed edges (tail → head), incidence matrices, rigidity and presets.

Agents are numbered from 0 inside the code; the CLI and the docs show 1-based agent numbers as
the paper does (edge ``Edge(0, 1)`` is printed ``1-2``).

Example:
    >>> g = get_graph("triangle")
    >>> g.n_agents, len(g.edges), [e.label for e in g.edges]
    (3, 3, ['1-2', '2-3', '3-1'])
    >>> g.incidence[:, 0].tolist()  # edge 1→2: +1 at the tail, −1 at the head
    [1.0, -1.0, 0.0]
    >>> g.estimating_edges(0), g.incident_edges(0), g.neighbours(0)
    ((0,), (0, 2), (1, 2))
    >>> [round(d, 12) for d in g.desired_distances]
    [0.8, 0.8, 0.8]
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Final

import numpy as np
import numpy.typing as npt

__all__ = [
    "PRESET_NAMES",
    "Edge",
    "FormationGraph",
    "GraphError",
    "get_graph",
    "rigidity_matrix",
]

# Side of the paper's triangle and of the other regular presets (metres).
SIDE: Final[float] = 0.8
# Random rigid targets keep every pair of agents at least this far apart (metres).
MIN_PAIR_DISTANCE: Final[float] = 0.5
# An edge shorter than this cannot define a direction z_k/‖z_k‖.
MIN_EDGE_LENGTH: Final[float] = 1e-9
# Relative singular-value threshold for the rank test of the rigidity matrix.
RANK_RTOL: Final[float] = 1e-9
# Henneberg placement: |sin| of the angle at the new vertex must exceed this so that the two new
# edges are not nearly collinear (an almost flexible, badly conditioned framework).
MIN_SIN_ANGLE: Final[float] = 0.35
PRESET_NAMES: Final[tuple[str, ...]] = ("triangle", "square-diagonal", "hexagon", "rigid:N")


class GraphError(ValueError):
    """A formation graph or target shape that the control law cannot use."""


@dataclass(frozen=True, slots=True)
class Edge:
    """Directed edge k = (tail, head); the tail is the estimating agent (0-based indices).

    >>> Edge(0, 1).label
    '1-2'
    """

    tail: int
    head: int

    def __post_init__(self) -> None:
        """Reject negative indices and self-loops."""
        if isinstance(self.tail, bool) or isinstance(self.head, bool):
            raise GraphError(f"edge ends must be integers, got ({self.tail!r}, {self.head!r})")
        if not isinstance(self.tail, int | np.integer) or not isinstance(
            self.head, int | np.integer
        ):
            raise GraphError(f"edge ends must be integers, got ({self.tail!r}, {self.head!r})")
        object.__setattr__(self, "tail", int(self.tail))
        object.__setattr__(self, "head", int(self.head))
        if self.tail < 0 or self.head < 0:
            raise GraphError(f"edge ({self.tail}, {self.head}) has a negative agent index")
        if self.tail == self.head:
            raise GraphError(f"self-loop on agent {self.tail + 1} is not an edge")

    @property
    def label(self) -> str:
        """1-based ``TAIL-HEAD`` label as used by the CLI (``--mu 1-2=0.1``)."""
        return f"{self.tail + 1}-{self.head + 1}"

    def other(self, agent: int) -> int:
        """The end of this edge that is not ``agent``."""
        if agent == self.tail:
            return self.head
        if agent == self.head:
            return self.tail
        raise GraphError(f"agent {agent + 1} is not an end of edge {self.label}")


def rigidity_matrix(edges: Sequence[Edge], positions: npt.NDArray[np.float64]) -> npt.NDArray:
    """Rigidity matrix R (|E| × 2n): row k holds z_kᵀ at the tail and −z_kᵀ at the head."""
    n = positions.shape[0]
    r = np.zeros((len(edges), 2 * n))
    for k, edge in enumerate(edges):
        z = positions[edge.tail] - positions[edge.head]
        r[k, 2 * edge.tail : 2 * edge.tail + 2] = z
        r[k, 2 * edge.head : 2 * edge.head + 2] = -z
    return r


def _matrix_rank(m: npt.NDArray[np.float64]) -> tuple[int, float]:
    """Numerical rank and the smallest singular value kept (relative to the largest)."""
    if m.size == 0:
        return 0, 0.0
    s = np.linalg.svd(m, compute_uv=False)
    if s[0] == 0.0:
        return 0, 0.0
    kept = s[s > RANK_RTOL * s[0]]
    return int(kept.size), float(kept[-1] / s[0])


@dataclass(frozen=True)
class FormationGraph:
    """Validated formation graph with its target shape (the desired distances d*_k).

    Raises GraphError for out-of-range indices, duplicate (or anti-parallel) edges, coincident
    ends and target shapes that are not infinitesimally rigid (rank R < 2n − 3).

    >>> try:
    ...     FormationGraph(3, (Edge(0, 1), Edge(1, 2)), ((0, 0), (1, 0), (0, 1)))
    ... except GraphError as exc:
    ...     print(exc)
    target shape is not infinitesimally rigid: rank R = 2 < 2n-3 = 3 (n = 3, |E| = 2)
    """

    n_agents: int
    edges: tuple[Edge, ...]
    target_positions: tuple[tuple[float, float], ...]
    name: str = field(default="custom", compare=False)

    def __post_init__(self) -> None:
        """Normalise containers to tuples and validate the graph and its target shape."""
        if isinstance(self.n_agents, bool) or not isinstance(self.n_agents, int | np.integer):
            raise GraphError(f"n_agents must be an integer, got {self.n_agents!r}")
        n = int(self.n_agents)
        object.__setattr__(self, "n_agents", n)
        if n < 2:
            raise GraphError(f"a formation needs at least 2 agents, got {n}")
        edges = tuple(e if isinstance(e, Edge) else Edge(*e) for e in self.edges)
        object.__setattr__(self, "edges", edges)
        if not edges:
            raise GraphError("a formation graph needs at least one edge")
        seen: dict[frozenset[int], int] = {}
        for k, e in enumerate(edges):
            if e.tail >= n or e.head >= n:
                raise GraphError(
                    f"edge {k} ({e.tail}, {e.head}) refers to an agent outside 0..{n - 1}"
                )
            key = frozenset((e.tail, e.head))
            if key in seen:
                raise GraphError(
                    f"duplicate edge {e.label} (edge {k} repeats edge {seen[key]}:"
                    f" {edges[seen[key]].label})"
                )
            seen[key] = k
        pos = np.asarray(self.target_positions, dtype=float)
        if pos.shape != (n, 2) or not np.all(np.isfinite(pos)):
            raise GraphError(
                f"target_positions must be {n} finite 2-D points, got shape {pos.shape}"
            )
        object.__setattr__(
            self, "target_positions", tuple((float(x), float(y)) for x, y in pos.tolist())
        )
        for k, e in enumerate(edges):
            length = float(np.linalg.norm(pos[e.tail] - pos[e.head]))
            if length < MIN_EDGE_LENGTH:
                raise GraphError(
                    f"edge {k} ({e.label}) has coincident ends in the target shape"
                    f" (length {length:.3g})"
                )
        rank, _ = _matrix_rank(rigidity_matrix(edges, pos))
        needed = 2 * n - 3
        if rank < needed:
            raise GraphError(
                f"target shape is not infinitesimally rigid: rank R = {rank} < 2n-3 = {needed}"
                f" (n = {n}, |E| = {len(edges)})"
            )

    @property
    def n_edges(self) -> int:
        """|E|."""
        return len(self.edges)

    @cached_property
    def positions(self) -> npt.NDArray[np.float64]:
        """Target positions as a read-only (n, 2) array."""
        return _readonly(np.asarray(self.target_positions, dtype=float))

    @cached_property
    def incidence(self) -> npt.NDArray[np.float64]:
        """Incidence matrix B (n × |E|): +1 at the tail, −1 at the head."""
        b = np.zeros((self.n_agents, self.n_edges))
        for k, e in enumerate(self.edges):
            b[e.tail, k] = 1.0
            b[e.head, k] = -1.0
        return _readonly(b)

    @cached_property
    def incidence_est(self) -> npt.NDArray[np.float64]:
        """B^est (n × |E|): +1 at the tail (the estimating agent), 0 elsewhere."""
        return _readonly(np.maximum(self.incidence, 0.0))

    @cached_property
    def desired_distances(self) -> tuple[float, ...]:
        """d*_k: the edge lengths of the target shape."""
        p = self.positions
        return tuple(float(np.linalg.norm(p[e.tail] - p[e.head])) for e in self.edges)

    @cached_property
    def rigidity(self) -> npt.NDArray[np.float64]:
        """Rigidity matrix of the target shape."""
        return _readonly(rigidity_matrix(self.edges, self.positions))

    @property
    def head_counts(self) -> tuple[int, ...]:
        """How many edges each agent heads (> 2 makes μ̂ = μ a non-isolated equilibrium)."""
        return tuple(sum(e.head == i for e in self.edges) for i in range(self.n_agents))

    @property
    def edge_labels(self) -> tuple[str, ...]:
        """1-based ``TAIL-HEAD`` labels in edge order."""
        return tuple(e.label for e in self.edges)

    def _check_agent(self, i: int) -> None:
        """Raise GraphError unless 0 ≤ i < n."""
        if not 0 <= i < self.n_agents:
            raise GraphError(f"agent index {i} outside 0..{self.n_agents - 1}")

    def neighbours(self, i: int) -> tuple[int, ...]:
        """N_i, sorted."""
        self._check_agent(i)
        return tuple(sorted(self.edges[k].other(i) for k in self.incident_edges(i)))

    def incident_edges(self, i: int) -> tuple[int, ...]:
        """Indices k of the edges with agent i at either end."""
        self._check_agent(i)
        return tuple(k for k, e in enumerate(self.edges) if i in (e.tail, e.head))

    def estimating_edges(self, i: int) -> tuple[int, ...]:
        """Indices k of the edges whose tail (estimating agent) is i."""
        self._check_agent(i)
        return tuple(k for k, e in enumerate(self.edges) if e.tail == i)

    def edge_index(self, tail: int, head: int) -> int:
        """Index of the directed edge tail → head; GraphError (with a hint) if absent."""
        for k, e in enumerate(self.edges):
            if (e.tail, e.head) == (tail, head):
                return k
            if (e.tail, e.head) == (head, tail):
                raise GraphError(
                    f"edge {tail + 1}-{head + 1} is oriented the other way in graph"
                    f" {self.name!r}: use {e.label}"
                )
        raise GraphError(
            f"graph {self.name!r} has no edge {tail + 1}-{head + 1}"
            f" (edges: {', '.join(self.edge_labels)})"
        )


def _readonly(a: npt.NDArray) -> npt.NDArray:
    """Mark an array read-only so cached matrices cannot be mutated by callers."""
    a.setflags(write=False)
    return a


def _points(arr: npt.NDArray[np.float64]) -> tuple[tuple[float, float], ...]:
    """An (n, 2) array as the graph's target-position tuples (the same floats)."""
    return tuple((float(x), float(y)) for x, y in arr)


def _regular_polygon(n: int, side: float) -> tuple[tuple[float, float], ...]:
    """Vertices of a regular n-gon with the given side, counter-clockwise, centred at 0."""
    radius = side / (2.0 * math.sin(math.pi / n))
    angles = np.pi / 2 + 2.0 * np.pi * np.arange(n) / n
    return _points(np.column_stack((radius * np.cos(angles), radius * np.sin(angles))))


def _triangle() -> FormationGraph:
    """The paper's cyclic triangle 1→2, 2→3, 3→1 with d* = 0.8."""
    return FormationGraph(
        3, (Edge(0, 1), Edge(1, 2), Edge(2, 0)), _regular_polygon(3, SIDE), name="triangle"
    )


def _square_diagonal() -> FormationGraph:
    """Square of side 0.8, cyclic 1→2→3→4→1, plus the diagonal 1→3."""
    edges = (Edge(0, 1), Edge(1, 2), Edge(2, 3), Edge(3, 0), Edge(0, 2))
    return FormationGraph(4, edges, _regular_polygon(4, SIDE), name="square-diagonal")


def _hexagon() -> FormationGraph:
    """Regular hexagon of side 0.8 triangulated by the inner triangle 1→3→5→1 (9 = 2n−3 edges)."""
    ring = tuple(Edge(i, (i + 1) % 6) for i in range(6))
    inner = (Edge(0, 2), Edge(2, 4), Edge(4, 0))
    return FormationGraph(6, ring + inner, _regular_polygon(6, SIDE), name="hexagon")


def _random_rigid(n: int, seed: int) -> FormationGraph:
    """Seeded Henneberg type-I construction: each new agent joins two existing ones."""
    if n < 2:
        raise GraphError(f"rigid:N needs N >= 2, got {n}")
    rng = np.random.default_rng(seed)
    pts: list[npt.NDArray[np.float64]] = [np.zeros(2), np.array([SIDE, 0.0])]
    edges: list[Edge] = [Edge(0, 1) if rng.random() < 0.5 else Edge(1, 0)]
    for new in range(2, n):
        for _attempt in range(10_000):
            a, b = (int(x) for x in rng.choice(new, size=2, replace=False))
            # Place the new agent at a random distance 0.6–1.2 m from a, on either side of a-b.
            pa, pb = pts[a], pts[b]
            base = float(np.linalg.norm(pb - pa))
            r_a = rng.uniform(0.6, 1.2)
            r_b = rng.uniform(0.6, 1.2)
            if not abs(r_a - r_b) < base < r_a + r_b:
                continue
            # Intersection of the circles around a and b (law of cosines).
            x = (r_a**2 - r_b**2 + base**2) / (2 * base)
            h = math.sqrt(max(r_a**2 - x**2, 0.0))
            u = (pb - pa) / base
            v = np.array([-u[1], u[0]]) * (1.0 if rng.random() < 0.5 else -1.0)
            c = pa + x * u + h * v
            if min(float(np.linalg.norm(c - p)) for p in pts) < MIN_PAIR_DISTANCE:
                continue
            ca, cb = pa - c, pb - c
            sin_angle = abs(ca[0] * cb[1] - ca[1] * cb[0]) / (r_a * r_b)
            if sin_angle < MIN_SIN_ANGLE:
                continue
            pts.append(c)
            # The new agent heads both of its edges, so no agent heads more than two edges:
            # otherwise B^-·D_z has a kernel and μ̂ = μ is not an isolated equilibrium.
            edges.extend((Edge(a, new), Edge(b, new)))
            break
        else:  # pragma: no cover - the sampling box always has room for 2 more neighbours
            raise GraphError(f"could not place agent {new + 1} of rigid:{n} (seed {seed})")
    return FormationGraph(n, tuple(edges), _points(np.array(pts)), name=f"rigid:{n}")


def get_graph(name: str, seed: int = 0) -> FormationGraph:
    """Preset by name: triangle, square-diagonal, hexagon or rigid:N (seeded)."""
    if name == "triangle":
        return _triangle()
    if name == "square-diagonal":
        return _square_diagonal()
    if name == "hexagon":
        return _hexagon()
    if name.startswith("rigid:"):
        text = name.removeprefix("rigid:")
        try:
            n = int(text)
        except ValueError:
            raise GraphError(f"rigid:N needs an integer N, got {text!r}") from None
        return _random_rigid(n, seed)
    raise GraphError(f"unknown graph preset {name!r} (known: {', '.join(PRESET_NAMES)})")

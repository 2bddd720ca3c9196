"""Plaintext distance-based gradient law with distance-mismatch estimators (paper II.C, II.D).

Each agent i sees only its own measurements r_ij = p_j − p_i (in its own body frame) and its own
desired distances d_k^(i). Per edge k = (tail → head) with z_k = p_tail − p_head:

* gradient term      g_k = c1 · z_k · ‖z_k‖⁻¹ · e_k^(i),   e_k^(i) = ‖z_k‖ − d_k^(i)
* compensation term  h_k = c2 · z_k · ‖z_k‖⁻¹ · μ̂_k         (tail only)

and u_i = −Σ_k b_ik g_k + Σ_{k: i = tail} h_k, i.e. in stacked form

    u = −c1 B̄ D_z D_z̃ e + c2 B̄^est D_z D_z̃ μ̂.

The tail thus acts as if its error were e^tail − μ̂ (see docs/control.md for the sign choice).
The estimator at the tail is ξ(t+1) = ξ(t) + Ts·κ·(e^tail(t) − μ̂(t)), μ̂ = ξ, ξ(0) = 0.

Example (agent 1 of the paper's triangle, as seen from its own frame):
    >>> from protocol.control.graphs import get_graph
    >>> law = AgentLaw.build(get_graph("triangle"), 0, {0: 0.7, 2: 0.9}, ControlGains())
    >>> m = AgentMeasurement.from_mapping(0, {1: (0.9, 0.0), 2: (0.0, 0.9)})
    >>> [round(float(x), 12) for x in law.command(m, {0: 0.0})]
    [0.2, 0.0]
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Final, Literal

import numpy as np
import numpy.typing as npt

from protocol.control.graphs import Edge, FormationGraph, GraphError

__all__ = [
    "DEFAULT_C1",
    "DEFAULT_C2",
    "DEFAULT_KAPPA",
    "DEFAULT_TS",
    "AgentEdge",
    "AgentLaw",
    "AgentMeasurement",
    "ControlGains",
    "EdgeTerms",
    "GainsError",
    "PlainAgentController",
    "compensation_term",
    "edge_vector",
    "estimator_step",
    "gradient_term",
    "rotation",
    "stacked_command",
    "stacked_estimator_step",
]

# Defaults: c1 = c2 (required for the μ̂ = μ equilibrium, see docs/control.md), κ = 1 gives the
# slowest closed-loop mode of the paper's triangle a time constant of ≈ 3 s (≈ 10 time
# constants in the paper's 300 steps), Ts = 0.1 s as in the paper.
DEFAULT_C1: Final[float] = 1.0
DEFAULT_C2: Final[float] = 1.0
DEFAULT_KAPPA: Final[float] = 1.0
DEFAULT_TS: Final[float] = 0.1
# Below this length an edge has no direction; the law would divide by ~0.
MIN_MEASURED_DISTANCE: Final[float] = 1e-9

Role = Literal["tail", "head"]


class GainsError(ValueError):
    """Gains that are not positive finite numbers."""


@dataclass(frozen=True, slots=True)
class ControlGains:
    """Immutable gains c1, c2 (law), κ (estimator) and sampling time Ts.

    >>> ControlGains()
    ControlGains(c1=1.0, c2=1.0, kappa=1.0, ts=0.1)
    >>> ControlGains(kappa=-1)
    Traceback (most recent call last):
    ...
    protocol.control.law.GainsError: kappa must be a positive finite number, got -1
    """

    c1: float = DEFAULT_C1
    c2: float = DEFAULT_C2
    kappa: float = DEFAULT_KAPPA
    ts: float = DEFAULT_TS

    def __post_init__(self) -> None:
        """Reject non-positive or non-finite gains."""
        for name in ("c1", "c2", "kappa", "ts"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float | np.floating):
                raise GainsError(f"{name} must be a number, got {value!r}")
            if not (math.isfinite(value) and value > 0):
                raise GainsError(f"{name} must be a positive finite number, got {value!r}")
            object.__setattr__(self, name, float(value))


def rotation(theta: float) -> npt.NDArray[np.float64]:
    """R(θ): body-frame vector → world-frame vector."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


@dataclass(frozen=True, eq=False)
class AgentMeasurement:
    """What agent i senses at one step: r_ij = p_j − p_i of each neighbour j, in i's body frame.

    ``relative`` maps the neighbour's 0-based index to a read-only 2-vector.
    """

    agent: int
    relative: Mapping[int, npt.NDArray[np.float64]]

    @classmethod
    def from_mapping(
        cls, agent: int, relative: Mapping[int, Sequence[float] | npt.NDArray[np.float64]]
    ) -> AgentMeasurement:
        """Build from {neighbour: (x, y)}, copying and freezing the vectors."""
        frozen: dict[int, npt.NDArray[np.float64]] = {}
        for j, r in relative.items():
            v = np.array(r, dtype=float).reshape(2)
            v.setflags(write=False)
            frozen[int(j)] = v
        return cls(int(agent), MappingProxyType(frozen))

    def r(self, j: int) -> npt.NDArray[np.float64]:
        """r_ij, with a clear error when neighbour j was not measured."""
        try:
            return self.relative[j]
        except KeyError:
            raise GraphError(
                f"agent {self.agent + 1} has no measurement of neighbour {j + 1}"
            ) from None


def edge_vector(role: Role, r: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """z_k = p_tail − p_head from r = p_neighbour − p_self: tail → −r, head → r."""
    return -r if role == "tail" else np.array(r, dtype=float)


def _unit(z: npt.NDArray[np.float64]) -> tuple[npt.NDArray[np.float64], float]:
    """z/‖z‖ and ‖z‖, refusing a degenerate (zero-length) edge."""
    norm = float(math.hypot(float(z[0]), float(z[1])))
    if norm < MIN_MEASURED_DISTANCE:
        raise GraphError(f"edge of length {norm:.3g} has no direction (agents collided?)")
    return z / norm, norm


def gradient_term(c1: float, z: npt.NDArray[np.float64], e: float) -> npt.NDArray[np.float64]:
    """c1 · z · ‖z‖⁻¹ · e: one edge's gradient term (what an edge server computes)."""
    unit, _ = _unit(z)
    return c1 * unit * e


def compensation_term(
    c2: float, z: npt.NDArray[np.float64], mu_hat: float
) -> npt.NDArray[np.float64]:
    """c2 · z · ‖z‖⁻¹ · μ̂: one edge's mismatch compensation (applied by the tail with + sign)."""
    unit, _ = _unit(z)
    return c2 * unit * mu_hat


def estimator_step(xi: float, e_tail: float, gains: ControlGains) -> float:
    """ξ(t+1) = ξ(t) + Ts·κ·(e^tail(t) − μ̂(t)) with μ̂(t) = ξ(t)."""
    return xi + gains.ts * gains.kappa * (e_tail - xi)


@dataclass(frozen=True, slots=True)
class AgentEdge:
    """One edge as agent i knows it: its role, the neighbour and i's own desired distance."""

    edge: int
    tail: int
    head: int
    agent: int
    desired_distance: float

    @property
    def role(self) -> Role:
        """'tail' (estimating agent) or 'head'."""
        return "tail" if self.agent == self.tail else "head"

    @property
    def sign(self) -> int:
        """b_ik: +1 for the tail, −1 for the head."""
        return 1 if self.agent == self.tail else -1

    @property
    def neighbour(self) -> int:
        """The other end of the edge."""
        return self.head if self.agent == self.tail else self.tail

    @property
    def estimating(self) -> bool:
        """True when agent i runs this edge's estimator (i is the tail)."""
        return self.agent == self.tail

    @property
    def label(self) -> str:
        """1-based ``TAIL-HEAD``."""
        return Edge(self.tail, self.head).label


@dataclass(frozen=True, slots=True)
class EdgeTerms:
    """Per-edge quantities of agent i's law; ``contribution`` is this edge's share of u_i."""

    edge: int
    sign: int
    z: npt.NDArray[np.float64]
    distance_error: float
    gradient: npt.NDArray[np.float64]
    compensation: npt.NDArray[np.float64]

    @property
    def contribution(self) -> npt.NDArray[np.float64]:
        """−b_ik · g_k + h_k."""
        return -self.sign * self.gradient + self.compensation


@dataclass(frozen=True)
class AgentLaw:
    """Agent i's stateless law: its edges, its own desired distances and the gains."""

    agent: int
    edges: tuple[AgentEdge, ...]
    gains: ControlGains

    @classmethod
    def build(
        cls,
        graph: FormationGraph,
        agent: int,
        desired: Mapping[int, float],
        gains: ControlGains,
    ) -> AgentLaw:
        """Agent ``agent``'s law from its own desired distances {edge index: d_k^(i)}."""
        incident = graph.incident_edges(agent)
        if set(desired) != set(incident):
            raise GraphError(
                f"agent {agent + 1} needs desired distances for edges {sorted(incident)},"
                f" got {sorted(desired)}"
            )
        edges = tuple(
            AgentEdge(k, graph.edges[k].tail, graph.edges[k].head, agent, float(desired[k]))
            for k in incident
        )
        return cls(agent, edges, gains)

    @property
    def estimating_edges(self) -> tuple[int, ...]:
        """Edges where this agent is the tail (it owns μ̂_k)."""
        return tuple(e.edge for e in self.edges if e.estimating)

    def z(self, measurement: AgentMeasurement, edge: AgentEdge) -> npt.NDArray[np.float64]:
        """z_k in agent i's body frame, from its own measurement."""
        return edge_vector(edge.role, measurement.r(edge.neighbour))

    def distance_errors(self, measurement: AgentMeasurement) -> dict[int, float]:
        """e_k^(i) = ‖z_k‖ − d_k^(i) for each incident edge."""
        self._check(measurement)
        return {e.edge: _unit(self.z(measurement, e))[1] - e.desired_distance for e in self.edges}

    def edge_terms(
        self, measurement: AgentMeasurement, mu_hat: Mapping[int, float]
    ) -> tuple[EdgeTerms, ...]:
        """Per-edge (sign, gradient, compensation); μ̂ is read only on estimating edges."""
        self._check(measurement)
        c1, c2 = self.gains.c1, self.gains.c2
        terms = []
        for e in self.edges:
            z = self.z(measurement, e)
            err = _unit(z)[1] - e.desired_distance
            comp = compensation_term(c2, z, float(mu_hat[e.edge])) if e.estimating else np.zeros(2)
            terms.append(EdgeTerms(e.edge, e.sign, z, err, gradient_term(c1, z, err), comp))
        return tuple(terms)

    def command(
        self, measurement: AgentMeasurement, mu_hat: Mapping[int, float]
    ) -> npt.NDArray[np.float64]:
        """u_i (body frame) = −Σ_k b_ik g_k + Σ_{k: i tail} h_k."""
        u = np.zeros(2)
        for term in self.edge_terms(measurement, mu_hat):
            u = u + term.contribution
        return u

    def estimator_update(
        self, measurement: AgentMeasurement, xi: Mapping[int, float]
    ) -> dict[int, float]:
        """ξ(t+1) for each estimating edge from e^tail(t) and ξ(t)."""
        errors = self.distance_errors(measurement)
        return {
            k: estimator_step(float(xi[k]), errors[k], self.gains) for k in self.estimating_edges
        }

    def _check(self, measurement: AgentMeasurement) -> None:
        """A law must only ever be fed its own agent's measurement."""
        if measurement.agent != self.agent:
            raise GraphError(
                f"agent {self.agent + 1}'s law was given agent {measurement.agent + 1}'s"
                " measurement"
            )


class PlainAgentController:
    """Agent i's plaintext controller: its own law and its own estimator states ξ_k."""

    def __init__(self, law: AgentLaw, *, estimator: bool = True) -> None:
        """Start with ξ(0) = 0 on every edge this agent estimates."""
        self.law = law
        self.estimator = estimator
        self._xi: dict[int, float] = dict.fromkeys(law.estimating_edges, 0.0)

    @property
    def agent(self) -> int:
        """0-based agent index."""
        return self.law.agent

    def mu_hat(self) -> dict[int, float]:
        """μ̂_k = ξ_k on this agent's estimating edges (0 with the estimator off)."""
        return dict(self._xi)

    def step(self, measurement: AgentMeasurement) -> npt.NDArray[np.float64]:
        """u_i(t) from μ̂(t), then advance ξ to t + 1."""
        u = self.law.command(measurement, self._xi)
        if self.estimator:
            self._xi = self.law.estimator_update(measurement, self._xi)
        return u


def _stacked_z(graph: FormationGraph, p: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """z = B̄ᵀp as an (|E|, 2) array."""
    return graph.incidence.T @ p


def stacked_command(
    graph: FormationGraph,
    p: npt.NDArray[np.float64],
    d_tail: npt.NDArray[np.float64] | Sequence[float],
    d_head: npt.NDArray[np.float64] | Sequence[float],
    mu_hat: npt.NDArray[np.float64] | Sequence[float],
    gains: ControlGains,
) -> npt.NDArray[np.float64]:
    """Whole-formation law in world coordinates, (n, 2).

    u = −c1 (B⁺ D_z D_z̃ e^tail + B⁻ D_z D_z̃ e^head) + c2 B^est D_z D_z̃ μ̂ with B = B⁺ + B⁻ split
    into its tail (+1) and head (−1) parts; with d^tail = d^head it is −c1 B̄ D_z D_z̃ e + ….
    """
    p = np.asarray(p, dtype=float)
    z = _stacked_z(graph, p)
    norms = np.linalg.norm(z, axis=1)
    unit = z / norms[:, None]  # D_z D_z̃ applied column-wise
    e_tail = norms - np.asarray(d_tail, dtype=float)
    e_head = norms - np.asarray(d_head, dtype=float)
    b = graph.incidence
    b_plus = graph.incidence_est
    b_minus = b - b_plus
    grad = -gains.c1 * (b_plus @ (unit * e_tail[:, None]) + b_minus @ (unit * e_head[:, None]))
    comp = gains.c2 * (b_plus @ (unit * np.asarray(mu_hat, dtype=float)[:, None]))
    return grad + comp


def stacked_estimator_step(
    graph: FormationGraph,
    p: npt.NDArray[np.float64],
    d_tail: npt.NDArray[np.float64] | Sequence[float],
    xi: npt.NDArray[np.float64],
    gains: ControlGains,
) -> npt.NDArray[np.float64]:
    """ξ(t+1) for every edge at once (each edge's tail estimates it)."""
    norms = np.linalg.norm(_stacked_z(graph, np.asarray(p, dtype=float)), axis=1)
    e_tail = norms - np.asarray(d_tail, dtype=float)
    return xi + gains.ts * gains.kappa * (e_tail - xi)

"""Scenarios: graph, gains, each agent's own desired distances, initial state, run length.

Mismatch model (paper II.D): on edge k = (tail → head) the two ends may hold different desired
distances; μ_k := d_k^head − d_k^tail, so e_k^tail − μ_k = e_k^head. A spec ``TAIL-HEAD=VALUE``
(1-based agents) sets μ_k = VALUE; by default the tail carries it (d^tail = d* − μ, the head
keeps d*); ``TAIL-HEAD=VALUE@AGENT`` names the carrier, and if it is the head then
d^head = d* + μ (the tail keeps d*).

    >>> s = paper_scenario()
    >>> [round(d, 12) for d in s.d_tail], [round(d, 12) for d in s.d_head]
    ([0.7, 0.8, 0.8], [0.8, 0.8, 0.9])
    >>> {k: round(d, 12) for k, d in s.desired_distances(0).items()}  # agent 1: edges 1→2, 3→1
    {0: 0.7, 2: 0.9}
    >>> MismatchSpec.parse("3-1=0.1@1")
    MismatchSpec(tail=2, head=0, value=0.1, carrier=0)
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Final, Literal

import numpy as np
import numpy.typing as npt

from protocol.control.graphs import SIDE, FormationGraph, GraphError, get_graph
from protocol.control.law import AgentLaw, ControlGains

__all__ = [
    "PAPER_D_STAR",
    "PAPER_MU",
    "PAPER_STEPS",
    "MismatchParseError",
    "MismatchSpec",
    "Scenario",
    "ScenarioError",
    "apply_mismatches",
    "build_scenario",
    "paper_initial_positions",
    "paper_scenario",
]

PAPER_D_STAR: Final[float] = SIDE
PAPER_MU: Final[float] = 0.1
PAPER_STEPS: Final[int] = 300
# Agent 1 starts 0.9 m from both neighbours: the paper's initial distance error of 0.1 m.
PAPER_INITIAL_DISTANCE: Final[float] = 0.9
# The paper's mismatch: agent 1 carries μ = 0.1 on both of its edges (1→2 as tail, 3→1 as head).
PAPER_MISMATCHES: Final[tuple[str, ...]] = ("1-2=0.1@1", "3-1=0.1@1")
# Default initial perturbation of a target shape for non-paper graphs (metres, uniform in a disc):
# small enough to stay in the basin of the (locally) stable target shape.
DEFAULT_PERTURBATION: Final[float] = 0.1

_MU_RE: Final[re.Pattern[str]] = re.compile(
    r"^\s*(\d+)\s*-\s*(\d+)\s*=\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(?:@\s*(\d+))?\s*$"
)


class ScenarioError(ValueError):
    """A scenario that cannot be run (bad distances, positions, lengths or mismatch specs)."""


class MismatchParseError(ScenarioError):
    """A malformed ``--mu TAIL-HEAD=VALUE[@AGENT]`` spec."""


@dataclass(frozen=True, slots=True)
class MismatchSpec:
    """μ on the edge tail → head (0-based) and the agent that carries it (None: the tail)."""

    tail: int
    head: int
    value: float
    carrier: int | None = None

    @classmethod
    def parse(cls, text: str) -> MismatchSpec:
        """Parse ``TAIL-HEAD=VALUE`` or ``TAIL-HEAD=VALUE@AGENT`` with 1-based agents."""
        m = _MU_RE.match(text)
        if m is None:
            raise MismatchParseError(
                f"malformed mismatch {text!r}: expected TAIL-HEAD=VALUE or"
                " TAIL-HEAD=VALUE@AGENT with 1-based agents, e.g. 1-2=0.1 or 3-1=0.1@1"
            )
        tail, head = int(m.group(1)), int(m.group(2))
        carrier = int(m.group(4)) if m.group(4) is not None else None
        if min(tail, head, carrier if carrier is not None else 1) < 1:
            raise MismatchParseError(f"mismatch {text!r}: agents are numbered from 1")
        value = float(m.group(3))
        if not math.isfinite(value):
            raise MismatchParseError(f"mismatch {text!r}: value must be finite")
        if carrier is not None and carrier not in (tail, head):
            raise MismatchParseError(
                f"mismatch {text!r}: carrier agent {carrier} is not an end of edge {tail}-{head}"
            )
        return cls(tail - 1, head - 1, value, None if carrier is None else carrier - 1)

    @property
    def label(self) -> str:
        """1-based text form."""
        at = "" if self.carrier is None else f"@{self.carrier + 1}"
        return f"{self.tail + 1}-{self.head + 1}={self.value:g}{at}"

    @property
    def carrier_role(self) -> Literal["tail", "head"]:
        """Which end of the edge holds the shifted desired distance."""
        return "head" if self.carrier == self.head else "tail"


def apply_mismatches(
    graph: FormationGraph, specs: Sequence[MismatchSpec | str]
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(d^tail, d^head) per edge from d* and the mismatch specs."""
    d_tail = list(graph.desired_distances)
    d_head = list(graph.desired_distances)
    touched: dict[int, str] = {}
    for raw in specs:
        spec = MismatchSpec.parse(raw) if isinstance(raw, str) else raw
        if max(spec.tail, spec.head) >= graph.n_agents:
            raise ScenarioError(
                f"mismatch {spec.label}: graph {graph.name!r} has agents 1..{graph.n_agents}"
            )
        try:
            k = graph.edge_index(spec.tail, spec.head)
        except GraphError as exc:
            raise ScenarioError(f"mismatch {spec.label}: {exc}") from None
        if k in touched:
            raise ScenarioError(
                f"mismatch {spec.label}: edge {graph.edges[k].label} already set by {touched[k]}"
            )
        touched[k] = spec.label
        if spec.carrier_role == "tail":
            d_tail[k] = graph.desired_distances[k] - spec.value
        else:
            d_head[k] = graph.desired_distances[k] + spec.value
    return tuple(d_tail), tuple(d_head)


def _as_points(a: npt.ArrayLike, n: int, what: str) -> tuple[tuple[float, float], ...]:
    """Validate an (n, 2) array of finite points and freeze it."""
    arr = np.asarray(a, dtype=float)
    if arr.shape != (n, 2) or not np.all(np.isfinite(arr)):
        raise ScenarioError(f"{what} must be {n} finite 2-D points, got shape {arr.shape}")
    return tuple((float(x), float(y)) for x, y in arr.tolist())


@dataclass(frozen=True)
class Scenario:
    """Everything a run needs; agents' private data is reachable per agent (``agent_law``)."""

    graph: FormationGraph
    gains: ControlGains
    d_tail: tuple[float, ...]
    d_head: tuple[float, ...]
    initial_positions: tuple[tuple[float, float], ...]
    initial_orientations: tuple[float, ...]
    steps: int = PAPER_STEPS
    estimator: bool = True
    mismatches: tuple[MismatchSpec, ...] = field(default=())
    name: str = "custom"

    def __post_init__(self) -> None:
        """Validate lengths, distances, initial state and run length."""
        n, m = self.graph.n_agents, self.graph.n_edges
        for what in ("d_tail", "d_head"):
            d = tuple(float(x) for x in getattr(self, what))
            if len(d) != m:
                raise ScenarioError(f"{what} needs {m} distances (one per edge), got {len(d)}")
            bad = [(self.graph.edges[k].label, x) for k, x in enumerate(d) if not x > 0.0]
            if bad or not all(math.isfinite(x) for x in d):
                raise ScenarioError(f"{what}: desired distances must be positive, got {bad}")
            object.__setattr__(self, what, d)
        object.__setattr__(
            self, "initial_positions", _as_points(self.initial_positions, n, "initial_positions")
        )
        theta = tuple(float(x) for x in self.initial_orientations)
        if len(theta) != n or not all(math.isfinite(x) for x in theta):
            raise ScenarioError(f"initial_orientations needs {n} finite angles, got {theta}")
        object.__setattr__(self, "initial_orientations", theta)
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 0:
            raise ScenarioError(f"steps must be a non-negative integer, got {self.steps!r}")
        object.__setattr__(self, "mismatches", tuple(self.mismatches))
        p = np.asarray(self.initial_positions)
        for k, e in enumerate(self.graph.edges):
            if float(np.linalg.norm(p[e.tail] - p[e.head])) < 1e-9:
                raise ScenarioError(f"edge {k} ({e.label}) starts with coincident agents")

    @property
    def mu(self) -> npt.NDArray[np.float64]:
        """μ_k = d_k^head − d_k^tail."""
        return np.asarray(self.d_head) - np.asarray(self.d_tail)

    @property
    def positions0(self) -> npt.NDArray[np.float64]:
        """Initial positions as an (n, 2) array."""
        return np.asarray(self.initial_positions, dtype=float)

    def desired_distances(self, i: int) -> dict[int, float]:
        """Agent i's own desired distance d_k^(i) on each of its edges."""
        out = {}
        for k in self.graph.incident_edges(i):
            e = self.graph.edges[k]
            out[k] = self.d_tail[k] if e.tail == i else self.d_head[k]
        return out

    def agent_law(self, i: int) -> AgentLaw:
        """Agent i's law: its edges, its own desired distances and the gains."""
        return AgentLaw.build(self.graph, i, self.desired_distances(i), self.gains)

    def with_changes(self, **changes: object) -> Scenario:
        """A validated copy with some fields replaced (e.g. steps, estimator, gains)."""
        return replace(self, **changes)  # type: ignore[arg-type]


def random_orientations(n: int, seed: int) -> tuple[float, ...]:
    """Seeded body orientations in [−π, π): robots do not share a frame."""
    rng = np.random.default_rng([seed, 0x0E1E])
    return tuple(float(x) for x in rng.uniform(-math.pi, math.pi, size=n))


def paper_initial_positions() -> npt.NDArray[np.float64]:
    """Agents 2, 3 at 0.8 m apart; agent 1 at 0.9 m from both (initial error 0.1 m)."""
    half = PAPER_D_STAR / 2.0
    apex = math.sqrt(PAPER_INITIAL_DISTANCE**2 - half**2)
    return np.array([[0.0, apex], [-half, 0.0], [half, 0.0]])


def _perturbed_target(graph: FormationGraph, amplitude: float, seed: int) -> npt.NDArray:
    """Target shape with each agent displaced uniformly in a disc of radius ``amplitude``."""
    rng = np.random.default_rng([seed, 0x9051])
    radius = amplitude * np.sqrt(rng.uniform(size=graph.n_agents))
    angle = rng.uniform(0.0, 2.0 * math.pi, size=graph.n_agents)
    return graph.positions + np.column_stack((radius * np.cos(angle), radius * np.sin(angle)))


def paper_scenario(
    *,
    seed: int = 0,
    steps: int = PAPER_STEPS,
    estimator: bool = True,
    gains: ControlGains | None = None,
) -> Scenario:
    """The paper's run: triangle, d* = 0.8, Ts = 0.1, 300 steps, agent 1 carries μ = 0.1."""
    return build_scenario(
        "triangle", PAPER_MISMATCHES, seed=seed, steps=steps, estimator=estimator, gains=gains
    ).with_changes(name="paper")


def build_scenario(
    graph: FormationGraph | str,
    mismatches: Sequence[MismatchSpec | str] | None = None,
    *,
    gains: ControlGains | None = None,
    steps: int = PAPER_STEPS,
    estimator: bool = True,
    seed: int = 0,
    initial_positions: npt.ArrayLike | None = None,
    perturbation: float = DEFAULT_PERTURBATION,
) -> Scenario:
    """Scenario on a graph or preset name; the triangle defaults to the paper's mismatch and start.

    ``mismatches=None`` means the paper's mismatch on the triangle and none elsewhere; pass
    ``()`` (or e.g. ``["1-2=0"]``) for a mismatch-free triangle. Without ``initial_positions``
    the triangle starts as in the paper and other graphs at a seeded perturbation of the target.
    """
    g = get_graph(graph, seed=seed) if isinstance(graph, str) else graph
    is_triangle = g.name == "triangle"
    if mismatches is None:
        mismatches = PAPER_MISMATCHES if is_triangle else ()
    specs = tuple(MismatchSpec.parse(s) if isinstance(s, str) else s for s in mismatches)
    d_tail, d_head = apply_mismatches(g, specs)
    if initial_positions is None:
        initial_positions = (
            paper_initial_positions() if is_triangle else _perturbed_target(g, perturbation, seed)
        )
    return Scenario(
        graph=g,
        gains=gains if gains is not None else ControlGains(),
        d_tail=d_tail,
        d_head=d_head,
        initial_positions=initial_positions,  # type: ignore[arg-type]
        initial_orientations=random_orientations(g.n_agents, seed),
        steps=steps,
        estimator=estimator,
        mismatches=specs,
        name=g.name,
    )

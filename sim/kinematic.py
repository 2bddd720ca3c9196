"""Kinematic world: single integrators p(t+1) = p(t) + Ts·R(θ_i)·u_i with u_i in the body frame.

Measurements are exact relative positions r_ij = R(θ_i)ᵀ (p_j − p_i) in each agent's own body
frame, optionally corrupted by seeded Gaussian noise and a constant range bias.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from protocol.control.graphs import FormationGraph
from protocol.control.law import AgentMeasurement, rotation

__all__ = ["KinematicWorld", "MeasurementNoise"]


@dataclass(frozen=True, slots=True)
class MeasurementNoise:
    """Per-coordinate Gaussian noise σ (m) and a range bias (m) along the line of sight.

    ``biased_agents`` limits the bias to some agents (0-based; None: every agent).
    """

    sigma: float = 0.0
    range_bias: float = 0.0
    biased_agents: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        """σ must be a non-negative finite number, the bias finite."""
        if not (math.isfinite(self.sigma) and self.sigma >= 0):
            raise ValueError(f"noise sigma must be >= 0, got {self.sigma!r}")
        if not math.isfinite(self.range_bias):
            raise ValueError(f"range bias must be finite, got {self.range_bias!r}")

    @property
    def active(self) -> bool:
        """Whether measurements are altered at all."""
        return self.sigma > 0 or self.range_bias != 0


class KinematicWorld:
    """Single-integrator agents with body frames fixed at their initial orientation."""

    name = "kinematic"

    def __init__(
        self,
        graph: FormationGraph,
        positions: npt.ArrayLike,
        orientations: Sequence[float],
        ts: float,
        *,
        noise: MeasurementNoise | None = None,
        seed: int = 0,
    ) -> None:
        """Place the agents; the noise generator is seeded so runs are reproducible."""
        self.graph = graph
        self.ts = float(ts)
        self._p = np.array(positions, dtype=float).reshape(graph.n_agents, 2)
        self._theta = np.array(orientations, dtype=float).reshape(graph.n_agents)
        self._rot = [rotation(float(th)) for th in self._theta]
        self.noise = noise or MeasurementNoise()
        self._rng = np.random.default_rng([seed, 0x4B1E])

    @property
    def n_agents(self) -> int:
        """Number of agents."""
        return self.graph.n_agents

    def positions(self) -> npt.NDArray[np.float64]:
        """World-frame positions (copy)."""
        return self._p.copy()

    def orientations(self) -> npt.NDArray[np.float64]:
        """Body orientations θ_i (copy)."""
        return self._theta.copy()

    def measure(
        self, each: Callable[[AgentMeasurement], None] | None = None
    ) -> list[AgentMeasurement]:
        """Each agent's view of its neighbours, in its own body frame (``each`` as it is ready)."""
        out = []
        for i in range(self.n_agents):
            rel = {}
            for j in self.graph.neighbours(i):
                r = self._rot[i].T @ (self._p[j] - self._p[i])
                rel[j] = self._corrupt(i, r) if self.noise.active else r
            out.append(AgentMeasurement.from_mapping(i, rel))
            if each is not None:
                each(out[-1])
        return out

    def _corrupt(self, i: int, r: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Add the range bias along r and Gaussian noise per coordinate."""
        nz = self.noise
        if nz.range_bias and (nz.biased_agents is None or i in nz.biased_agents):
            r = r * (1.0 + nz.range_bias / float(np.linalg.norm(r)))
        if nz.sigma:
            r = r + self._rng.normal(0.0, nz.sigma, size=2)
        return r

    def apply(self, commands: Sequence[npt.NDArray[np.float64]]) -> None:
        """Advance one sampling period with body-frame velocity commands."""
        if len(commands) != self.n_agents:
            raise ValueError(f"expected {self.n_agents} commands, got {len(commands)}")
        for i, u in enumerate(commands):
            self._p[i] += self.ts * (self._rot[i] @ np.asarray(u, dtype=float).reshape(2))

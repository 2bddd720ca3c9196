"""What a daemon tells whoever watches it, as small interfaces (the Rerun sink is one).

The agent and the world log through these protocols only; :class:`runtime.rerun_sink.RerunSink`
implements both, and a test or another viewer can stand in for it without Rerun.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Protocol

import numpy.typing as npt


class AgentObserver(Protocol):
    """Receives one agent's per-step figures (μ̂ keyed by ``TAIL-HEAD`` labels)."""

    @property
    def enabled(self) -> bool:
        """False when logging would be thrown away (skip building the figures)."""
        ...

    def log_agent(
        self,
        t: int,
        time_s: float,
        agent: int,
        *,
        mu_hat: Mapping[str, float] | None = None,
        mu_hat_plain: Mapping[str, float] | None = None,
        distance_error: Mapping[str, float] | None = None,
        noise_bits: float | None = None,
        latency_ms: float | None = None,
    ) -> None:
        """One agent step (agent 0-based)."""
        ...


class WorldObserver(Protocol):
    """Receives the world's state: robots, LIDAR returns, formation edges."""

    @property
    def enabled(self) -> bool:
        """False when logging would be thrown away."""
        ...

    def setup_world(self, n_robots: int) -> None:
        """Declare the robots once, before the first step."""
        ...

    def log_robots(self, t: int, time_s: float, positions: npt.ArrayLike, radius: float) -> None:
        """Every robot's position at step t."""
        ...

    def log_lidar(self, t: int, time_s: float, robot: int, points: npt.ArrayLike) -> None:
        """One robot's LIDAR returns at step t."""
        ...

    def log_edges(
        self,
        t: int,
        time_s: float,
        positions: npt.ArrayLike,
        edges: Sequence[tuple[int, int]],
        errors: Sequence[float],
    ) -> None:
        """The formation's edges at step t, with each one's distance error."""
        ...

"""Continuous-time single integrators driven by agents whose control steps take time.

The paper attributes its degradation at large N to the time encryption takes delaying velocity
updates. Model: ṗ_i = R(θ_i)·u_i exactly (u_i piecewise constant, so positions are integrated
in closed form between events and read out on a fine grid). Agent i samples its measurement at
t_s, its step takes τ (the computation time of that step), the new command takes effect at
t_s + τ and stays in force until the next result arrives, and the agent's next sample is at
max(t_s + Ts, t_s + τ): a busy agent cannot sample. Before its first result an agent stands.

A :class:`Stepper` returns (u_i, τ); where τ comes from is the stepper's business: the real
measured time of that very step, or a measured time replayed (see ``keylength``).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Final, Protocol

import numpy as np
import numpy.typing as npt

from protocol.control.law import AgentMeasurement, PlainAgentController, rotation
from protocol.control.scenario import Scenario

__all__ = [
    "DIVERGED_ERROR",
    "AsyncConfig",
    "AsyncTrace",
    "ConstantDelayStepper",
    "EncryptedStepper",
    "ReplayStepper",
    "Stepper",
    "simulate",
]

F64 = npt.NDArray[np.float64]

# A run whose |distance error| exceeds this (5× the paper's initial 0.2 m) has diverged; it is
# stopped there, which also keeps quantizers and plaintext bounds out of their refusal range.
DIVERGED_ERROR: Final[float] = 1.0
# Events closer than this are simultaneous (sample times are sums of floats).
_EPS: Final[float] = 1e-9


class Stepper(Protocol):
    """One agent's controller as the delay model sees it."""

    def step(self, measurement: AgentMeasurement) -> tuple[F64, float]:
        """(u_i in the body frame, τ in seconds) for the measurement sampled now."""
        ...


@dataclass(frozen=True)
class AsyncConfig:
    """Horizon, sampling period, output grid and divergence bound of one run."""

    horizon: float = 20.0
    ts: float = 0.1
    dt: float = 0.005
    diverge_error: float = DIVERGED_ERROR


@dataclass
class AsyncTrace:
    """Head-side distance errors on the grid (NaN after divergence) and every step's (t_s, τ)."""

    times: F64
    errors: F64  # (T, |E|)
    steps: list[list[tuple[float, float]]] = field(default_factory=list)
    diverged_at: float | None = None
    failure: str | None = None
    wall_seconds: float = 0.0

    @property
    def taus(self) -> list[float]:
        """Every τ of the run, all agents."""
        return [tau for agent in self.steps for _, tau in agent]


def _measure(scenario: Scenario, p: F64, rot: Sequence[F64], i: int) -> AgentMeasurement:
    """Agent i's exact body-frame view of its neighbours."""
    rel = {j: rot[i].T @ (p[j] - p[i]) for j in scenario.graph.neighbours(i)}
    return AgentMeasurement.from_mapping(i, rel)


def _edge_errors(scenario: Scenario, p: F64, d_head: F64) -> F64:
    """‖z_k‖ − d_k^head for every edge (the runner's head-side convention)."""
    z = scenario.graph.incidence.T @ p
    return np.linalg.norm(z, axis=1) - d_head


def simulate(
    scenario: Scenario,
    steppers: Sequence[Stepper],
    config: AsyncConfig | None = None,
    positions0: F64 | None = None,
) -> AsyncTrace:
    """Run the asynchronous closed loop over the horizon; stop at divergence or a refusal."""
    cfg = config or AsyncConfig()
    n = scenario.graph.n_agents
    if len(steppers) != n:
        raise ValueError(f"expected {n} steppers, got {len(steppers)}")
    started = time.perf_counter()
    rot = [rotation(float(th)) for th in scenario.initial_orientations]
    d_head = np.asarray(scenario.d_head, dtype=float)
    p = np.array(scenario.positions0 if positions0 is None else positions0, dtype=float)
    v = np.zeros((n, 2))  # world-frame velocities in force
    grid = np.arange(0.0, cfg.horizon + 0.5 * cfg.dt, cfg.dt)
    errors = np.full((len(grid), scenario.graph.n_edges), np.nan)
    trace = AsyncTrace(grid, errors, [[] for _ in range(n)])
    next_sample = [0.0] * n
    pending: list[tuple[float, F64] | None] = [None] * n
    t, k = 0.0, 0
    while k < len(grid):
        t_ev = min(q[0] if q is not None else s for q, s in zip(pending, next_sample, strict=True))
        # Read out the grid up to the next event (positions are linear in between).
        while k < len(grid) and grid[k] <= t_ev + _EPS:
            e = _edge_errors(scenario, p + (grid[k] - t) * v, d_head)
            if float(np.max(np.abs(e))) > cfg.diverge_error:
                trace.diverged_at = float(grid[k])
                trace.failure = f"|e| > {cfg.diverge_error} m"
                trace.wall_seconds = time.perf_counter() - started
                return trace
            errors[k] = e
            k += 1
        if k >= len(grid):
            break
        p = p + (t_ev - t) * v
        t = t_ev
        for i in range(n):
            q = pending[i]
            if q is not None and q[0] <= t + _EPS:
                v[i] = rot[i] @ q[1]
                pending[i] = None
        for i in range(n):
            if pending[i] is not None or next_sample[i] > t + _EPS:
                continue
            try:
                u, tau = steppers[i].step(_measure(scenario, p, rot, i))
            except ValueError as exc:  # a quantizer or plaintext bound refused: the loop failed
                trace.diverged_at = t
                trace.failure = f"agent {i + 1}: {type(exc).__name__}: {exc}"
                trace.wall_seconds = time.perf_counter() - started
                return trace
            u = np.asarray(u, dtype=float).reshape(2)
            trace.steps[i].append((t, float(tau)))
            if tau <= 0.0:
                v[i] = rot[i] @ u
            else:
                pending[i] = (t + tau, u)
            next_sample[i] = t + max(cfg.ts, tau)
    trace.wall_seconds = time.perf_counter() - started
    return trace


class ConstantDelayStepper:
    """Plaintext law with a fixed τ: the delay model without encryption (for sweeps)."""

    def __init__(self, scenario: Scenario, agent: int, tau: float) -> None:
        """Agent ``agent``'s plaintext controller and its constant step time."""
        self.controller = PlainAgentController(
            scenario.agent_law(agent), estimator=scenario.estimator
        )
        self.tau = float(tau)

    def step(self, measurement: AgentMeasurement) -> tuple[F64, float]:
        """u from the plaintext law, τ constant."""
        return self.controller.step(measurement), self.tau


class EncryptedStepper:
    """This project's encrypted step; τ = measured perf_counter time of prepare→evaluate→finish."""

    def __init__(self, agent: object) -> None:
        """Wrap an ``agent_client.encrypted.EncryptedAgent``."""
        from protocol.evaluate import evaluate_step

        self.agent = agent
        self._evaluate = evaluate_step

    def step(self, measurement: AgentMeasurement) -> tuple[F64, float]:
        """One real encrypted round trip, timed."""
        a = self.agent
        t0 = time.perf_counter()
        inputs, private = a.prepare(measurement)  # type: ignore[attr-defined]
        outputs = self._evaluate(a.ctx, a.eval_keys, inputs)  # type: ignore[attr-defined]
        u = a.finish(outputs, private)  # type: ignore[attr-defined]
        return u, time.perf_counter() - t0


class ReplayStepper:
    """Values from a real encrypted step; τ drawn (seeded) from measured whole-step times."""

    def __init__(
        self, values: EncryptedStepper, taus: Sequence[float], rng: np.random.Generator
    ) -> None:
        """``values`` computes u for real; its own time is discarded for one of ``taus``."""
        if not taus:
            raise ValueError("no measured step times to replay")
        self.values = values
        self.taus = np.asarray(taus, dtype=float)
        self.rng = rng

    def step(self, measurement: AgentMeasurement) -> tuple[F64, float]:
        """u computed now, τ resampled from the measurements."""
        u, _ = self.values.step(measurement)
        return u, float(self.taus[self.rng.integers(len(self.taus))])

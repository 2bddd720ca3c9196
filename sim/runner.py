"""Closed-loop runs: a world (kinematic or pymunk) and a formation controller, step by step.

A controller is anything with the FormationController shape; it receives, at each step t, one
AgentMeasurement per agent (agent i's own body-frame view) and returns one body-frame velocity per
agent. Implementations must keep per-agent state per agent (agent i's part only ever sees
measurement i). Timing: ``step(t, m(t))`` returns u(t) computed with μ̂(t) and advances the
estimators to μ̂(t+1); ``mu_hat()`` then reads μ̂(t+1).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from protocol.control.law import AgentMeasurement, PlainAgentController
from protocol.control.scenario import Scenario
from protocol.control.stability import check_scenario
from sim.kinematic import KinematicWorld, MeasurementNoise
from sim.lidar import LidarConfig
from sim.world import PymunkConfig, PymunkWorld

__all__ = [
    "AgentMeasurement",
    "FormationController",
    "PlainController",
    "RunResult",
    "World",
    "WorldName",
    "make_world",
    "run",
]

WorldName = Literal["kinematic", "pymunk"]


@runtime_checkable
class FormationController(Protocol):
    """What the runner needs from a controller (plain or encrypted)."""

    def step(self, t: int, measurements: Sequence[AgentMeasurement]) -> list[npt.NDArray]:
        """Body-frame velocity u_i(t) for each agent i, from measurements[i] only."""
        ...

    def mu_hat(self) -> dict[int, float]:
        """μ̂_k per estimating edge k (edge index → value), after the last step."""
        ...

    def metrics(self) -> dict[str, float | int]:
        """At least ``noise_bits_used_max`` (float) and ``decrypt_errors`` (int)."""
        ...


class World(Protocol):
    """A simulated plant: measures in body frames, integrates body-frame velocities."""

    name: str

    def positions(self) -> npt.NDArray[np.float64]:
        """World-frame positions (n, 2)."""
        ...

    def orientations(self) -> npt.NDArray[np.float64]:
        """Body orientations (n,)."""
        ...

    def measure(
        self, each: Callable[[AgentMeasurement], None] | None = None
    ) -> list[AgentMeasurement]:
        """Every agent's own measurement, in its body frame; ``each`` gets each one when ready."""
        ...

    def apply(self, commands: Sequence[npt.NDArray[np.float64]]) -> None:
        """Advance one sampling period."""
        ...


class PlainController:
    """Plaintext controller: one PlainAgentController per agent, each with its own ξ."""

    name = "plain"

    def __init__(self, scenario: Scenario) -> None:
        """Build every agent's law from the scenario (own distances, shared gains)."""
        self.scenario = scenario
        self.agents = tuple(
            PlainAgentController(scenario.agent_law(i), estimator=scenario.estimator)
            for i in range(scenario.graph.n_agents)
        )

    def step(self, t: int, measurements: Sequence[AgentMeasurement]) -> list[npt.NDArray]:
        """u_i(t) per agent; agent i's controller is handed measurements[i] only."""
        if len(measurements) != len(self.agents):
            raise ValueError(f"expected {len(self.agents)} measurements, got {len(measurements)}")
        return [a.step(m) for a, m in zip(self.agents, measurements, strict=True)]

    def mu_hat(self) -> dict[int, float]:
        """μ̂ of every edge, gathered from its estimating (tail) agent."""
        out: dict[int, float] = {}
        for a in self.agents:
            out.update(a.mu_hat())
        return dict(sorted(out.items()))

    def metrics(self) -> dict[str, float | int]:
        """No encryption: no noise budget used, no decryption errors."""
        return {"noise_bits_used_max": 0.0, "decrypt_errors": 0}


@dataclass(frozen=True)
class RunResult:
    """Traces (index t = 0..steps, velocities t = 0..steps−1) and a JSON-ready summary."""

    scenario: Scenario
    world: str
    controller: str
    positions: npt.NDArray[np.float64]  # (steps+1, n, 2), world frame
    orientations: npt.NDArray[np.float64]  # (steps+1, n)
    mu_hat: npt.NDArray[np.float64]  # (steps+1, |E|), μ̂(t) of each edge's tail
    distances: npt.NDArray[np.float64]  # (steps+1, |E|), ‖z_k‖
    distance_errors: npt.NDArray[np.float64]  # (steps+1, |E|), ‖z_k‖ − d_k^head
    centroid_velocity: npt.NDArray[np.float64]  # (steps, 2)
    commands: npt.NDArray[np.float64]  # (steps, n, 2), body frame
    summary: dict[str, Any] = field(default_factory=dict)

    @property
    def edge_labels(self) -> tuple[str, ...]:
        """1-based ``TAIL-HEAD`` labels, the columns of the edge traces."""
        return self.scenario.graph.edge_labels

    @property
    def centroid_speed(self) -> npt.NDArray[np.float64]:
        """‖centroid velocity‖ per step."""
        return np.linalg.norm(self.centroid_velocity, axis=1)


def make_world(
    scenario: Scenario,
    world: WorldName = "kinematic",
    seed: int = 0,
    *,
    noise: MeasurementNoise | None = None,
    lidar: LidarConfig | None = None,
    pymunk_config: PymunkConfig | None = None,
) -> KinematicWorld | PymunkWorld:
    """The scenario's initial state in the chosen world."""
    args = (scenario.graph, scenario.positions0, scenario.initial_orientations, scenario.gains.ts)
    if world == "kinematic":
        return KinematicWorld(*args, noise=noise, seed=seed)
    if world == "pymunk":
        return PymunkWorld(*args, config=pymunk_config, lidar=lidar, seed=seed)
    raise ValueError(f"unknown world {world!r} (kinematic or pymunk)")


def _edge_distances(scenario: Scenario, p: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """‖z_k‖ for every edge."""
    z = scenario.graph.incidence.T @ p
    return np.linalg.norm(z, axis=1)


def _mu_vector(controller: FormationController, n_edges: int) -> npt.NDArray[np.float64]:
    """μ̂ as a dense per-edge vector (edges without an estimate read 0)."""
    out = np.zeros(n_edges)
    for k, v in controller.mu_hat().items():
        out[k] = v
    return out


def run(
    scenario: Scenario,
    controller: FormationController | Literal["plain"] = "plain",
    world: WorldName = "kinematic",
    seed: int = 0,
    *,
    compare_with_plain: bool | None = None,
    noise: MeasurementNoise | None = None,
    lidar: LidarConfig | None = None,
    pymunk_config: PymunkConfig | None = None,
) -> RunResult:
    """Run ``scenario.steps`` sampling periods; gains are stability-checked first.

    For a non-plain controller the plain controller is also run in an identical world (same
    seed) and ``summary['mu_hat_max_abs_diff_vs_plain']`` is max_t,k |μ̂ − μ̂_plain|.
    """
    stability = check_scenario(scenario)
    ctrl: FormationController = PlainController(scenario) if controller == "plain" else controller
    name = getattr(ctrl, "name", type(ctrl).__name__)
    w = make_world(scenario, world, seed, noise=noise, lidar=lidar, pymunk_config=pymunk_config)
    n, m, steps = scenario.graph.n_agents, scenario.graph.n_edges, scenario.steps
    positions = np.zeros((steps + 1, n, 2))
    orientations = np.zeros((steps + 1, n))
    mu_hat = np.zeros((steps + 1, m))
    commands = np.zeros((steps, n, 2))
    positions[0], orientations[0] = w.positions(), w.orientations()
    mu_hat[0] = _mu_vector(ctrl, m)
    started = time.perf_counter()
    for t in range(steps):
        u = ctrl.step(t, w.measure())
        commands[t] = np.asarray(u, dtype=float).reshape(n, 2)
        w.apply(u)
        positions[t + 1], orientations[t + 1] = w.positions(), w.orientations()
        mu_hat[t + 1] = _mu_vector(ctrl, m)
    elapsed = time.perf_counter() - started
    distances = np.stack([_edge_distances(scenario, p) for p in positions])
    errors = distances - np.asarray(scenario.d_head)[None, :]
    centroid = positions.mean(axis=1)
    velocity = np.diff(centroid, axis=0) / scenario.gains.ts
    metrics = dict(ctrl.metrics())

    if compare_with_plain is None:
        compare_with_plain = name != "plain"
    diff: float | None = None
    if compare_with_plain:
        plain = run(
            scenario,
            "plain",
            world,
            seed,
            compare_with_plain=False,
            noise=noise,
            lidar=lidar,
            pymunk_config=pymunk_config,
        )
        diff = float(np.max(np.abs(mu_hat - plain.mu_hat)))

    labels = scenario.graph.edge_labels
    summary: dict[str, Any] = {
        "scenario": scenario.name,
        "graph": scenario.graph.name,
        "world": w.name,
        "controller": name,
        "seed": seed,
        "estimator": scenario.estimator,
        "steps": steps,
        "ts": scenario.gains.ts,
        "gains": {
            "c1": scenario.gains.c1,
            "c2": scenario.gains.c2,
            "kappa": scenario.gains.kappa,
            "ts": scenario.gains.ts,
        },
        "spectral_radius": stability.spectral_radius,
        "mismatch": {labels[k]: float(v) for k, v in enumerate(scenario.mu)},
        "mu_hat_final": {labels[k]: float(v) for k, v in enumerate(mu_hat[-1])},
        "mu_hat_max_abs_diff_vs_plain": diff,
        "final_distances": {labels[k]: float(v) for k, v in enumerate(distances[-1])},
        "distance_error_final_max": float(np.max(np.abs(errors[-1]))),
        "centroid_speed_final": float(np.linalg.norm(velocity[-1])) if steps else 0.0,
        "noise_bits_used_max": float(metrics.get("noise_bits_used_max", 0.0)),
        "decrypt_errors": int(metrics.get("decrypt_errors", 0)),
        "lidar_misses": int(getattr(w, "lidar_misses", 0)),
        "wall_time_s": elapsed,
        "step_time_ms": 1000.0 * elapsed / steps if steps else 0.0,
    }
    extra = {k: v for k, v in metrics.items() if k not in summary}
    if extra:
        summary["controller_metrics"] = extra
    for key, value in summary.items():
        if isinstance(value, float) and not math.isfinite(value):
            summary[key] = None
    return RunResult(
        scenario=scenario,
        world=w.name,
        controller=name,
        positions=positions,
        orientations=orientations,
        mu_hat=mu_hat,
        distances=distances,
        distance_errors=errors,
        centroid_velocity=velocity,
        commands=commands,
        summary=summary,
    )

"""pymunk world: holonomic disc robots (Nexus mecanum base) velocity-commanded in their body frame.

Each robot is a dynamic disc dragged by a kinematic "control body" through a PivotJoint and a
GearJoint, both with max_bias = 0 (pure velocity constraints: they never pull positions back) and
finite max_force (so contacts between robots stay physical). The control body's velocity is set to
R(θ_i)·u_i every sampling period, its angular velocity to 0, so robots keep their initial
(seeded, random) orientation unless a collision turns them. Measurements come from the LIDAR.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt
import pymunk

from protocol.control.graphs import FormationGraph
from protocol.control.law import AgentMeasurement, rotation
from sim.lidar import Lidar, LidarConfig

__all__ = ["PymunkConfig", "PymunkWorld"]

# Metres: the default slop (0.1) would let 0.15 m discs overlap by a large fraction.
COLLISION_SLOP: Final[float] = 1e-3


@dataclass(frozen=True, slots=True)
class PymunkConfig:
    """Robot and solver parameters (SI units)."""

    radius: float = 0.15
    mass: float = 10.0
    # 200 N on 10 kg reaches a 0.1 m/s command change in 5 ms, within the first substep.
    max_force: float = 200.0
    max_torque: float = 50.0
    substeps: int = 10
    iterations: int = 20
    friction: float = 0.5

    def __post_init__(self) -> None:
        """Physical parameters must be positive."""
        for name in ("radius", "mass", "max_force", "max_torque"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")
        if self.substeps < 1 or self.iterations < 1:
            raise ValueError("substeps and iterations must be >= 1")


class PymunkWorld:
    """Robots as discs in a pymunk Space, LIDAR-measured, body-frame velocity-commanded."""

    name = "pymunk"

    def __init__(
        self,
        graph: FormationGraph,
        positions: npt.ArrayLike,
        orientations: Sequence[float],
        ts: float,
        *,
        config: PymunkConfig | None = None,
        lidar: LidarConfig | None = None,
        seed: int = 0,
    ) -> None:
        """Build the space, one robot + control body per agent, and the LIDAR."""
        self.graph = graph
        self.ts = float(ts)
        self.config = cfg = config or PymunkConfig()
        self.lidar = Lidar(lidar, seed=seed)
        self.space = pymunk.Space()
        self.space.gravity = (0.0, 0.0)
        self.space.collision_slop = COLLISION_SLOP
        self.space.iterations = cfg.iterations
        p0 = np.asarray(positions, dtype=float).reshape(graph.n_agents, 2)
        self.robots: list[pymunk.Body] = []
        self.controls: list[pymunk.Body] = []
        self.filters: list[pymunk.ShapeFilter] = []
        self._index: dict[int, int] = {}
        self.lidar_misses = 0
        self._last: list[dict[int, npt.NDArray[np.float64]]] = [{} for _ in range(graph.n_agents)]
        moment = pymunk.moment_for_circle(cfg.mass, 0.0, cfg.radius)
        for i in range(graph.n_agents):
            body = pymunk.Body(cfg.mass, moment)
            body.position = (float(p0[i, 0]), float(p0[i, 1]))
            body.angle = float(orientations[i])
            shape = pymunk.Circle(body, cfg.radius)
            shape.friction = cfg.friction
            shape.elasticity = 0.0
            # Own group: the robot's LIDAR ignores its own disc but sees (and hits) the others.
            shape.filter = pymunk.ShapeFilter(group=i + 1)
            control = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
            control.position = body.position
            pivot = pymunk.PivotJoint(control, body, (0.0, 0.0), (0.0, 0.0))
            pivot.max_bias = 0.0
            pivot.max_force = cfg.max_force
            gear = pymunk.GearJoint(control, body, 0.0, 1.0)
            gear.max_bias = 0.0
            gear.max_force = cfg.max_torque
            self.space.add(body, shape, control, pivot, gear)
            self.robots.append(body)
            self.controls.append(control)
            self.filters.append(shape.filter)
            self._index[id(body)] = i

    @property
    def n_agents(self) -> int:
        """Number of robots."""
        return self.graph.n_agents

    def positions(self) -> npt.NDArray[np.float64]:
        """World-frame robot centres."""
        return np.array([[b.position[0], b.position[1]] for b in self.robots])

    def orientations(self) -> npt.NDArray[np.float64]:
        """Robot headings θ_i."""
        return np.array([b.angle for b in self.robots])

    def _identify(self, body: pymunk.Body) -> int:
        """Robot index of a body, −1 for anything else."""
        return self._index.get(id(body), -1)

    def measure(
        self, each: Callable[[AgentMeasurement], None] | None = None
    ) -> list[AgentMeasurement]:
        """LIDAR fixes of each robot's neighbours; a neighbour not seen keeps its last fix.

        ``each`` is called with every robot's measurement as soon as its scan is done (the sim
        process publishes it then: the first robot need not wait for the tenth robot's scan).
        """
        out = []
        for i, body in enumerate(self.robots):
            nbrs = self.graph.neighbours(i)
            scan = self.lidar.scan(self.space, body, self.filters[i], self._identify)
            fixes = self.lidar.locate(scan, self.config.radius, nbrs)
            rel = {}
            for j in nbrs:
                if j in fixes:
                    rel[j] = fixes[j].relative_position
                elif j in self._last[i]:
                    # Occluded this scan: hold the last fix rather than drop the edge.
                    self.lidar_misses += 1
                    rel[j] = self._last[i][j]
                else:
                    raise RuntimeError(f"robot {i + 1} cannot see neighbour {j + 1} at start")
            self._last[i] = rel
            out.append(AgentMeasurement.from_mapping(i, rel))
            if each is not None:
                each(out[-1])
        return out

    def apply(self, commands: Sequence[npt.NDArray[np.float64]]) -> None:
        """Drive each control body at R(θ_i)·u_i for one sampling period (substepped)."""
        if len(commands) != self.n_agents:
            raise ValueError(f"expected {self.n_agents} commands, got {len(commands)}")
        for body, control, u in zip(self.robots, self.controls, commands, strict=True):
            v = rotation(body.angle) @ np.asarray(u, dtype=float).reshape(2)
            control.velocity = (float(v[0]), float(v[1]))
            control.angular_velocity = 0.0
        dt = self.ts / self.config.substeps
        for _ in range(self.config.substeps):
            self.space.step(dt)

    def max_speed_error(self, commands: Sequence[npt.NDArray[np.float64]]) -> float:
        """Largest |v_robot − R(θ)u| right now (how well the joints track the commands)."""
        err = 0.0
        for body, u in zip(self.robots, commands, strict=True):
            v = rotation(body.angle) @ np.asarray(u, dtype=float).reshape(2)
            err = max(err, math.hypot(body.velocity[0] - v[0], body.velocity[1] - v[1]))
        return err

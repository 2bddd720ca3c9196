"""The simulator as its own process (the role Gazebo plays in the paper): world ⇄ zenoh sim link.

Every step t the sim publishes each robot's LIDAR-derived neighbour positions (robot's own body
frame) on ``heform-sim/FLEET/robot/I/measurement`` and applies the body-frame velocities the
agents send on ``heform-sim/FLEET/robot/I/command``; ``heform-sim/FLEET/status`` carries a
heartbeat each step and ``done=True`` at the end. This link stands for wires inside each robot;
it never touches the edge bus ``heform/**``.

Two clocks:

* lockstep: publish measurement t for every robot, advance only when every robot (that has not
  sent ``stop``) has sent command t. Deterministic: same seed, same commands → same trajectory.
  Measurement t is re-published every RESEND_PERIOD_S to robots that have not answered (an agent
  that subscribed late would otherwise deadlock the run), so an agent must answer a repeated
  measurement t with the same command and step its controller once per t. Puts use congestion
  control BLOCK: nothing is silently dropped.
* real time: advance every Ts of wall clock with each robot's latest command (zero-order hold;
  zero before the first one and once it is older than STALE_STEPS steps, as a motor driver's
  watchdog would). Never waits for anyone; puts use DROP so a congested link cannot stall it.

At the end the sim publishes ``SimStatus(done=True)`` every DONE_PERIOD_S until every robot has
acknowledged with a ``stop`` command or DONE_REPEATS times, writes the state file and returns.
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import numpy.typing as npt

from protocol.control.law import ControlGains, rotation
from protocol.control.scenario import PAPER_STEPS, Scenario, build_scenario
from protocol.sim_messages import (
    DEFAULT_FLEET,
    Command,
    Measurement,
    SimMessageError,
    SimStatus,
    check_fleet,
    command_wildcard,
    decode_as,
    encode,
    measurement_key,
    robot_from_key,
    status_key,
)
from sim.lidar import Lidar
from sim.runner import WorldName, make_world
from sim.world import PymunkWorld

if TYPE_CHECKING:
    import zenoh

    from runtime.observer import WorldObserver
    from runtime.zenoh_config import ZenohOptions

__all__ = [
    "CommandBoard",
    "SimConfig",
    "SimProcess",
    "SimResult",
    "state_summary",
]

log = logging.getLogger("heform.sim")

DEFAULT_DURATION_S: Final[float] = PAPER_STEPS * 0.1
RESEND_PERIOD_S: Final[float] = 0.5
# Lockstep: say which robots the sim is waiting for this often.
WAIT_REPORT_PERIOD_S: Final[float] = 5.0
# Granularity of every wait: how fast SIGINT/SIGTERM (the stop event) is noticed at worst.
POLL_S: Final[float] = 0.05
STALE_STEPS: Final[int] = 10
DONE_PERIOD_S: Final[float] = 0.1
DONE_REPEATS: Final[int] = 20
#: per-step traces kept in the state file (an hour at 10 Hz; longer runs keep the first hour)
TRACE_MAX_STEPS: Final[int] = 36_000
# Real time: if the sim falls this many periods behind, restart the schedule instead of bursting.
MAX_LAG_PERIODS: Final[int] = 5
# Seed offset of the visualisation LIDAR: its noise must not consume the world's random stream.
VIS_LIDAR_SEED_OFFSET: Final[int] = 0x5EE
VIS_MAX_RAYS: Final[int] = 90


@dataclass(frozen=True, slots=True)
class SimConfig:
    """What ``heform sim`` runs: fleet, scenario choice, world, clock and run length."""

    fleet: str = DEFAULT_FLEET
    graph: str = "triangle"
    mu: tuple[str, ...] | None = None
    world: WorldName = "pymunk"
    lockstep: bool = False
    duration_s: float = DEFAULT_DURATION_S
    ts: float = 0.1
    seed: int = 0

    def __post_init__(self) -> None:
        """Fleet name, positive finite Ts and duration."""
        check_fleet(self.fleet)
        if not (math.isfinite(self.ts) and self.ts > 0):
            raise ValueError(f"ts must be a positive number of seconds, got {self.ts!r}")
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(
                f"duration must be a positive number of seconds, got {self.duration_s!r}"
            )

    @property
    def steps(self) -> int:
        """Sampling periods in the run (duration / Ts, rounded, at least 1)."""
        return max(1, round(self.duration_s / self.ts))

    def scenario(self) -> Scenario:
        """The scenario the world is built from (initial state, head-side distances)."""
        s = build_scenario(
            self.graph,
            None if self.mu is None else list(self.mu),
            gains=ControlGains(ts=self.ts),
            steps=self.steps,
            seed=self.seed,
        )
        return s.with_changes(name="paper") if self.graph == "triangle" and self.mu is None else s


@dataclass
class CommandBoard:
    """Latest command of each robot, fed by the zenoh callback thread, read by the sim loop."""

    n_robots: int
    latest: list[Command | None] = field(default_factory=list)
    stopped: set[int] = field(default_factory=set)
    received: int = 0
    rejected: int = 0
    _cond: threading.Condition = field(default_factory=threading.Condition)

    def __post_init__(self) -> None:
        """One empty slot per robot."""
        self.latest = [None] * self.n_robots

    def offer(self, key: str, payload: bytes) -> Command | None:
        """Accept a command payload from ``key`` (None and a rejection count if invalid)."""
        try:
            robot = robot_from_key(key)
            cmd = decode_as(payload, Command)
            if cmd.robot != robot or robot >= self.n_robots:
                raise SimMessageError(f"command for robot {cmd.robot} on key {key!r}")
        except (SimMessageError, ValueError) as exc:
            with self._cond:
                self.rejected += 1
                first = self.rejected == 1
            if first:  # one line is enough: a broken agent would flood the log
                log.warning("rejected command on %s: %s (further rejections counted)", key, exc)
            return None
        with self._cond:
            self.received += 1
            prev = self.latest[robot]
            if prev is not None and cmd.t < prev.t:
                return None  # a late duplicate of an older step: never replaces a newer command
            self.latest[robot] = cmd
            if cmd.status == "stop":
                self.stopped.add(robot)
            else:  # a restarted agent rejoins
                self.stopped.discard(robot)
            self._cond.notify_all()
        return cmd

    def missing(self, t: int) -> list[int]:
        """Robots (0-based) that neither sent command t nor stopped."""
        with self._cond:
            return self._missing(t)

    def _missing(self, t: int) -> list[int]:
        """missing() with the lock held."""
        return [
            i for i, c in enumerate(self.latest) if i not in self.stopped and (c is None or c.t < t)
        ]

    def wait_for(self, t: int, timeout: float) -> list[int]:
        """Wait up to ``timeout`` s until every robot has answered step t; returns the missing."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                missing = self._missing(t)
                left = deadline - time.monotonic()
                if not missing or left <= 0:
                    return missing
                self._cond.wait(left)

    def wake(self) -> None:
        """Wake a waiting sim loop (e.g. on a stop signal)."""
        with self._cond:
            self._cond.notify_all()

    def velocities(self, t: int, *, lockstep: bool) -> tuple[list[npt.NDArray], list[int]]:
        """Body-frame velocity of each robot for step t, and the robots without a fresh command."""
        out: list[npt.NDArray] = []
        held: list[int] = []
        with self._cond:
            for i, c in enumerate(self.latest):
                if c is None or c.t != t:
                    held.append(i)
                # Lockstep applies only command t; real time holds the last one until stale.
                max_age = 0 if lockstep else STALE_STEPS
                usable = (
                    c is not None
                    and c.status == "ok"
                    and i not in self.stopped
                    and 0 <= t - c.t <= max_age
                )
                out.append(np.array([c.vx, c.vy]) if usable and c is not None else np.zeros(2))
        return out, held

    def all_stopped(self) -> bool:
        """Every robot has sent ``stop`` (the acknowledgement of the end of the run)."""
        with self._cond:
            return len(self.stopped) == self.n_robots


@dataclass
class SimResult:
    """What a run ended with: the state summary and how it ended."""

    state: dict[str, Any]
    completed: bool
    interrupted: bool


def _distances(scenario: Scenario, p: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """‖z_k‖ per edge."""
    return np.linalg.norm(scenario.graph.incidence.T @ p, axis=1)


def state_summary(
    scenario: Scenario,
    config: SimConfig,
    positions: npt.NDArray[np.float64],
    orientations: npt.NDArray[np.float64],
    previous: npt.NDArray[np.float64],
    steps_done: int,
    extra: dict[str, Any],
) -> dict[str, Any]:
    """JSON-ready final state: positions, per-edge distances and head-side errors (1-based)."""
    labels = scenario.graph.edge_labels
    d = _distances(scenario, positions)
    err = d - np.asarray(scenario.d_head)
    speed = float(np.linalg.norm(positions.mean(axis=0) - previous.mean(axis=0)) / config.ts)
    return {
        "fleet": config.fleet,
        "world": config.world,
        "graph": scenario.graph.name,
        "seed": config.seed,
        "lockstep": config.lockstep,
        "ts": config.ts,
        "steps": steps_done,
        "steps_planned": config.steps,
        "time_s": steps_done * config.ts,
        "edges": list(labels),
        "final_positions": positions.tolist(),
        "final_orientations": orientations.tolist(),
        "final_distances": {labels[k]: float(v) for k, v in enumerate(d)},
        "distance_errors": {labels[k]: float(v) for k, v in enumerate(err)},
        "distance_error_final_max": float(np.max(np.abs(err))),
        "centroid_speed_final": speed if steps_done else 0.0,
        **extra,
    }


class SimProcess:
    """One simulation run on a zenoh session; ``run()`` blocks until done or stopped."""

    def __init__(
        self,
        config: SimConfig,
        zenoh_options: ZenohOptions,
        *,
        rerun: WorldObserver | None = None,
        stop: threading.Event | None = None,
    ) -> None:
        """Build the scenario and world; the session opens in run()."""
        self.config = config
        self.zenoh_options = zenoh_options
        self.rerun = rerun
        self.stop = stop or threading.Event()
        self.scenario = config.scenario()
        self.world = make_world(self.scenario, config.world, config.seed)
        self.n = self.scenario.graph.n_agents
        self.board = CommandBoard(self.n)
        self.held_steps = [0] * self.n
        self.overruns = 0
        # Head-side distance error of every edge at every step (bounded: TRACE_MAX_STEPS).
        self.error_trace: list[list[float]] = []
        self._vis_lidar: Lidar | None = None
        self.attach_rerun(rerun)

    def attach_rerun(self, sink: WorldObserver | None) -> None:
        """Log the world to ``sink`` (None or a disabled sink: log nothing)."""
        self.rerun = sink
        self._vis_lidar = None
        if sink is None or not sink.enabled:
            return
        sink.setup_world(self.n)
        if not isinstance(self.world, PymunkWorld):
            return
        cfg = self.world.lidar.config
        # A coarser copy of the world's LIDAR: same sensor, its own random stream.
        vis = type(cfg)(
            n_rays=min(cfg.n_rays, VIS_MAX_RAYS),
            max_range=cfg.max_range,
            min_range=cfg.min_range,
            sigma=cfg.sigma,
            bias=cfg.bias,
        )
        self._vis_lidar = Lidar(vis, seed=self.config.seed + VIS_LIDAR_SEED_OFFSET)

    def request_stop(self) -> None:
        """Ask the loop to end soon (signal-handler safe: sets an event, notifies a condition)."""
        self.stop.set()
        self.board.wake()

    # ---- zenoh ----------------------------------------------------------------------------------

    def _on_command(self, sample: zenoh.Sample) -> None:
        """Subscriber callback (zenoh thread): file the command."""
        self.board.offer(str(sample.key_expr), sample.payload.to_bytes())

    def _publish_measurements(
        self,
        pubs: Sequence[zenoh.Publisher],
        t: int,
        measurements: Sequence[Any],
        robots: Sequence[int] | None = None,
    ) -> None:
        """Put measurement t of the given robots (all by default)."""
        for i in range(self.n) if robots is None else robots:
            self._publish_one(pubs, t, measurements[i])

    def _publish_one(self, pubs: Sequence[zenoh.Publisher], t: int, measurement: Any) -> None:
        """Put measurement t of one robot."""
        msg = Measurement.from_agent_measurement(measurement, t, t * self.config.ts)
        pubs[measurement.agent].put(encode(msg))

    def _status(self, t: int, *, done: bool) -> bytes:
        """Encoded SimStatus at step t."""
        return encode(
            SimStatus(
                t=t,
                time_s=t * self.config.ts,
                done=done,
                lockstep=self.config.lockstep,
                n_robots=self.n,
            )
        )

    # ---- rerun ----------------------------------------------------------------------------------

    def _trace_errors(self) -> None:
        """Append this step's head-side distance errors (true distance − d*_head) per edge."""
        if len(self.error_trace) < TRACE_MAX_STEPS:
            err = _distances(self.scenario, self.world.positions()) - np.asarray(
                self.scenario.d_head
            )
            self.error_trace.append([float(v) for v in err])

    def _log_world(self, t: int, measurements: Sequence[Any] | None) -> None:
        """World entities at step t: robots, trails, edges by error, LIDAR returns."""
        sink = self.rerun
        if sink is None or not sink.enabled:
            return
        time_s = t * self.config.ts
        p = self.world.positions()
        radius = self.world.config.radius if isinstance(self.world, PymunkWorld) else 0.15
        sink.log_robots(t, time_s, p, radius)
        g = self.scenario.graph
        err = _distances(self.scenario, p) - np.asarray(self.scenario.d_head)
        sink.log_edges(t, time_s, p, [(e.tail, e.head) for e in g.edges], err.tolist())
        if self._vis_lidar is not None and isinstance(self.world, PymunkWorld):
            w = self.world
            for i, body in enumerate(w.robots):
                scan = self._vis_lidar.scan(w.space, body, w.filters[i], w._identify)
                ok = ~np.isnan(scan.ranges)
                ang = scan.bearings[ok] + body.angle
                r = scan.ranges[ok]
                pts = p[i] + np.column_stack((r * np.cos(ang), r * np.sin(ang)))
                sink.log_lidar(t, time_s, i, pts)
        elif measurements is not None:
            # Kinematic world: no rays, show each robot's measured neighbour positions instead.
            theta = self.world.orientations()
            for i, m in enumerate(measurements):
                rel = np.array([m.relative[j] for j in sorted(m.relative)]).reshape(-1, 2)
                sink.log_lidar(t, time_s, i, p[i] + rel @ rotation(float(theta[i])).T)

    # ---- the loop -------------------------------------------------------------------------------

    def _wait_lockstep(self, pubs: Sequence[zenoh.Publisher], t: int, meas: Sequence[Any]) -> bool:
        """Block until every robot answered step t (re-sending to laggards); False if stopped."""
        last_send = last_report = started = time.monotonic()
        while not self.stop.is_set():
            missing = self.board.wait_for(t, POLL_S)
            if not missing:
                return True
            now = time.monotonic()
            if now - last_send >= RESEND_PERIOD_S:
                self._publish_measurements(pubs, t, meas, missing)
                last_send = now
            if now - last_report >= WAIT_REPORT_PERIOD_S:
                log.info(
                    "step %d: waiting %.0f s for robot(s) %s",
                    t,
                    now - started,
                    ", ".join(str(i + 1) for i in missing),
                )
                last_report = now
        return False

    def _wait_real_time(self, deadline: float) -> float:
        """Sleep until the wall-clock deadline (or stop); returns the next period's deadline."""
        while not self.stop.is_set():
            left = deadline - time.monotonic()
            if left <= 0:
                break
            self.stop.wait(min(left, POLL_S))
        now = time.monotonic()
        if now - deadline > MAX_LAG_PERIODS * self.config.ts:
            self.overruns += 1
            return now + self.config.ts
        return deadline + self.config.ts

    def _announce_done(self, status_pub: zenoh.Publisher, t: int) -> bool:
        """Publish done until every robot acknowledged (stop) or DONE_REPEATS times."""
        payload = self._status(t, done=True)
        for _ in range(DONE_REPEATS):
            status_pub.put(payload)
            deadline = time.monotonic() + DONE_PERIOD_S
            while time.monotonic() < deadline:
                if self.board.all_stopped():
                    return True
                time.sleep(min(POLL_S, max(0.0, deadline - time.monotonic())))
        return self.board.all_stopped()

    def run(self) -> SimResult:
        """Run the configured number of steps (or until stopped); returns the final state."""
        import zenoh

        from runtime.zenoh_config import open_session

        cfg = self.config
        cc = zenoh.CongestionControl.BLOCK if cfg.lockstep else zenoh.CongestionControl.DROP
        steps = cfg.steps
        t = 0
        previous = self.world.positions()
        started = time.monotonic()
        with open_session(self.zenoh_options, stop=self.stop) as session:
            pubs = [
                session.declare_publisher(
                    measurement_key(cfg.fleet, i), congestion_control=cc, express=True
                )
                for i in range(self.n)
            ]
            # Heartbeats follow the clock's congestion policy; the final "done" always blocks.
            heartbeat_pub = session.declare_publisher(
                status_key(cfg.fleet), congestion_control=cc, express=True
            )
            status_pub = session.declare_publisher(
                status_key(cfg.fleet), congestion_control=zenoh.CongestionControl.BLOCK
            )
            with session.declare_subscriber(command_wildcard(cfg.fleet), self._on_command):
                log.info(
                    "fleet %s: %d robots, %s world, %s, %d steps of %g s; keys %s",
                    cfg.fleet,
                    self.n,
                    cfg.world,
                    "lockstep" if cfg.lockstep else "real time",
                    steps,
                    cfg.ts,
                    measurement_key(cfg.fleet, 0).replace("/robot/0/", "/robot/*/"),
                )
                deadline = time.monotonic() + cfg.ts
                while t < steps and not self.stop.is_set():
                    # Each robot's measurement goes out as soon as its own scan is done.
                    meas = self.world.measure(lambda m, t=t: self._publish_one(pubs, t, m))
                    heartbeat_pub.put(self._status(t, done=False))
                    self._log_world(t, meas)
                    self._trace_errors()
                    if cfg.lockstep:
                        if not self._wait_lockstep(pubs, t, meas):
                            break
                    else:
                        deadline = self._wait_real_time(deadline)
                        if self.stop.is_set():
                            break
                    u, held = self.board.velocities(t, lockstep=cfg.lockstep)
                    for i in held:
                        self.held_steps[i] += 1
                    previous = self.world.positions()
                    self.world.apply(u)
                    t += 1
                self._log_world(t, None)
                self._trace_errors()
                acknowledged = self._announce_done(status_pub, t)
                for p in (*pubs, heartbeat_pub, status_pub):
                    p.undeclare()
        completed = t >= steps
        extra = {
            "completed": completed,
            "acknowledged": acknowledged,
            "commands_received": self.board.received,
            "commands_rejected": self.board.rejected,
            "held_steps": {str(i + 1): n for i, n in enumerate(self.held_steps)},
            "stopped_robots": sorted(i + 1 for i in self.board.stopped),
            "lidar_misses": int(getattr(self.world, "lidar_misses", 0)),
            "overruns": self.overruns,
            "wall_time_s": time.monotonic() - started,
            "cpu_s": round(time.process_time(), 3),  # this process, every thread
            # one row per step t = 0…steps (the last after the final command), edges in order
            "distance_error_trace": self.error_trace,
        }
        state = state_summary(
            self.scenario,
            cfg,
            self.world.positions(),
            self.world.orientations(),
            previous,
            t,
            extra,
        )
        return SimResult(
            state, completed=completed, interrupted=self.stop.is_set() and not completed
        )


def write_state(path: Path, state: dict[str, Any]) -> None:
    """Write the state JSON atomically (a reader never sees half a file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(state, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)

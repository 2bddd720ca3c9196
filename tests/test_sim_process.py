"""``heform sim`` as a real process on a real zenoh router, driven by a test-side fake agent."""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
import pytest
import zenoh

from protocol.sim_messages import (
    Command,
    Measurement,
    SimStatus,
    command_key,
    decode,
    encode,
    measurement_wildcard,
    status_key,
)
from runtime.rerun_sink import RECORDING_ID_ENV
from runtime.zenoh_config import ZenohOptions, build_config
from sim.process import SimConfig
from sim.runner import PlainController, run

REPO: Final[Path] = Path(__file__).resolve().parents[1]
# Every wait in these tests is bounded by this (a hung sim fails instead of hanging CI).
TIMEOUT_S: Final[float] = 60.0
Policy = Callable[[Measurement], tuple[float, float]]


@pytest.fixture(scope="module")
def router(inproc_router: str) -> str:
    """This module's routers live in the test process (conftest.inproc_router)."""
    return inproc_router


def zero_policy(_m: Measurement) -> tuple[float, float]:
    """Stand still."""
    return (0.0, 0.0)


def proportional_policy(m: Measurement, d: float = 0.8, k: float = 0.5) -> tuple[float, float]:
    """Move along each neighbour's line of sight in proportion to the range error."""
    u = np.zeros(2)
    for n in m.neighbours:
        r = np.array([n.x, n.y])
        rng = float(np.linalg.norm(r))
        u += k * (rng - d) * r / rng
    return (float(u[0]), float(u[1]))


@dataclass
class FakeAgent:
    """Answers the sim's measurements for ``robots``; records what arrived and what it sent when.

    Like a real agent it answers a repeated measurement t with its cached command t, and it
    acknowledges ``SimStatus(done=True)`` with a ``stop`` command per robot.
    """

    endpoint: str
    fleet: str
    robots: tuple[int, ...]
    policy: Policy = zero_policy
    delay: dict[tuple[int, int], float] = field(default_factory=dict)
    arrived: dict[tuple[int, int], float] = field(default_factory=dict)
    sent: dict[tuple[int, int], float] = field(default_factory=dict)
    statuses: list[SimStatus] = field(default_factory=list)
    cache: dict[tuple[int, int], Command] = field(default_factory=dict)
    done: threading.Event = field(default_factory=threading.Event)
    _inbox: queue.Queue[Measurement | SimStatus | None] = field(default_factory=queue.Queue)
    _cond: threading.Condition = field(default_factory=threading.Condition)

    def __enter__(self) -> FakeAgent:
        """Open the client session, subscribe, start the worker."""
        options = ZenohOptions(connect=(self.endpoint,))
        self._session = zenoh.open(build_config(options, mode="client"))
        self._subs = [
            self._session.declare_subscriber(measurement_wildcard(self.fleet), self._on_sample),
            self._session.declare_subscriber(status_key(self.fleet), self._on_sample),
        ]
        self._worker = threading.Thread(target=self._work, daemon=True)
        self._worker.start()
        return self

    def __exit__(self, *exc: object) -> None:
        """Stop the worker, close the session."""
        self._inbox.put(None)
        self._worker.join(TIMEOUT_S)
        for s in self._subs:
            s.undeclare()
        self._session.close()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh callback: hand over to the worker (never publish from a callback)."""
        self._inbox.put(decode(sample.payload.to_bytes()))  # type: ignore[arg-type]

    def _put(self, cmd: Command) -> None:
        """Publish a command with BLOCK (lockstep must not lose it)."""
        self._session.put(
            command_key(self.fleet, cmd.robot),
            encode(cmd),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )

    def _work(self) -> None:
        """Answer measurements, acknowledge the end."""
        while (msg := self._inbox.get()) is not None:
            now = time.monotonic()
            if isinstance(msg, SimStatus):
                with self._cond:
                    self.statuses.append(msg)
                if msg.done:
                    for r in self.robots:
                        self._put(Command(robot=r, t=msg.t, status="stop"))
                    self.done.set()
                continue
            key = (msg.robot, msg.t)
            if msg.robot not in self.robots:
                continue
            with self._cond:
                self.arrived.setdefault(key, now)
                self._cond.notify_all()
            if key in self.cache:  # a re-sent measurement: same answer, controller not stepped
                self._put(self.cache[key])
                continue
            if key in self.delay:
                time.sleep(self.delay[key])
            vx, vy = self.policy(msg)
            cmd = Command(robot=msg.robot, t=msg.t, vx=vx, vy=vy)
            self.cache[key] = cmd
            self.sent[key] = time.monotonic()
            self._put(cmd)

    def wait_step(self, t: int, timeout: float = TIMEOUT_S) -> None:
        """Wait until some measurement of step >= t has arrived."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not any(k[1] >= t for k in self.arrived):
                left = deadline - time.monotonic()
                assert left > 0, f"no measurement of step {t} within {timeout} s"
                self._cond.wait(left)


def start_sim(
    endpoint: str,
    fleet: str,
    *extra: str,
    state: Path | None = None,
    env: dict[str, str] | None = None,
) -> subprocess.Popen:
    """``python -m heform sim`` connected to the test router, rerun off unless ``extra`` says."""
    argv = [sys.executable, "-m", "heform", "sim", "--fleet", fleet, "--connect", endpoint]
    argv += ["--rerun", "off", *extra]  # a later --rerun in extra wins
    if state is not None:
        argv += ["--state-out", str(state)]
    env = {**os.environ, **(env or {}), "PYTHONPATH": str(REPO)}
    return subprocess.Popen(
        argv, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def finish(proc: subprocess.Popen, timeout: float = TIMEOUT_S) -> tuple[int, str, str]:
    """Wait for the sim (killing it on timeout) and return (code, stdout, stderr)."""
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"sim did not finish in {timeout} s; stderr:\n{err}")
    return proc.returncode, out, err


def lockstep_run(
    router: str, tmp_path: Path, name: str, policy: Policy, *extra: str, **agent_kw: Any
) -> tuple[dict[str, Any], FakeAgent]:
    """One lockstep run with a fake agent for all 3 robots; returns (state, agent)."""
    fleet = f"t{uuid.uuid4().hex[:8]}"
    state = tmp_path / f"{name}.json"
    with FakeAgent(router, fleet, (0, 1, 2), policy, **agent_kw) as agent:
        proc = start_sim(router, fleet, "--lockstep", *extra, state=state)
        code, _out, err = finish(proc)
        assert code == 0, err
        assert agent.done.wait(TIMEOUT_S)
    return json.loads(state.read_text()), agent


def test_lockstep_advances_only_on_every_command(router: str, tmp_path: Path) -> None:
    """Measurement t+1 never leaves before every robot's command t, even when one is slow."""
    state, agent = lockstep_run(
        router, tmp_path, "slow", proportional_policy, "--duration", "1.0", delay={(1, 3): 0.3}
    )
    steps = 10
    assert state["steps"] == steps and state["completed"] and state["acknowledged"]
    assert {k[1] for k in agent.arrived} == set(range(steps))
    for t in range(1, steps):
        first_arrival = min(agent.arrived[(r, t)] for r in range(3))
        last_sent = max(agent.sent[(r, t - 1)] for r in range(3))
        assert first_arrival >= last_sent, f"step {t} published before all commands {t - 1}"
    assert agent.arrived[(0, 4)] - agent.arrived[(0, 3)] >= 0.3
    assert all(s.lockstep and s.n_robots == 3 for s in agent.statuses)
    assert agent.statuses[-1].done and agent.statuses[-1].t == steps
    assert state["held_steps"] == {"1": 0, "2": 0, "3": 0}


def test_lockstep_is_deterministic_and_matches_in_process_run(router: str, tmp_path: Path) -> None:
    """Same seed → same state file; and the same trajectory as sim.runner.run in-process."""
    config = SimConfig(lockstep=True, duration_s=3.0, seed=7)
    scenario = config.scenario()
    results = []
    for name in ("a", "b"):
        plain = PlainController(scenario)

        def policy(m: Measurement, plain: PlainController = plain) -> tuple[float, float]:
            """The plaintext law of robot m.robot, stepped once per t."""
            u = plain.agents[m.robot].step(m.to_agent_measurement())
            return (float(u[0]), float(u[1]))

        state, _ = lockstep_run(router, tmp_path, name, policy, "--duration", "3.0", "--seed", "7")
        results.append(state)
    # Fleet names differ by design; timing, CPU and re-send counts are not the trajectory.
    varying = {"fleet", "wall_time_s", "commands_received", "cpu_s"}
    a, b = ({k: v for k, v in s.items() if k not in varying} for s in results)
    assert a == b
    reference = run(scenario, "plain", "pymunk", 7)
    assert a["steps"] == scenario.steps == 30
    np.testing.assert_array_equal(np.array(a["final_positions"]), reference.positions[-1])
    assert a["final_distances"] == reference.summary["final_distances"]


def test_state_out_content(router: str, tmp_path: Path) -> None:
    """The state file: positions, per-edge distances and head-side errors, speed, steps."""
    state, _ = lockstep_run(
        router, tmp_path, "content", zero_policy, "--duration", "0.5", "--world", "kinematic"
    )
    scenario = SimConfig(world="kinematic").scenario()
    assert state["steps"] == 5 and state["time_s"] == pytest.approx(0.5)
    assert state["edges"] == ["1-2", "2-3", "3-1"]
    np.testing.assert_allclose(state["final_positions"], scenario.positions0, atol=0)
    p = scenario.positions0
    for k, e in enumerate(scenario.graph.edges):
        d = float(np.linalg.norm(p[e.tail] - p[e.head]))
        assert state["final_distances"][e.label] == pytest.approx(d, abs=1e-12)
        assert state["distance_errors"][e.label] == pytest.approx(d - scenario.d_head[k], abs=1e-12)
    assert state["centroid_speed_final"] == 0.0
    assert state["world"] == "kinematic" and state["lockstep"] is True
    assert state["commands_rejected"] == 0 and state["commands_received"] >= 15


def test_real_time_advances_without_silent_robot(router: str, tmp_path: Path) -> None:
    """Real time: steps follow the wall clock; a robot that never answers is held, not awaited."""
    fleet = f"t{uuid.uuid4().hex[:8]}"
    state_file = tmp_path / "rt.json"
    with FakeAgent(router, fleet, (0, 1), proportional_policy) as agent:
        proc = start_sim(router, fleet, "--duration", "2.0", state=state_file)
        code, _out, err = finish(proc)
        assert code == 0, err
    state = json.loads(state_file.read_text())
    assert state["steps"] == 20 and state["completed"] and not state["lockstep"]
    assert state["held_steps"]["3"] == 20  # never answered
    assert state["held_steps"]["1"] <= 10  # mostly answered within the period (CI load aside)
    # Not faster than the wall clock (a slow host only stretches it; the held count above says
    # the silent robot was not waited for).
    span = agent.arrived[(0, 19)] - agent.arrived[(0, 0)]
    assert span >= 1.9 * 0.75, span
    p0 = SimConfig().scenario().positions0
    final = np.array(state["final_positions"])
    np.testing.assert_allclose(final[2], p0[2], atol=1e-9)  # silent robot did not move
    assert float(np.linalg.norm(final[0] - p0[0])) > 1e-3  # answering robots did
    assert not state["acknowledged"]  # robot 3 never said stop


def test_sigterm_stops_cleanly(router: str, tmp_path: Path) -> None:
    """SIGTERM mid-run: done is published, state written (completed false), exit 128+15."""
    fleet = f"t{uuid.uuid4().hex[:8]}"
    state_file = tmp_path / "term.json"
    with FakeAgent(router, fleet, (0, 1, 2)) as agent:
        proc = start_sim(router, fleet, "--duration", "600", state=state_file)
        agent.wait_step(3)
        proc.send_signal(signal.SIGTERM)
        code, _out, err = finish(proc, timeout=15)
        assert agent.done.wait(TIMEOUT_S)
    assert code == 128 + signal.SIGTERM, err
    assert "Traceback" not in err
    state = json.loads(state_file.read_text())
    assert not state["completed"] and 3 <= state["steps"] < 6000


def test_bad_configuration_is_refused(tmp_path: Path) -> None:
    """Bad fleet or graph: exit 2 with a message, no traceback, before any zenoh."""
    # start_sim passes --fleet ok first: a later --fleet wins.
    for extra in (["--fleet", "a/b"], ["--graph", "nonsense"], ["--duration", "-1"]):
        proc = start_sim("tcp/127.0.0.1:1", "ok", *extra)
        code, _out, err = finish(proc, timeout=30)
        assert code == 2, (extra, err)
        assert "error:" in err and "Traceback" not in err


def test_sim_saves_world_into_the_shared_recording(router: str, tmp_path: Path) -> None:
    """--rerun save:PATH with the recording id from the environment: world entities, that id."""
    from rerun.chunk import RrdReader

    fleet = f"t{uuid.uuid4().hex[:8]}"
    rrd = tmp_path / "run.rrd"
    with FakeAgent(router, fleet, (0, 1, 2), proportional_policy) as agent:
        proc = start_sim(
            router, fleet, "--lockstep", "--duration", "0.5", "--rerun", f"save:{rrd}",
            env={RECORDING_ID_ENV: "shared-run-1"},
        )  # fmt: skip
        code, _out, err = finish(proc)
        assert code == 0, err
        assert agent.done.wait(TIMEOUT_S)
    (store,) = RrdReader(rrd).recordings()
    assert store.recording_id == "shared-run-1"
    paths = {c.entity_path.lstrip("/") for c in RrdReader(rrd).stream()}
    expected = {"world", "world/robots", "world/edges"}
    expected |= {f"world/{kind}/{i}" for kind in ("trails", "lidar") for i in (1, 2, 3)}
    assert expected <= paths


def test_command_board_rules() -> None:
    """Key/payload agreement, newest-wins, lockstep freshness, real-time hold and watchdog."""
    from sim.process import STALE_STEPS, CommandBoard

    board = CommandBoard(2)
    key0, key1 = command_key("f", 0), command_key("f", 1)
    assert board.offer(key0, encode(Command(robot=1, t=0))) is None  # payload/key disagree
    assert board.offer(key0, b"junk") is None
    assert board.rejected == 2
    board.offer(key0, encode(Command(robot=0, t=3, vx=0.1, vy=0.2)))
    assert board.offer(key0, encode(Command(robot=0, t=2, vx=9.0))) is None  # older: ignored
    assert board.missing(3) == [1]
    u, held = board.velocities(3, lockstep=True)
    assert u[0].tolist() == [0.1, 0.2] and u[1].tolist() == [0.0, 0.0] and held == [1]
    u, held = board.velocities(4, lockstep=True)
    assert u[0].tolist() == [0.0, 0.0] and held == [0, 1]  # lockstep: only command t counts
    u, _ = board.velocities(3 + STALE_STEPS, lockstep=False)
    assert u[0].tolist() == [0.1, 0.2]  # real time: held…
    u, _ = board.velocities(4 + STALE_STEPS, lockstep=False)
    assert u[0].tolist() == [0.0, 0.0]  # …until stale
    board.offer(key1, encode(Command(robot=1, t=3, status="stop")))
    assert board.missing(4) == [0] and not board.all_stopped()
    board.offer(key1, encode(Command(robot=1, t=5, vx=1.0)))  # a restarted agent rejoins
    assert board.missing(6) == [0, 1]
    board.offer(key0, encode(Command(robot=0, t=9, status="stop")))
    board.offer(key1, encode(Command(robot=1, t=9, status="stop")))
    assert board.all_stopped() and board.wait_for(10, 0.01) == []

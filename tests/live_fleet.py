"""Harness of the reliability tests: real heform processes, an observer on the bus, no sleeps.

A :class:`Fleet` starts ``heform router``, ``edge``, ``agent`` and ``sim`` as subprocesses
(each in its own process group, logs in the test's directory) on loopback with a free port,
or inside network namespaces through a command prefix. Readiness and progress are conditions
seen by an :class:`Observer`, a client session that records the edge bus (liveliness tokens,
acks, steps, results, errors) and the sim's status; every wait has a timeout. Leaving the
``with`` block stops everything (SIGTERM, SIGKILL after a grace period) whatever happened.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import zenoh

from agent_client.trust import write_trust_file
from edge_server.signing import create_signing_key
from heform.supervisor import free_port, port_accepting
from protocol import keys as K
from protocol import sim_messages as S
from protocol.auth import format_public_key
from protocol.codec import decode
from protocol.messages import ErrorMessage, RegisterAck, StepResult
from runtime.zenoh_config import ZenohOptions, open_session

PY: Final[list[str]] = [sys.executable, "-m", "heform"]
READY_S: Final[float] = 60.0
STOP_S: Final[float] = 15.0
POLL_S: Final[float] = 0.02
# The paper's triangle: the estimating edges' μ and where the formation settles.
PAPER_MU: Final[dict[str, float]] = {"1-2": 0.1, "2-3": 0.0, "3-1": 0.1}
PAPER_DISTANCES: Final[dict[str, float]] = {"1-2": 0.8, "2-3": 0.8, "3-1": 0.9}


def wait_until(cond: Callable[[], bool], timeout_s: float, what: str) -> float:
    """Poll ``cond`` until true (AssertionError after ``timeout_s``); the time it took."""
    t0 = time.monotonic()
    deadline = t0 + timeout_s
    while not cond():
        if time.monotonic() >= deadline:
            raise AssertionError(f"{what}: not within {timeout_s:g} s")
        time.sleep(POLL_S)  # a bounded poll of a condition, not a guess at a duration
    return time.monotonic() - t0


@dataclass
class Proc:
    """One heform child process."""

    name: str
    popen: subprocess.Popen[bytes]
    log: Path

    @property
    def pid(self) -> int:
        """The process id (the python process itself, also behind ``ip netns exec``)."""
        return self.popen.pid

    def alive(self) -> bool:
        """True while running."""
        return self.popen.poll() is None

    def tail(self, n: int = 40) -> str:
        """Last lines of its log."""
        try:
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""

    def kill9(self) -> float:
        """SIGKILL now; the monotonic time it was sent."""
        t = time.monotonic()
        self.popen.send_signal(signal.SIGKILL)
        self.popen.wait(STOP_S)
        return t

    def signal(self, sig: int) -> float:
        """Send ``sig``; the monotonic time it was sent."""
        t = time.monotonic()
        self.popen.send_signal(sig)
        return t

    def stop(self, timeout_s: float = STOP_S) -> int:
        """SIGTERM (SIGCONT first, in case it is frozen), SIGKILL after ``timeout_s``."""
        if self.alive():
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, signal.SIGCONT)
                self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(timeout_s)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.pid, signal.SIGKILL)  # worker processes of the group, if any
        return int(self.popen.returncode)

    def wait(self, timeout_s: float) -> int:
        """Wait for the process to exit by itself; its exit code."""
        return int(self.popen.wait(timeout_s))

    def rss_kib(self) -> int:
        """Resident set size (VmRSS of /proc/PID/status) in KiB."""
        for line in Path(f"/proc/{self.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        raise AssertionError(f"no VmRSS for {self.name}")


@dataclass
class Observer:
    """A client session recording what the edge bus and the sim status show, with timestamps."""

    session: zenoh.Session
    fleet: str
    record_steps: bool = True
    lock: threading.Lock = field(default_factory=threading.Lock)
    tokens: list[tuple[float, str, str]] = field(default_factory=list)  # (t, edge_id, PUT|DELETE)
    acks: list[tuple[float, int, str, str]] = field(default_factory=list)  # t, agent, ksid, edge
    results: list[tuple[float, int, int, str]] = field(default_factory=list)  # t, agent, seq, edge
    errors: list[tuple[float, int, str, int | None, str]] = field(default_factory=list)
    steps: list[tuple[float, int, int | None]] = field(default_factory=list)  # t, agent, seq
    sim_t: int = -1
    sim_done: bool = False
    _entities: list[Any] = field(default_factory=list)

    def start(self) -> Observer:
        """Declare the subscriptions."""
        f = self.fleet
        s = self.session
        self._entities = [
            s.liveliness().declare_subscriber(
                K.edge_alive_pattern(f), self._on_token, history=True
            ),
            s.declare_subscriber(f"{K.PREFIX}/{f}/agent/*/register_ack", self._on_ack),
            s.declare_subscriber(f"{K.PREFIX}/{f}/agent/*/result", self._on_result),
            s.declare_subscriber(f"{K.PREFIX}/{f}/agent/*/error", self._on_error),
            s.declare_subscriber(S.status_key(f), self._on_status),
        ]
        if self.record_steps:
            self._entities.append(s.declare_subscriber(K.step_pattern(f), self._on_step))
        return self

    def close(self) -> None:
        """Undeclare everything."""
        for e in self._entities:
            with contextlib.suppress(Exception):
                e.undeclare()

    # -- callbacks ------------------------------------------------------------------------------
    def _on_token(self, sample: zenoh.Sample) -> None:
        edge_id = K.parse_edge_key(str(sample.key_expr)).edge_id
        kind = "PUT" if sample.kind == zenoh.SampleKind.PUT else "DELETE"
        with self.lock:
            self.tokens.append((time.monotonic(), edge_id, kind))

    def _on_ack(self, sample: zenoh.Sample) -> None:
        ack = decode(sample.payload.to_bytes(), RegisterAck)
        with self.lock:
            self.acks.append((time.monotonic(), ack.agent_id, ack.key_set_id, ack.edge_id))

    def _on_result(self, sample: zenoh.Sample) -> None:
        res = decode(sample.payload.to_bytes(), StepResult)
        with self.lock:
            self.results.append((time.monotonic(), res.agent_id, res.seq, res.edge_id))

    def _on_error(self, sample: zenoh.Sample) -> None:
        agent = K.parse_agent_key(str(sample.key_expr)).agent_id
        err = decode(sample.payload.to_bytes(), ErrorMessage)
        with self.lock:
            self.errors.append((time.monotonic(), agent, err.code.value, err.seq, err.message))

    def _on_step(self, sample: zenoh.Sample) -> None:
        from edge_server.replicas import peek_seq

        agent = K.parse_agent_key(str(sample.key_expr)).agent_id
        seq = peek_seq(sample.payload.to_bytes())
        with self.lock:
            self.steps.append((time.monotonic(), agent, seq))

    def _on_status(self, sample: zenoh.Sample) -> None:
        st = S.decode_as(sample.payload.to_bytes(), S.SimStatus)
        with self.lock:
            self.sim_t = max(self.sim_t, st.t)
            self.sim_done = self.sim_done or st.done

    # -- queries --------------------------------------------------------------------------------
    def alive(self, edge_id: str) -> bool:
        """The edge's token is currently present (by the last event)."""
        with self.lock:
            kinds = [k for _, e, k in self.tokens if e == edge_id]
        return bool(kinds) and kinds[-1] == "PUT"

    def token_time(self, edge_id: str, kind: str, after: float) -> float | None:
        """When the first ``kind`` event of the edge's token after ``after`` was seen."""
        with self.lock:
            return next((t for t, e, k in self.tokens if e == edge_id and k == kind and t > after),
                        None)  # fmt: skip

    def acked(self, agents: Sequence[int], after: float = 0.0) -> bool:
        """Every agent in ``agents`` got a RegisterAck after ``after``."""
        with self.lock:
            seen = {a for t, a, _, _ in self.acks if t > after}
        return set(agents) <= seen

    def first_result(self, agent: int, after: float, edge_id: str | None = None) -> float | None:
        """Time of the agent's first result after ``after`` (from ``edge_id`` if given)."""
        with self.lock:
            return next(
                (t for t, a, _, e in self.results
                 if a == agent and t > after and (edge_id is None or e == edge_id)),
                None,
            )  # fmt: skip

    def duplicate_results(self) -> list[tuple[int, int]]:
        """(agent, seq) pairs that got more than one result."""
        with self.lock:
            seen: dict[tuple[int, int], int] = {}
            for _, a, s, _ in self.results:
                seen[(a, s)] = seen.get((a, s), 0) + 1
        return sorted(k for k, n in seen.items() if n > 1)

    def unanswered_steps(self, agents: Sequence[int]) -> list[tuple[int, int | None]]:
        """Steps of ``agents`` that got neither a result nor an error."""
        with self.lock:
            replied = {(a, s) for _, a, s, _ in self.results}
            replied |= {(a, s) for _, a, _, s, _ in self.errors}
            return [(a, s) for _, a, s in self.steps if a in agents and (a, s) not in replied]


TRUST_FILE: Final = "trusted-edges.txt"


@dataclass
class Fleet:
    """Router, edges, agents and sim of one test, plus an observer; stops them all on exit."""

    dir: Path
    fleet: str = "default"
    host: str = "127.0.0.1"
    #: command prefix per role ("router", "edge-1", "agent0", "sim"), e.g. ip netns exec NS
    prefix: Callable[[str], list[str]] = lambda _name: []
    #: where the router listens when ``host`` is not loopback (e.g. 0.0.0.0 in a namespace)
    listen_host: str | None = None
    procs: dict[str, Proc] = field(default_factory=dict)
    port: int = 0
    observer: Observer | None = None
    _session: zenoh.Session | None = None
    _retired: list[Proc] = field(default_factory=list)

    @property
    def endpoint(self) -> str:
        """The router's endpoint as clients dial it."""
        return f"tcp/{self.host}:{self.port}"

    def spawn(self, name: str, argv: list[str], *, cwd: Path | None = None) -> Proc:
        """Start ``heform ARGV`` as ``name`` (a previous process of that name is retired)."""
        if name in self.procs:
            self._retired.append(self.procs.pop(name))
        log = self.dir / f"{name}.log"
        with open(log, "ab") as out:
            out.write(f"$ heform {' '.join(argv)}\n".encode())
            out.flush()
            popen = subprocess.Popen(
                [*self.prefix(name), *PY, *argv],
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
                cwd=cwd,
            )
        proc = Proc(name, popen, log)
        self.procs[name] = proc
        return proc

    # -- the standard roles ---------------------------------------------------------------------
    def start_router(self, *extra: str, port: int | None = None) -> Proc:
        """The router on a free port; returns once it accepts connections."""
        self.port = port or free_port()
        listen = f"tcp/{self.listen_host or self.host}:{self.port}"
        proc = self.spawn("router", ["router", "--listen", listen, *extra])
        wait_until(lambda: self._probe_port() or not proc.alive(), READY_S, f"router on {listen}")
        assert proc.alive(), proc.tail()
        return proc

    def _probe_port(self) -> bool:
        if self.listen_host is not None:
            return True  # not reachable from here (another namespace): the session retries
        return port_accepting(self.host, self.port)

    def open_observer(self, *, record_steps: bool = True, timeout_s: float = 20.0) -> Observer:
        """The test's own session and observer (call after the router)."""
        self._session = open_session(ZenohOptions(connect=(self.endpoint,)), timeout_s=timeout_s)
        self.observer = Observer(self._session, self.fleet, record_steps).start()
        return self.observer

    @property
    def obs(self) -> Observer:
        """The observer (opened on first use)."""
        return self.observer or self.open_observer()

    def start_edge(self, edge_id: str = "edge-1", *extra: str, wait: bool = True) -> Proc:
        """An edge; returns once its liveliness token is seen."""
        t0 = time.monotonic()
        proc = self.spawn(
            edge_id,
            ["edge", "--connect", self.endpoint, "--fleet", self.fleet, "--edge-id", edge_id,
             "--metrics-out", str(self.dir / f"{edge_id}.json"), "--log-level", "INFO",
             "--signing-key", str(self.signing_key), *extra],
        )  # fmt: skip
        if wait:
            wait_until(
                lambda: self.obs.token_time(edge_id, "PUT", t0) is not None or not proc.alive(),
                READY_S,
                f"edge {edge_id} token",
            )
            assert proc.alive(), proc.tail()
        return proc

    @property
    def signing_key(self) -> Path:
        """One reply-signing key for every edge of the fleet (made on first use)."""
        path = self.dir / "edge-signing.key"
        if not path.exists():
            signer = create_signing_key(path)
            write_trust_file(self.dir / TRUST_FILE, [format_public_key(signer.public_key)])
        return path

    @property
    def trust_file(self) -> Path:
        """The agents' trust file: the fleet's edge key."""
        _ = self.signing_key
        return self.dir / TRUST_FILE

    def agent_metrics_path(self, i: int, tag: str = "") -> Path:
        """Where agent i writes its metrics."""
        return self.dir / f"agent{i}{tag}.json"

    def start_agent(
        self, i: int, *extra: str, seed: int | None = 0, lockstep: bool = True, tag: str = ""
    ) -> Proc:
        """Agent ``i`` (0-based) with --seed keys unless ``seed`` is None."""
        argv = ["agent", "--id", str(i), "--connect", self.endpoint, "--fleet", self.fleet,
                "--rerun", "off", "--log-level", "INFO", "--trust", str(self.trust_file),
                "--metrics-out", str(self.agent_metrics_path(i, tag)), *extra]  # fmt: skip
        if seed is not None:
            argv += ["--seed", str(seed)]
        if lockstep:
            argv.append("--lockstep")
        return self.spawn(f"agent{i}", argv)

    def start_agents(
        self,
        n: int = 3,
        *extra: str,
        per_agent: Callable[[int], list[str]] | None = None,
        lockstep: bool = True,
    ) -> list[Proc]:
        """Agents 0..n-1; returns once each one's RegisterAck is seen."""
        t0 = time.monotonic()
        procs = [
            self.start_agent(i, *extra, *(per_agent(i) if per_agent else []), lockstep=lockstep)
            for i in range(n)
        ]
        wait_until(
            lambda: self.obs.acked(range(n), t0) or any(not p.alive() for p in procs),
            READY_S,
            f"{n} agents registered",
        )
        for p in procs:
            assert p.alive(), p.tail()
        return procs

    def start_sim(
        self, *extra: str, duration: float = 30.0, world: str = "pymunk", lockstep: bool = True
    ) -> Proc:
        """The world; returns once its first status is seen."""
        argv = ["sim", "--connect", self.endpoint, "--fleet", self.fleet, "--rerun", "off",
                "--world", world, "--duration", str(duration), "--seed", "0",
                "--state-out", str(self.dir / "sim_state.json"), *extra]  # fmt: skip
        if lockstep:
            argv.append("--lockstep")
        proc = self.spawn("sim", argv)
        wait_until(lambda: self.obs.sim_t >= 0 or not proc.alive(), READY_S, "sim status")
        return proc

    def wait_sim_t(self, t: int, timeout_s: float = READY_S) -> None:
        """Until the sim has published step ``t``."""
        sim = self.procs["sim"]
        wait_until(lambda: self.obs.sim_t >= t or not sim.alive(), timeout_s, f"sim step {t}")
        assert self.obs.sim_t >= t, sim.tail()

    def finish(self, agents: Sequence[int] = (0, 1, 2), timeout_s: float = 240.0) -> dict[str, Any]:
        """Wait for the sim and the agents to end the run; the run's aggregated metrics."""
        from heform.commands.up import aggregate
        from heform.supervisor import read_json
        from protocol.control.scenario import paper_scenario

        sim = self.procs["sim"]
        rc = sim.wait(timeout_s)
        assert rc == 0, sim.tail()
        for i in agents:
            p = self.procs[f"agent{i}"]
            assert p.wait(60) == 0, p.tail()
        state = read_json(self.dir / "sim_state.json")
        metrics = [read_json(self.agent_metrics_path(i)) for i in agents]
        assert state is not None and all(m is not None for m in metrics)
        out = aggregate(state, metrics, paper_scenario().graph.edge_labels)
        out["agents"] = metrics
        out["sim"] = state
        return out

    def edge_metrics(self, edge_id: str = "edge-1") -> dict[str, Any] | None:
        """The edge's metrics JSON (written when it stops)."""
        from heform.supervisor import read_json

        return read_json(self.dir / f"{edge_id}.json")

    # -- teardown -------------------------------------------------------------------------------
    def stop(self, name: str) -> int:
        """Stop one process cleanly; its exit code."""
        return self.procs[name].stop()

    def close(self) -> None:
        """Stop everything: sim, agents, edges, observer, router."""
        order = sorted(
            self.procs.values(),
            key=lambda p: (p.name == "router", p.name.startswith("edge"), p.name),
        )
        for p in [*order, *self._retired]:
            if p.name == "router":
                if self.observer is not None:
                    self.observer.close()
                if self._session is not None:
                    with contextlib.suppress(Exception):
                        self._session.close()
                    self._session = None
            p.stop()

    def __enter__(self) -> Fleet:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def assert_converged(out: dict[str, Any], tol_mu: float = 1e-3, tol_d: float = 1e-3) -> None:
    """μ̂ at the paper's mismatches and the triangle at 0.8 / 0.8 / 0.9 m, 0 decrypt errors."""
    for label, mu in PAPER_MU.items():
        assert abs(out["mu_hat_final"][label] - mu) < tol_mu, out["mu_hat_final"]
    for label, d in PAPER_DISTANCES.items():
        assert abs(out["final_distances"][label] - d) < tol_d, out["final_distances"]
    assert out["decrypt_errors"] == 0


@functools.cache
def baseline(duration: float = 30.0, world: str = "pymunk") -> dict[str, Any]:
    """The undisturbed lockstep run (router, one edge, 3 agents, sim), once per session."""
    with Fleet(Path(tempfile.mkdtemp(prefix="heform-baseline-"))) as f:
        f.start_router()
        f.start_edge()
        f.start_agents()
        f.start_sim(duration=duration, world=world)
        out = f.finish()
        out["edge_rss_kib"] = f.procs["edge-1"].rss_kib()  # the edge's working set after a run
    # Lockstep: the world waits for every command, so the run is the same however loaded the
    # host (a missed deadline there would show in the formation, which callers compare).
    assert out["steps"] == 300 * duration / 30.0
    return out


@contextlib.contextmanager
def fleet_dir(tmp_path: Path) -> Iterator[Fleet]:
    """A Fleet in ``tmp_path`` that prints its processes' log tails if the test fails."""
    f = Fleet(tmp_path)
    try:
        yield f
    except BaseException:
        for p in f.procs.values():
            print(f"--- {p.name} (rc {p.popen.poll()}):\n{p.tail()}", file=sys.stderr)
        raise
    finally:
        f.close()


def read_json(path: Path) -> Any:
    """A JSON file."""
    return json.loads(path.read_text())

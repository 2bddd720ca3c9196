"""`heform bench handback`: a replica's agents handed back to it when it returns, N times over.

Two ``heform edge`` replicas behind one ``heform router`` (subprocesses on loopback, a free
port, scouting off) serve the paper's triangle; its agents run in this process as
:class:`~agent_client.daemon.AgentDaemon` with the lockstep deadline (5 s, so re-sends are on),
each stepping as fast as its round trips allow. One round: kill -9 the replica that owns agents
0 and 1, wait until the survivor serves them, start it again, and wait until it serves them
again. The *handback time* of an agent is its returning replica's liveliness token (as an
observer session sees it) → that replica's first result for the agent; the *stall* is the
longest measurement → command time of one of the agent's steps while it was handed back.
Every wait is a condition with a bound; a round that misses one is reported, not retried.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Final

NAME: Final = "handback"
HELP: Final = "kill -9 and restart an edge replica N times; time the handback of its agents"

FLEET: Final = "bench-handback"
REPLICAS: Final = ("edge-a", "edge-b")
AGENTS: Final = (0, 1, 2)
#: bounds of the waits (a round that misses one is reported as failed)
READY_S: Final = 60.0
ROUND_S: Final = 30.0
POLL_S: Final = 0.01


@dataclass
class Round:
    """One kill + restart of the returning replica."""

    round: int
    takeover_s: list[float]
    handback_s: list[float]
    stall_ms: list[float]
    missed: int
    ok: bool


@dataclass
class _Bus:
    """Liveliness tokens and results as an observer session sees them (monotonic times)."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    tokens: list[tuple[float, str, bool]] = field(default_factory=list)
    results: list[tuple[float, int, str]] = field(default_factory=list)

    def token_after(self, edge_id: str, put: bool, after: float) -> float | None:
        with self.lock:
            return next(
                (t for t, e, p in self.tokens if e == edge_id and p == put and t > after), None
            )

    def first_result(self, agent: int, edge_id: str, after: float) -> float | None:
        with self.lock:
            return next(
                (t for t, a, e in self.results if a == agent and e == edge_id and t > after), None
            )


@dataclass
class _Stepper:
    """One in-process agent stepping until stopped; keeps (end time, step ms, missed)."""

    daemon: Any
    measurement: Any
    stop: threading.Event
    lock: threading.Lock = field(default_factory=threading.Lock)
    outcomes: list[tuple[float, float, bool]] = field(default_factory=list)
    error: BaseException | None = None

    def run(self) -> None:
        t = 0
        try:
            while not self.stop.is_set():
                received = time.perf_counter()
                out = self.daemon.step(t, self.measurement, received)
                with self.lock:
                    self.outcomes.append((time.monotonic(), out.compute_ms, out.missed))
                t += 1
        except BaseException as exc:  # reported by the bench
            self.error = exc

    def ended_after(self, t: float) -> bool:
        """Some step ended at or after ``t``."""
        with self.lock:
            return bool(self.outcomes) and self.outcomes[-1][0] >= t

    def window(self, start: float, end: float) -> list[tuple[float, float, bool]]:
        """Steps that ended in [start, end], plus the first one after (it spans the end)."""
        with self.lock:
            inside = [o for o in self.outcomes if start <= o[0] < end]
            after = next((o for o in self.outcomes if o[0] >= end), None)
        return inside + ([after] if after is not None else [])


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of the handback benchmark."""
    parser.add_argument("--rounds", type=int, default=50, help="handbacks (default 50)")
    parser.add_argument("--json", action="store_true", help="print the rounds and summary as JSON")
    parser.add_argument(
        "--log-dir", type=Path, default=None, help="keep the processes' logs here (default: temp)"
    )


def _spawn(argv: list[str], log: Path) -> subprocess.Popen[bytes]:
    with open(log, "ab") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "heform", *argv],
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(15.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(15.0)
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)


def _wait(cond: Any, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() >= deadline:
            return False
        time.sleep(POLL_S)  # a bounded poll of a condition
    return True


def _percentile(values: list[float], q: float) -> float | None:
    if not values:
        return None
    s = sorted(values)
    return s[max(0, min(len(s) - 1, round(q / 100.0 * (len(s) - 1))))]


def summarize(rounds: list[Round]) -> dict[str, Any]:
    """p50 / p99 / max of the handback times and stalls, rounds that failed, missed deadlines."""
    hb = [x for r in rounds for x in r.handback_s]
    st = [x for r in rounds for x in r.stall_ms]
    tk = [x for r in rounds for x in r.takeover_s]

    def three(v: list[float], digits: int) -> dict[str, float | None]:
        return {
            k: None if x is None else round(x, digits)
            for k, x in (("p50", _percentile(v, 50)), ("p99", _percentile(v, 99)),
                         ("max", max(v) if v else None))
        }  # fmt: skip

    return {
        "rounds": len(rounds),
        "failed_rounds": sum(1 for r in rounds if not r.ok),
        "handbacks": len(hb),
        "handback_s": three(hb, 3),
        "stall_ms": three(st, 1),
        "takeover_s": three(tk, 3),
        "missed_deadlines": sum(r.missed for r in rounds),
        "handback_s_mean": round(statistics.fmean(hb), 3) if hb else None,
    }


def run(args: argparse.Namespace) -> int:
    """Router, two replicas, three agents; ``--rounds`` kill -9 + restart of one replica."""
    if args.rounds < 1:
        print("heform bench handback: --rounds must be >= 1", file=sys.stderr)
        return 2
    if args.log_dir is not None:
        args.log_dir.mkdir(parents=True, exist_ok=True)
        return _run(args, args.log_dir)
    with tempfile.TemporaryDirectory(prefix="heform-handback-") as tmp:
        return _run(args, Path(tmp))


def _run(args: argparse.Namespace, logs: Path) -> int:
    import zenoh

    from agent_client.config import AgentConfig
    from agent_client.daemon import AgentDaemon
    from edge_server.replicas import rendezvous_owner
    from edge_server.signing import create_signing_key
    from heform.supervisor import free_port, port_accepting
    from protocol import keys as K
    from protocol.codec import decode
    from protocol.messages import StepResult
    from runtime.zenoh_config import ZenohOptions, open_session
    from sim.runner import make_world

    both = set(REPLICAS)
    owned = {e: [i for i in AGENTS if rendezvous_owner(both, FLEET, i) == e] for e in REPLICAS}
    victim = max(REPLICAS, key=lambda e: len(owned[e]))
    survivor = next(e for e in REPLICAS if e != victim)
    moved = owned[victim]
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    procs: dict[str, subprocess.Popen[bytes]] = {}
    bus = _Bus()
    stop = threading.Event()
    steppers: list[_Stepper] = []
    threads: list[threading.Thread] = []
    daemons: list[Any] = []
    sessions: list[Any] = []
    rounds: list[Round] = []
    # One reply-signing key for both replicas (a fleet key); the agents pin its public half.
    key_path = logs / "edge-signing.key"
    key_path.unlink(missing_ok=True)
    key_path.with_name(key_path.name + ".pub").unlink(missing_ok=True)
    edge_key = create_signing_key(key_path).public_key

    def start_edge(edge_id: str) -> float:
        t0 = time.monotonic()
        procs[edge_id] = _spawn(
            ["edge", "--connect", endpoint, "--fleet", FLEET, "--edge-id", edge_id,
             "--signing-key", str(key_path), "--log-level", "INFO"],
            logs / f"{edge_id}.log",
        )  # fmt: skip
        return t0

    def on_token(sample: zenoh.Sample) -> None:
        edge_id = K.parse_edge_key(str(sample.key_expr)).edge_id
        with bus.lock:
            bus.tokens.append((time.monotonic(), edge_id, sample.kind == zenoh.SampleKind.PUT))

    def on_result(sample: zenoh.Sample) -> None:
        res = decode(sample.payload.to_bytes(), StepResult)
        with bus.lock:
            bus.results.append((time.monotonic(), res.agent_id, res.edge_id))

    try:
        procs["router"] = _spawn(["router", "--listen", endpoint], logs / "router.log")
        if not _wait(lambda: port_accepting("127.0.0.1", port), READY_S):
            raise RuntimeError("router did not come up")
        obs = open_session(ZenohOptions(connect=(endpoint,)))
        sessions.append(obs)
        subs = [
            obs.liveliness().declare_subscriber(
                K.edge_alive_pattern(FLEET), on_token, history=True
            ),
            obs.declare_subscriber(f"{K.PREFIX}/{FLEET}/agent/*/result", on_result),
        ]
        for e in REPLICAS:
            t0 = start_edge(e)
            if not _wait(lambda e=e, t0=t0: bus.token_after(e, True, t0) is not None, READY_S):
                raise RuntimeError(f"{e} did not come up")
        scenario = None
        for i in AGENTS:
            session = open_session(ZenohOptions(connect=(endpoint,)))
            sessions.append(session)
            config = AgentConfig(
                agent_id=i, fleet=FLEET, lockstep=True, trusted_edge_keys=(edge_key,)
            )
            daemon = AgentDaemon(session, config)
            daemons.append(daemon)
            daemon.register()
            daemon.warm_up()
            daemon.watch_edges()
            scenario = daemon.scenario
            steppers.append(_Stepper(daemon, make_world(scenario).measure()[i], stop))
        for s in steppers:
            th = threading.Thread(target=s.run, name="bench-agent", daemon=True)
            th.start()
            threads.append(th)
        for n in range(1, args.rounds + 1):
            rounds.append(_round(n, procs, start_edge, bus, steppers, victim, survivor, moved))
            r = rounds[-1]
            print(
                f"[{n}/{args.rounds}] handback {', '.join(f'{x:.3f}' for x in r.handback_s)} s,"
                f" stall {', '.join(f'{x:.0f}' for x in r.stall_ms)} ms"
                + ("" if r.ok else " (FAILED)"),
                file=sys.stderr,
                flush=True,
            )
            errors = [s.error for s in steppers if s.error is not None]
            if errors:
                raise RuntimeError(f"an agent stopped: {errors[0]!r}")
        for s in subs:
            with contextlib.suppress(Exception):
                s.undeclare()
    finally:
        stop.set()
        for d in daemons:
            d.stop.set()
        for th in threads:
            th.join(timeout=10.0)
        for d in daemons:
            with contextlib.suppress(Exception):
                d.close()
        for name in [*REPLICAS, "router"]:
            if name in procs:
                _stop(procs[name])
        for s in sessions:
            with contextlib.suppress(Exception):
                s.close()
    summary = summarize(rounds)
    summary.update(victim=victim, agents_moved=moved)
    if args.json:
        print(json.dumps({"summary": summary, "rounds": [asdict(r) for r in rounds]}, indent=1))
    else:
        hb, st, tk = summary["handback_s"], summary["stall_ms"], summary["takeover_s"]
        print(f"{summary['rounds']} rounds, {summary['handbacks']} handbacks "
              f"(agents {moved} back to {victim}); failed rounds {summary['failed_rounds']}, "
              f"missed deadlines {summary['missed_deadlines']}")  # fmt: skip
        print(f"{'':<28}{'p50':>9}{'p99':>9}{'max':>9}")
        print(f"{'handback (token→result) s':<28}{hb['p50']:>9}{hb['p99']:>9}{hb['max']:>9}")
        print(f"{'stall (longest step) ms':<28}{st['p50']:>9}{st['p99']:>9}{st['max']:>9}")
        print(f"{'takeover (kill→result) s':<28}{tk['p50']:>9}{tk['p99']:>9}{tk['max']:>9}")
    return 0 if summary["failed_rounds"] == 0 else 1


def _round(
    n: int,
    procs: dict[str, subprocess.Popen[bytes]],
    start_edge: Any,
    bus: _Bus,
    steppers: list[_Stepper],
    victim: str,
    survivor: str,
    moved: list[int],
) -> Round:
    proc = procs[victim]
    t_kill = time.monotonic()
    proc.send_signal(signal.SIGKILL)
    proc.wait(15.0)
    ok = _wait(lambda: all(bus.first_result(i, survivor, t_kill) for i in moved), ROUND_S)
    takeover = [t - t_kill for i in moved if (t := bus.first_result(i, survivor, t_kill))]
    t_start = start_edge(victim)
    ok = ok and _wait(lambda: bus.token_after(victim, True, t_start) is not None, READY_S)
    t_up = bus.token_after(victim, True, t_start)
    handback: list[float] = []
    stall: list[float] = []
    missed = 0
    if t_up is not None:
        ok = ok and _wait(lambda: all(bus.first_result(i, victim, t_up) for i in moved), ROUND_S)
        firsts = {i: bus.first_result(i, victim, t_up) for i in moved}
        # the step that got the first result has ended (it is the last one of the window)
        _wait(lambda: all(t is None or steppers[i].ended_after(t) for i, t in firsts.items()),
              ROUND_S)  # fmt: skip
        handback = [t - t_up for t in firsts.values() if t is not None]
        for i in moved:
            end = firsts[i]
            if end is None:
                continue
            steps = steppers[i].window(t_up, end)
            # the step that spanned the token as well: it ended after t_up
            stall.append(max((ms for _, ms, _ in steps), default=0.0))
            missed += sum(1 for _, _, m in steps if m)
    return Round(
        round=n,
        takeover_s=[round(x, 3) for x in takeover],
        handback_s=[round(x, 3) for x in handback],
        stall_ms=[round(x, 1) for x in stall],
        missed=missed,
        ok=ok and len(handback) == len(moved),
    )

"""``heform bench scale``: step round-trip latency over Zenoh against one edge daemon.

Setup: a real ``heform router`` and ``heform edge`` (subprocesses, loopback, a free port), and
a load generator in THIS process: K simulated agents, each with its own zenoh client session,
its own LWE key and registration. The fleet is K/3 copies of the paper's triangle, so every
agent has exactly the paper's per-agent load (2 edges, 1 estimating). Each agent encrypts one
step once (from the paper's initial measurement) and then re-sends those ciphertexts with a
fresh seq every Ts (10 Hz, random phase per agent, as independent robots would); the edge
cannot tell (it is stateless) and does the full evaluation every time. The round trip is timed
from just before the put to the result's arrival in the agent's subscriber callback. A result
later than Ts, or a tick at which the previous request is still unanswered (the agent would
have to hold its command), is a missed deadline. Periods the load generator itself slept
through (its one thread busy, e.g. encoding a 26 MB template) are skipped rather than fired
in a burst, and reported as ``generator_skipped_ticks``. Timing starts after 1 s and once
every agent has had two results (``warmup_s``), so that no request of the warm-up is still
in flight when the timed window opens. The first result of each agent is decrypted
and checked against the exact integers (decrypt_errors).

Cases: 3, 10 and 30 agents at N = 10 (preset ``paper``) and 3 agents at N = 120
(``paper-N120``). Targets: p99 <= 10 ms (3 agents, N = 10), p99 <= 50 ms (3 agents, N = 120),
no missed deadline for 30 agents at 10 Hz.
"""

from __future__ import annotations

import argparse
import contextlib
import heapq
import json
import math
import random
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Final

NAME: Final[str] = "scale"
HELP: Final[str] = "Step round-trip latency over Zenoh for 3/10/30 agents (N=10) and 3 (N=120)."

# (agents, preset, edge pool): each target with the edge configuration that serves it best on
# a 2-core host — threads for a few agents and for large N (no copies of the 26 MB requests),
# worker processes for many agents (evaluation holds the GIL for many small numpy calls).
DEFAULT_CASES: Final[tuple[tuple[int, str, str | None], ...]] = (
    (3, "paper", "thread"),
    (10, "paper", "thread"),
    (30, "paper", "process"),
    (3, "paper-N120", "thread"),
    # Not a target: the same key length on the power-of-two preset (q = 2^96, base 2^16),
    # whose Enc2 has 6 digit rows per entry instead of the paper's 25.
    (3, "fast@N120", "thread"),
)
TARGET_P99_MS: Final[dict[tuple[int, str], float]] = {(3, "paper"): 10.0, (3, "paper-N120"): 50.0}
TARGET_NO_MISS: Final[frozenset[tuple[int, str]]] = frozenset({(30, "paper")})
DEFAULT_DURATION_S: Final[float] = 10.0
DEFAULT_RATE_HZ: Final[float] = 10.0
# Requests before this are not timed (zenoh routes, caches and allocators warm up).
WARMUP_S: Final[float] = 1.0
# ... and until every agent has had this many results (the first N = 120 round trips of a
# fresh edge can outlast the second: timing then began with requests of the warm-up in flight)
WARMUP_RESULTS: Final[int] = 2
# the warm-up gives up waiting for them after this long and times what there is
WARMUP_MAX_S: Final[float] = 10.0
# After the last tick, results still in flight get this long to arrive.
TAIL_S: Final[float] = 2.0
READY_S: Final[float] = 60.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the scale bench flags."""
    parser.add_argument(
        "--case", action="append", default=None, metavar="AGENTSxPRESET[:POOL]",
        help="a case such as 3xpaper, 3xpaper-N120 or 30xpaper:process (repeatable; default:"
        " the four targets and 3xfast@N120, 30 agents with worker processes, the others with"
        " threads)",
    )  # fmt: skip
    parser.add_argument(
        "--duration", type=float, default=DEFAULT_DURATION_S, metavar="S",
        help=f"timed seconds per case (default {DEFAULT_DURATION_S:g})",
    )  # fmt: skip
    parser.add_argument(
        "--rate", type=float, default=DEFAULT_RATE_HZ, metavar="HZ",
        help=f"steps per second per agent (default {DEFAULT_RATE_HZ:g}, i.e. Ts = 0.1 s)",
    )  # fmt: skip
    parser.add_argument("--workers", type=int, default=2, metavar="W", help="edge workers")
    parser.add_argument(
        "--pool", choices=("thread", "process"), default=None,
        help="edge pool for cases that do not name one (default thread)",
    )  # fmt: skip
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="phase/key seed")
    parser.add_argument(
        "--live", type=float, default=0.0, metavar="S",
        help="also run the real system (heform up, real time, paper triangle) for S wall"
        " seconds and report its deadlines and latency (default 0: skip)",
    )  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def parse_case(text: str) -> tuple[int, str, str | None]:
    """``3xpaper`` → (3, "paper", None); ``30xpaper:process`` → (30, "paper", "process")."""
    spec, _, pool = text.partition(":")
    count, sep, preset = spec.partition("x")
    if not sep or not count.isdigit() or int(count) < 1 or not preset:
        raise ValueError(f"case {text!r} must look like 3xpaper, 3xpaper-N120 or 30xpaper:process")
    if pool not in ("", "thread", "process"):
        raise ValueError(f"case {text!r}: pool must be thread or process")
    return int(count), preset, pool or None


#: bounds that keep one case finite and the machine usable
MAX_AGENTS: Final[int] = 300
MAX_RATE_HZ: Final[float] = 1000.0
MAX_DURATION_S: Final[float] = 3600.0


def check_arguments(args: argparse.Namespace, cases: list[tuple[int, str, str | None]]) -> None:
    """Refuse values that cannot make a run (ValueError with the reason)."""
    from protocol.crypto.params import get_preset

    if not 0 < args.duration <= MAX_DURATION_S:
        raise ValueError(f"--duration must lie in (0, {MAX_DURATION_S:g}] s, got {args.duration}")
    if not 0 < args.rate <= MAX_RATE_HZ:
        raise ValueError(f"--rate must lie in (0, {MAX_RATE_HZ:g}] Hz, got {args.rate}")
    if args.workers < 1:
        raise ValueError(f"--workers must be at least 1, got {args.workers}")
    if args.live < 0:
        raise ValueError(f"--live must be >= 0 s, got {args.live}")
    for n_agents, preset, _ in cases:
        if n_agents > MAX_AGENTS:
            raise ValueError(f"{n_agents} agents exceed the bench's {MAX_AGENTS}")
        try:
            get_preset(preset)
        except (KeyError, ValueError) as exc:  # ParameterError is a ValueError
            raise ValueError(f"unknown preset {preset!r}: {exc}") from None


# -- simulated agents ----------------------------------------------------------------------------


def triangle_law(agent_id: int) -> Any:
    """Agent ``agent_id``'s law in copy ``agent_id // 3`` of the paper's triangle."""
    from protocol.control.law import AgentEdge, AgentLaw
    from protocol.control.scenario import paper_scenario

    base = paper_scenario().agent_law(agent_id % 3)
    off = 3 * (agent_id // 3)
    edges = tuple(
        AgentEdge(e.edge, e.tail + off, e.head + off, agent_id, e.desired_distance)
        for e in base.edges
    )
    return AgentLaw(agent_id, edges, base.gains)


def triangle_measurement(agent_id: int) -> Any:
    """The paper's initial measurement of agent ``agent_id % 3``, neighbour ids shifted."""
    from protocol.control.law import AgentMeasurement
    from protocol.control.scenario import paper_scenario
    from sim.runner import make_world

    m = make_world(paper_scenario()).measure()[agent_id % 3]
    off = 3 * (agent_id // 3)
    return AgentMeasurement.from_mapping(agent_id, {j + off: r for j, r in m.relative.items()})


@dataclass
class SimAgent:
    """One simulated agent: session, key, one prepared step, send/receive bookkeeping."""

    agent_id: int
    session: Any
    fleet: str
    preset: str
    agent: Any = None
    wire_inputs: Any = None
    private: Any = None
    key_set_id: str = ""
    seq: int = 0
    sent: dict[int, float] = field(default_factory=dict)
    timed: set[int] = field(default_factory=set)  # seqs sent inside the timed window
    late: set[int] = field(default_factory=set)  # seqs already counted as missed
    outstanding: int | None = None
    latencies_ms: list[float] = field(default_factory=list)
    eval_ms: list[float] = field(default_factory=list)
    missed: int = 0
    ticks: int = 0
    requests: int = 0
    results: int = 0
    answered: int = 0  # every result, timed or not
    errors: int = 0
    decrypt_checked: bool = False
    decrypt_errors: int = 0
    timing: bool = False
    deadline_s: float = 0.1
    lock: threading.Lock = field(default_factory=threading.Lock)
    _template: tuple[bytearray, int] | None = None
    _shm: Any = None

    def setup(self, seed: int) -> None:
        """Key, evaluation keys, one encrypted step, registration with the edge."""
        import zenoh

        from agent_client.encrypted import EncryptedAgent
        from protocol import keys as K
        from protocol.codec import encode
        from protocol.convert import eval_keys_to_wire, inputs_to_wire
        from protocol.crypto.params import get_preset
        from protocol.crypto.rng import CryptoRng
        from protocol.messages import EdgeSpec, Register, key_set_id

        law = triangle_law(self.agent_id)
        params = get_preset(self.preset)
        self.agent = EncryptedAgent(
            law, params, rng=CryptoRng.from_seed(f"bench/{seed}/{self.agent_id}")
        )
        inputs, self.private = self.agent.prepare(triangle_measurement(self.agent_id))
        self.wire_inputs = inputs_to_wire(inputs)
        keys = eval_keys_to_wire(self.agent.eval_keys)
        self.key_set_id = key_set_id(keys)
        reg = encode(
            Register(
                agent_id=self.agent_id,
                param_set=params.name,
                key_set_id=self.key_set_id,
                eval_keys=keys,
                edges=tuple(EdgeSpec(edge=e.label, estimating=e.estimating) for e in law.edges),
            )
        )
        from agent_client.edge_client import EdgeClient

        client = EdgeClient(self.session, self.fleet, self.agent_id)
        try:
            client.register(reg, self.key_set_id, timeout_s=READY_S)
        finally:
            client.close()
        # The timed path has its own non-blocking subscribers (EdgeClient waits per request).
        self._subs = [
            self.session.declare_subscriber(
                K.result_key(self.fleet, self.agent_id), self._on_result
            ),
            self.session.declare_subscriber(K.error_key(self.fleet, self.agent_id), self._on_error),
        ]
        self._pub = self.session.declare_publisher(
            K.step_key(self.fleet, self.agent_id),
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
            express=True,
        )
        self.seq = time.time_ns() // 1000

    def payload(self) -> tuple[int, bytearray]:
        """The prepared step with the next seq, encoded (the template itself, patched).

        ``put`` copies its payload before it returns, and only this agent's tick patches the
        template, so handing out the buffer saves a copy of up to 26 MB per request.
        """
        self.seq += 1
        if self._template is None:
            self._template = self._make_template()
        buf, offset = self._template
        buf[offset : offset + 8] = self.seq.to_bytes(8, "big")
        return self.seq, buf

    def _put(self, data: bytearray) -> None:
        """Put a request the way ``heform agent`` does: large ones through shared memory.

        The pool is made at the first put, inside the untimed warm-up.
        """
        if self._shm is None:
            from agent_client.shm import ShmPutter

            self._shm = ShmPutter(len(data))
        self._shm.put(self._pub, data)

    def _make_template(self) -> tuple[bytearray, int]:
        """The canonical encoding once, and where its seq sits.

        The load generator should load the edge, not itself: a seq >= 2^32 is always a msgpack
        uint64 (0xcf + 8 bytes) at a fixed offset, so each request is a copy with 8 bytes
        patched instead of a fresh encode of ~175 KB. Checked by decoding it once.
        """
        from protocol.codec import decode, encode
        from protocol.messages import StepRequest

        def request(seq: int) -> StepRequest:
            return StepRequest(
                agent_id=self.agent_id, key_set_id=self.key_set_id, seq=seq,
                edges=self.wire_inputs,
            )  # fmt: skip

        data = encode(request(self.seq))
        marker = b"\xa3seq\xcf" + self.seq.to_bytes(8, "big")
        offset = data.index(marker) + len(marker) - 8
        buf = bytearray(data)
        probe = self.seq + 12345
        buf[offset : offset + 8] = probe.to_bytes(8, "big")
        if decode(bytes(buf), StepRequest, check_entries=False) != request(probe):
            raise RuntimeError("seq patching does not reproduce the canonical encoding")
        return buf, offset

    def tick(self) -> None:
        """One period: send the next request unless the previous is still unanswered."""
        with self.lock:
            busy = self.outstanding is not None
            if self.timing:
                self.ticks += 1
                if busy:
                    # This period gets no fresh command; the late result is not counted again.
                    self.missed += 1
                    self.late.add(self.outstanding)  # type: ignore[arg-type]
        if busy:
            return
        seq, data = self.payload()
        with self.lock:
            self.outstanding = seq
            self.sent[seq] = time.perf_counter()
            if self.timing:
                self.requests += 1
                self.timed.add(seq)
        self._put(data)

    def _on_result(self, sample: Any) -> None:
        now = time.perf_counter()
        from protocol.codec import decode
        from protocol.messages import StepResult

        try:
            res = decode(sample.payload.to_bytes(), StepResult)
        except Exception:
            with self.lock:
                self.errors += 1
            return
        with self.lock:
            sent = self.sent.pop(res.seq, None)
            if sent is None:
                return
            self.answered += 1
            if self.outstanding == res.seq:
                self.outstanding = None
            rtt_ms = 1000.0 * (now - sent)
            if res.seq in self.timed:
                self.timed.discard(res.seq)
                self.results += 1
                self.latencies_ms.append(rtt_ms)
                self.eval_ms.append(res.eval_ms)
                if rtt_ms > 1000.0 * self.deadline_s and res.seq not in self.late:
                    self.missed += 1
            check = not self.decrypt_checked
            self.decrypt_checked = True
        if check:
            from agent_client.encrypted import ResultRejected
            from protocol.convert import outputs_from_wire

            before = self.agent.decrypt_errors
            with contextlib.suppress(ResultRejected):  # counted as decrypt errors below
                self.agent.finish(
                    outputs_from_wire(res.edges, self.agent.params.name), self.private
                )
            self.decrypt_errors = self.agent.decrypt_errors - before

    def _on_error(self, _sample: Any) -> None:
        with self.lock:
            self.errors += 1

    def close(self) -> None:
        """Undeclare the entities (the session is closed by the caller)."""
        import contextlib

        for entity in (getattr(self, "_pub", None), *getattr(self, "_subs", ())):
            if entity is not None:
                with contextlib.suppress(Exception):
                    entity.undeclare()
        if self.agent is not None:
            self.agent.close()


def _percentile(values: list[float], q: float) -> float | None:
    from runtime.stats import percentile

    return percentile(values, q)


def run_case(
    endpoint: str, fleet: str, n_agents: int, preset: str, args: argparse.Namespace
) -> dict[str, Any]:
    """Open K sessions, register K agents, drive them at the rate, collect the figures."""
    from runtime.zenoh_config import ZenohOptions, open_session

    period = 1.0 / args.rate
    agents: list[SimAgent] = []
    sessions = []
    t_setup = time.perf_counter()
    try:
        for i in range(n_agents):
            # Stock zenoh pool, as heform agent: the requests go through SimAgent's own (_put).
            s = open_session(ZenohOptions(connect=(endpoint,)), "client")
            sessions.append(s)
            a = SimAgent(i, s, fleet, preset, deadline_s=period)
            a.setup(args.seed)
            agents.append(a)
        setup_s = time.perf_counter() - t_setup
        rnd = random.Random(args.seed)
        start = time.perf_counter() + 0.2
        heap = [(start + rnd.uniform(0, period), i) for i in range(n_agents)]
        heapq.heapify(heap)
        timed_from = start + WARMUP_S
        end = timed_from + args.duration
        timing = False
        skipped = 0
        while heap:
            when, i = heapq.heappop(heap)
            if when >= end:
                continue
            delay = when - time.perf_counter()
            if delay > 0:
                time.sleep(delay)  # the load generator's clock: a tick is due at ``when``
            if not timing and when >= timed_from and when < start + WARMUP_MAX_S:
                with_results = all(a.answered >= WARMUP_RESULTS for a in agents)
                if not with_results:  # warm-up still in flight: time from a period later
                    timed_from = when + period
                    end = timed_from + args.duration
            if not timing and when >= timed_from:
                timing = True
                for a in agents:
                    with a.lock:
                        a.timing = True
            agents[i].tick()
            # A robot whose clock stalled does not fire the periods it slept through in a
            # burst: skip them (counted; the load generator's own stall, not the edge's).
            nxt = when + period
            behind = time.perf_counter() - nxt
            if behind > 0:
                k = math.ceil(behind / period)
                nxt += k * period
                skipped += k if timing else 0
            heapq.heappush(heap, (nxt, i))
        # Let in-flight results arrive (bounded): each agent's last request.
        tail_end = time.perf_counter() + TAIL_S
        while time.perf_counter() < tail_end and any(a.outstanding is not None for a in agents):
            time.sleep(0.01)
        for a in agents:
            with a.lock:
                a.timing = False
                if a.outstanding is not None:
                    a.missed += 1  # never answered
    finally:
        for a in agents:
            a.close()
        for s in sessions:
            s.close()
    lat = [x for a in agents for x in a.latencies_ms]
    ev = [x for a in agents for x in a.eval_ms]
    from protocol.crypto.params import get_preset

    out: dict[str, Any] = {
        "agents": n_agents,
        "preset": preset,
        "N": get_preset(preset).n,
        "rate_hz": args.rate,
        "duration_s": args.duration,
        "setup_s": round(setup_s, 2),
        "ticks": sum(a.ticks for a in agents),
        "requests": sum(a.requests for a in agents),
        "results": sum(a.results for a in agents),
        "missed_deadlines": sum(a.missed for a in agents),
        "generator_skipped_ticks": skipped,
        "warmup_s": round(timed_from - start, 2),
        "latency_ms_p50": _percentile(lat, 50),
        "latency_ms_p99": _percentile(lat, 99),
        "latency_ms_max": max(lat) if lat else None,
        "edge_eval_ms_p50": _percentile(ev, 50),
        "edge_eval_ms_p99": _percentile(ev, 99),
        "decrypt_errors": sum(a.decrypt_errors for a in agents),
        "errors": sum(a.errors for a in agents),
        # how the requests left: through the agents' shared memory, or copied by zenoh
        "shm_puts": sum(a._shm.shm_puts for a in agents if a._shm is not None),
        "copied_puts": sum(
            a._shm.copied_puts if a._shm is not None else a.requests for a in agents
        ),
    }
    key = (n_agents, preset)
    if key in TARGET_P99_MS:
        target = TARGET_P99_MS[key]
        p99 = out["latency_ms_p99"]
        out["target"] = f"p99 <= {target:g} ms"
        out["met"] = p99 is not None and p99 <= target
    elif key in TARGET_NO_MISS:
        out["target"] = "no missed deadline"
        out["met"] = out["missed_deadlines"] == 0 and out["results"] > 0
    return out


def run(args: argparse.Namespace) -> int:
    """Start router and edge, run every case, print the figures."""
    from heform.supervisor import ChildSpec, Supervisor, SupervisorError, free_port, port_accepting

    try:
        cases = [parse_case(c) for c in args.case] if args.case else list(DEFAULT_CASES)
        check_arguments(args, cases)
    except ValueError as exc:
        print(f"heform bench scale: error: {exc}", file=sys.stderr)
        return 2
    from heform.bench._host import host_info, speed_gauge_ms

    host = host_info()  # before the cases: the gauge should see an idle host
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    fleet = "bench"
    py = [sys.executable, "-m", "heform"]
    results: list[dict[str, Any]] = []
    sup = Supervisor(progress=sys.stderr)
    try:
        sup.start(
            ChildSpec(
                "router",
                [*py, "router", "--listen", endpoint, "--log-level", "WARNING"],
                ready=lambda: port_accepting("127.0.0.1", port),
            )
        )
        for n_agents, preset, case_pool in cases:
            pool = case_pool or args.pool or "thread"
            # A fresh edge per case: its metrics and caches start empty.
            edge_argv = [
                *py, "edge", "--connect", endpoint, "--fleet", fleet,
                "--workers", str(args.workers), "--pool", pool,
                "--cache-size", str(max(64, 2 * n_agents)), "--log-level", "WARNING",
            ]  # fmt: skip
            edge = sup.start(
                ChildSpec(
                    f"edge-{n_agents}x{preset}",
                    edge_argv,
                    ready=_edge_alive_probe(endpoint, fleet),
                )
            )
            sup.say(f"case {n_agents} agents x {preset} (edge: {pool} pool): setting up")
            res = run_case(endpoint, fleet, n_agents, preset, args)
            res["edge_pool"] = pool
            res["edge_workers"] = args.workers
            sup.say(
                f"case {n_agents} x {preset}: p50 {_fmt(res['latency_ms_p50'])} ms,"
                f" p99 {_fmt(res['latency_ms_p99'])} ms, missed {res['missed_deadlines']}"
                f" of {res['ticks']} deadlines"
            )
            sup.stop_child(edge)
            sup.children.remove(edge)
            # This host's speed swings by 2× within an hour: each case says how fast it was.
            res["speed_gauge_ms"] = speed_gauge_ms()
            results.append(res)
    except SupervisorError as exc:
        print(f"heform bench scale: error: {exc}", file=sys.stderr)
        sup.stop_all()
        return 1
    finally:
        sup.stop_all()
    if args.live > 0:
        sup.say(f"live: heform up, real time, {args.live:g} s")
        live = run_live(args.live)
        sup.say(f"live: missed {live.get('missed_deadlines')}, p99 {live.get('latency_ms_p99')}")
        results.append(live)
    report = {
        "kind": "scale",
        "host": host,
        "edge": {"workers": args.workers},
        "load": "one process, one zenoh client session per simulated agent; K/3 copies of the"
        " paper's triangle; one encrypted step per agent re-sent with a fresh seq at the rate,"
        " random phase; router and edge are separate processes on loopback",
        "cases": results,
    }
    if args.json:
        print(json.dumps(report, sort_keys=True))
    else:
        print(
            f"{'agents':>6} {'preset':>11} {'pool':>8} {'p50 ms':>8} {'p99 ms':>8}"
            f" {'eval p50':>9} {'missed':>7} {'gauge':>6} {'target':>22} met"
        )
        for r in results:
            print(
                f"{r['agents']:>6} {r['preset']:>11} {r.get('edge_pool', '-'):>8}"
                f" {_fmt(r.get('latency_ms_p50')):>8}"
                f" {_fmt(r.get('latency_ms_p99')):>8} {_fmt(r.get('edge_eval_ms_p50')):>9}"
                f" {r.get('missed_deadlines', '-'):>7} {_fmt(r.get('speed_gauge_ms')):>6}"
                f" {r.get('target', '-'):>22}"
                f" {r.get('met', '-')}{' (live)' if r.get('case') == 'live' else ''}"
            )
        print(
            f"host: {host['cpus']} cpus, load {host['loadavg']}, kernels"
            f" {'on' if host['kernels'] else 'off'}, speed gauge {host['speed_gauge_ms']} ms"
        )
    return 0


def run_live(duration_s: float) -> dict[str, Any]:
    """The whole system in real time (router, edge, world, 3 agents) via ``heform up``."""
    import subprocess

    from heform.supervisor import free_port

    port = free_port()
    argv = [
        sys.executable, "-m", "heform", "up", "--listen", f"tcp/127.0.0.1:{port}",
        "--duration", str(duration_s), "--rerun", "off", "--json",
    ]  # fmt: skip
    r = subprocess.run(argv, capture_output=True, text=True, timeout=duration_s + 300)
    out: dict[str, Any] = {
        "case": "live",
        "agents": 3,
        "preset": "paper",
        "N": 10,
        "rate_hz": 10.0,
        "duration_s": duration_s,
        "exit_code": r.returncode,
        "target": "no missed deadline",
    }
    if r.returncode != 0:
        out["met"] = False
        out["error"] = r.stderr[-2000:]
        return out
    run = json.loads(r.stdout)
    out.update(
        {
            "requests": run["steps"],
            "missed_deadlines": run["missed_deadlines"],
            "latency_ms_p50": run["latency_p50_ms"],
            "latency_ms_p99": run["latency_p99_ms"],
            "edge_eval_ms_p50": (run.get("edge") or {}).get("eval_ms_p50"),
            "edge_eval_ms_p99": (run.get("edge") or {}).get("eval_ms_p99"),
            "decrypt_errors": run["decrypt_errors"],
            "compute_ms_p99": max(a["compute_ms_p99"] for a in run["agents"] if a),
            "met": run["missed_deadlines"] == 0,
        }
    )
    return out


def _edge_alive_probe(endpoint: str, fleet: str) -> Any:
    """A readiness condition: the edge's liveliness token is visible through the router."""
    from protocol import keys as K
    from runtime.zenoh_config import ZenohOptions, open_session

    state: dict[str, Any] = {}

    def ready() -> bool:
        if "session" not in state:
            state["session"] = open_session(ZenohOptions(connect=(endpoint,)), "client")
        replies = state["session"].liveliness().get(K.edge_alive_pattern(fleet), timeout=0.5)
        found = any(getattr(r, "ok", None) is not None for r in replies)
        if found:
            state.pop("session").close()
        return found

    return ready


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def main(argv: list[str] | None = None) -> int:
    """``python -m heform.bench.scale`` (until ``heform bench`` registers this kind)."""
    parser = argparse.ArgumentParser(prog="heform bench scale", description=HELP)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())

"""``heform up``: the whole live system on one machine, as supervised processes.

Start order, each waited for by a condition with a bounded timeout: the router (its port
accepts), the edge (its liveliness token appears), the N agents (each one's RegisterAck is
seen), the world ``heform sim`` (its status appears). The world ends the run after
``--duration`` (simulated seconds in lockstep, wall seconds in real time) and every agent
leaves when it announces the end; then the edge and the router are stopped. Ctrl-C, or any
child failing, stops everything (SIGTERM, SIGKILL after a grace period) and exits non-zero.
With ``--json`` the run's metrics are printed on stdout (children never write to stdout).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import shutil
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

NAME: Final[str] = "up"
HELP: Final[str] = "Start router, edge, world and agents as supervised processes and run."

DEFAULT_LISTEN: Final[str] = "tcp/127.0.0.1:7447"
DEFAULT_DURATION_S: Final[float] = 30.0
EXIT_CONFIG: Final[int] = 2
EXIT_FAILED: Final[int] = 1
EXIT_INTERRUPTED: Final[int] = 130
# Readiness bounds (seconds): imports, key generation and zenoh sessions take ~1-3 s each here.
ROUTER_READY_S: Final[float] = 20.0
EDGE_READY_S: Final[float] = 30.0
AGENTS_READY_S: Final[float] = 60.0
SIM_READY_S: Final[float] = 60.0
# After the world ends the run, agents acknowledge and exit within this bound.
AGENTS_EXIT_S: Final[float] = 30.0
# The world's state fields copied into the run's JSON besides the summary keys.
SIM_STATE_KEYS: Final[tuple[str, ...]] = (
    "completed", "held_steps", "overruns", "wall_time_s", "cpu_s",
)  # fmt: skip
# Lines of a failed child's log shown on stderr.
LOG_TAIL_LINES: Final[int] = 30
INSECURE_KEYS_WARNING: Final[str] = (
    "WARNING: INSECURE KEYS: every agent's keys come from the public seed"
    " --insecure-key-seed {seed}; anyone who knows it decrypts the whole run"
)

log = logging.getLogger("heform.up")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the up flags."""
    from runtime.rerun_sink import add_rerun_arguments

    parser.add_argument(
        "--agents", type=int, default=None, metavar="N",
        help="number of agents; must equal the graph's (default: the graph's, triangle 3)",
    )  # fmt: skip
    parser.add_argument(
        "--graph", default="triangle", metavar="NAME",
        help="formation graph: triangle, square-diagonal, hexagon or rigid:N (default triangle)",
    )  # fmt: skip
    parser.add_argument("--preset", default="paper", metavar="NAME", help="default paper")
    parser.add_argument("--mode", choices=("evolve", "refresh"), default="evolve")
    parser.add_argument(
        "--mu", action="append", default=None, metavar="TAIL-HEAD=VALUE[@AGENT]",
        help="distance mismatch as for heform simulate (default: the paper's on the triangle)",
    )  # fmt: skip
    parser.add_argument(
        "--duration", type=float, default=DEFAULT_DURATION_S, metavar="S",
        help="run length: simulated seconds with --lockstep, wall seconds otherwise (default 30)",
    )  # fmt: skip
    parser.add_argument(
        "--lockstep", action="store_true",
        help="the world advances only when every agent has answered (deterministic)",
    )  # fmt: skip
    parser.add_argument(
        "--world", choices=("pymunk", "kinematic"), default="pymunk",
        help="pymunk discs with LIDAR (default) or kinematic single integrators",
    )  # fmt: skip
    parser.add_argument("--ts", type=float, default=0.1, metavar="S", help="default 0.1")
    parser.add_argument(
        "--on-deadline", choices=("hold", "stop"), default="hold",
        help="agents' reaction to a late or lost result (default hold)",
    )  # fmt: skip
    parser.add_argument(
        "--deadline-ms", type=float, default=None, metavar="X", help="agents' step deadline"
    )
    parser.add_argument("--workers", type=int, default=2, metavar="W", help="edge workers")
    parser.add_argument("--pool", choices=("thread", "process"), default="thread")
    parser.add_argument("--fleet", default="default", help="fleet name (default: default)")
    parser.add_argument(
        "--listen", default=DEFAULT_LISTEN, metavar="ENDPOINT",
        help=f"the router's endpoint; port 0 picks a free one (default {DEFAULT_LISTEN})",
    )  # fmt: skip
    parser.add_argument(
        "--seed", type=int, default=0, metavar="S",
        help="world seed: initial headings, LIDAR noise, the rigid:N graph (default 0; never"
        " the keys, which come from the OS)",
    )  # fmt: skip
    parser.add_argument(
        "--insecure-key-seed", type=int, default=None, metavar="S",
        help="INSECURE: derive every agent's keys from this public seed (anyone who knows it"
        " decrypts everything); recorded in the JSON, warned on every run; tests only",
    )  # fmt: skip
    parser.add_argument(
        "--run-dir", type=Path, default=None, metavar="DIR",
        help="keep logs, metrics and the world's state here (default: a temporary directory)",
    )  # fmt: skip
    parser.add_argument(
        "--timeout", type=float, default=None, metavar="S",
        help="give up after S wall seconds (default: none in lockstep, duration + 60 otherwise)",
    )  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print the run's metrics as JSON")
    parser.add_argument(
        "--trace-out", type=Path, default=None, metavar="FILE",
        help="write the per-step trace (μ̂ and head-side distance error per edge) as JSON",
    )  # fmt: skip
    parser.add_argument("--verbose", action="store_true", help="show every child's log on stderr")
    add_rerun_arguments(parser)


# -- aggregation ---------------------------------------------------------------------------------


def aggregate(
    state: dict[str, Any] | None,
    agents: list[dict[str, Any] | None],
    edge_labels: tuple[str, ...],
) -> dict[str, Any]:
    """The run's metrics: ``heform simulate --json``'s keys plus latency and deadlines."""
    from runtime.stats import percentile

    present = [a for a in agents if a is not None]
    mu: dict[str, float] = {}
    for a in present:
        mu.update(a.get("mu_hat_final", {}))
    samples = [x for a in present for x in a.get("latency_samples_ms", [])]
    return {
        "steps": None if state is None else state.get("steps"),
        "mu_hat_final": {k: mu[k] for k in edge_labels if k in mu},
        "mu_hat_max_abs_diff_vs_plain": max(
            (a["mu_hat_max_abs_diff_vs_plain"] for a in present), default=None
        ),
        "distance_error_final_max": None if state is None else state["distance_error_final_max"],
        "centroid_speed_final": None if state is None else state["centroid_speed_final"],
        "noise_bits_used_max": max((a["noise_bits_used_max"] for a in present), default=None),
        "decrypt_errors": sum(a["decrypt_errors"] for a in present),
        "latency_p50_ms": percentile(samples, 50),
        "latency_p99_ms": percentile(samples, 99),
        "missed_deadlines": sum(a["missed_deadlines"] for a in present),
        "final_distances": None if state is None else state.get("final_distances"),
        "distance_errors": None if state is None else state.get("distance_errors"),
        "agents_reporting": len(present),
    }


def merge_trace(
    state: dict[str, Any] | None,
    agents: list[dict[str, Any] | None],
    edge_labels: tuple[str, ...],
    ts: float,
) -> dict[str, Any]:
    """One per-step trace of the run: series over t = 0…steps, keyed ``what/EDGE``.

    Head-side distance errors come from the world's true positions; μ̂ from the tail agent of
    each estimating edge (μ̂(0) = 0, then its value after step t − 1; a step without a fresh
    result keeps the previous value).
    """
    rows = [] if state is None else state.get("distance_error_trace") or []
    n = len(rows)
    series: dict[str, list[float]] = {"t": [round(k * ts, 9) for k in range(n)]}
    for k, lab in enumerate(edge_labels):
        series[f"distance_error/{lab}"] = [float(r[k]) for r in rows]
    for a in agents:
        tr = None if a is None else a.get("mu_hat_trace")
        if not tr:
            continue
        after = dict(zip(tr["t"], tr["mu_hat"], strict=True))
        for j, lab in enumerate(tr["edges"]):
            vals, cur = [], 0.0
            for step in range(n):
                if step - 1 in after:
                    cur = float(after[step - 1][j])
                vals.append(cur)
            series[f"mu_hat/{lab}"] = vals
    return {"ts": ts, "steps": max(0, n - 1), "trace": series}


def _cpu_by_role(
    edge: dict[str, Any] | None, agents: list[dict[str, Any] | None], state: dict[str, Any] | None
) -> dict[str, float | None]:
    """CPU seconds each kind of process used over the run, start-up included (None: no report).

    A steadier figure than missed deadlines on a host whose speed swings: the work is the
    same from run to run, the waiting is not. The router reports nothing.
    """
    reported = [a["cpu_s"] for a in agents if a is not None and a.get("cpu_s") is not None]
    return {
        "edge": None if edge is None else edge.get("cpu_s"),
        "world": None if state is None else state.get("cpu_s"),
        "agents": round(sum(reported), 3) if reported else None,
    }


def _agent_brief(a: dict[str, Any]) -> dict[str, Any]:
    """One agent's metrics without the raw per-step samples (latencies, μ̂ trace)."""
    return {k: v for k, v in a.items() if k not in ("latency_samples_ms", "mu_hat_trace")}


def _print_table(out: dict[str, Any]) -> None:
    """Short human summary."""
    print(
        f"heform up: {out['steps']} steps, graph {out['graph']}, preset {out['preset']},"
        f" {'lockstep' if out['lockstep'] else 'real time'}, {out['world']} world,"
        f" wall {out['wall_time_s']:.1f} s"
    )
    for label, d in (out.get("final_distances") or {}).items():
        mu = out["mu_hat_final"].get(label)
        print(
            f"  edge {label}: mu_hat {'-' if mu is None else f'{mu:.6f}'}, distance {d:.6f} m,"
            f" error {out['distance_errors'][label]:+.2e} m"
        )
    print(
        f"  latency p50/p99 {_fmt(out['latency_p50_ms'])}/{_fmt(out['latency_p99_ms'])} ms,"
        f" missed deadlines {out['missed_deadlines']}, decrypt errors {out['decrypt_errors']},"
        f" |mu_hat - shadow| max {_fmt(out['mu_hat_max_abs_diff_vs_plain'], '.2e')}"
    )
    print(f"  security: preset {out['preset']}: {out['security_note']}")
    if out.get("insecure_key_seed") is not None:
        print("  " + INSECURE_KEYS_WARNING.format(seed=out["insecure_key_seed"]))


def _fmt(x: float | None, spec: str = ".2f") -> str:
    return "-" if x is None else format(x, spec)


# -- observation of the system ----------------------------------------------------------------


class Observer:
    """A passive client session: sees the edge's and agents' tokens and the world's status."""

    def __init__(self, session: Any, fleet: str) -> None:
        from protocol import keys as K
        from protocol import sim_messages as S

        self.edge_alive = threading.Event()
        self.sim_seen = threading.Event()
        self.ready: set[int] = set()
        self._lock = threading.Lock()
        self._entities = [
            session.liveliness().declare_subscriber(
                K.edge_alive_pattern(fleet), self._on_token, history=True
            ),
            session.liveliness().declare_subscriber(
                K.agent_alive_pattern(fleet), self._on_agent_token, history=True
            ),
            session.declare_subscriber(S.status_key(fleet), self._on_status),
        ]

    def _on_token(self, sample: Any) -> None:
        import zenoh

        if sample.kind == zenoh.SampleKind.PUT:
            self.edge_alive.set()

    def _on_agent_token(self, sample: Any) -> None:
        import zenoh

        from protocol import keys as K

        try:
            agent = K.parse_agent_key(str(sample.key_expr)).agent_id
        except Exception:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.ready.add(agent)
            else:
                self.ready.discard(agent)

    def _on_status(self, _sample: Any) -> None:
        self.sim_seen.set()

    def agents_ready(self, n: int) -> bool:
        """Every agent 0..n-1 holds its liveliness token (registered and warmed up)."""
        with self._lock:
            return all(i in self.ready for i in range(n))

    def close(self) -> None:
        """Undeclare the subscriptions."""
        for e in self._entities:
            with contextlib.suppress(Exception):
                e.undeclare()


# -- the run -----------------------------------------------------------------------------------


def _rerun_children(args: argparse.Namespace, sup: Any) -> tuple[list[str], Any]:
    """The --rerun flags every child gets, and a web viewer this process owns (or None)."""
    from runtime.rerun_sink import mode_from_args, resolve_recording_id, start_web_viewer

    mode = mode_from_args(args).resolved()
    rid = resolve_recording_id(args.rerun_recording_id)
    viewer = None
    if mode.kind == "web":
        # One viewer for all processes: the children stream to its gRPC proxy.
        viewer = start_web_viewer(mode.web_port)
        sup.say(f"rerun web viewer: {viewer.url}")
        flag = f"connect:{viewer.grpc_url}"
    else:
        flag = str(mode)
    return ["--rerun", flag, "--rerun-recording-id", rid], viewer


def _tail(path: Path, lines: int = LOG_TAIL_LINES) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return "(no log)"


def _writable(path: Path) -> bool:
    """``path`` can be created or overwritten as a file (checked before a run, not after)."""
    if path.is_dir():
        return False
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return os.access(path.parent, os.W_OK) and (not path.exists() or os.access(path, os.W_OK))


def run(args: argparse.Namespace) -> int:
    """Start everything, wait for the run to end, stop everything, report."""
    from heform.supervisor import (
        ChildSpec,
        Supervisor,
        SupervisorError,
        free_port,
        port_accepting,
        tcp_endpoint,
    )
    from protocol.control.graphs import GraphError
    from protocol.control.law import ControlGains, GainsError
    from protocol.control.scenario import ScenarioError, build_scenario
    from protocol.crypto.errors import CryptoError
    from protocol.crypto.params import get_preset
    from runtime.process import install_stop_handlers
    from runtime.rerun_sink import RerunModeError
    from runtime.zenoh_config import ZenohConfigError, ZenohOptions, open_session

    try:
        scenario = build_scenario(args.graph, args.mu, gains=ControlGains(ts=args.ts))
        get_preset(args.preset)
    except (GraphError, ScenarioError, GainsError, CryptoError) as exc:
        print(f"heform up: error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    n = scenario.graph.n_agents
    if args.insecure_key_seed is not None:
        print(INSECURE_KEYS_WARNING.format(seed=args.insecure_key_seed), file=sys.stderr)
    n_agents = n if args.agents is None else args.agents
    if n_agents != n:
        print(
            f"heform up: error: --agents {n_agents} but graph {scenario.graph.name!r} has {n}"
            " agents (one per robot)",
            file=sys.stderr,
        )
        return EXIT_CONFIG
    if args.trace_out is not None and not _writable(args.trace_out):
        print(f"heform up: error: cannot write the trace to {args.trace_out}", file=sys.stderr)
        return EXIT_CONFIG
    if args.duration <= 0:
        print("heform up: error: --duration must be positive", file=sys.stderr)
        return EXIT_CONFIG
    hostport = tcp_endpoint(args.listen)
    if hostport is None:
        print(f"heform up: error: --listen needs tcp/HOST:PORT, got {args.listen}", file=sys.stderr)
        return EXIT_CONFIG
    host, port = hostport
    if port == 0:
        port = free_port(host)
    endpoint = f"tcp/{host}:{port}"
    if port_accepting(host, port):
        print(f"heform up: error: something already listens on {endpoint}", file=sys.stderr)
        return EXIT_CONFIG

    run_dir = args.run_dir or Path(tempfile.mkdtemp(prefix="heform-up-"))
    run_dir.mkdir(parents=True, exist_ok=True)
    keep_dir = args.run_dir is not None
    stop = threading.Event()
    install_stop_handlers(stop, log)
    sup = Supervisor(stop=stop)
    py = [sys.executable, "-m", "heform"]
    connect = ["--connect", endpoint]
    fleet = ["--fleet", args.fleet]
    state_path = run_dir / "sim_state.json"
    edge_metrics = run_dir / "edge_metrics.json"
    agent_metrics = [run_dir / f"agent{i + 1}_metrics.json" for i in range(n)]
    for p in (state_path, edge_metrics, *agent_metrics):
        p.unlink(missing_ok=True)
    files = RunFiles(
        host, port, endpoint, run_dir, keep_dir, state_path, edge_metrics, agent_metrics
    )
    try:
        _make_trust(files)
    except (OSError, ValueError) as exc:
        print(f"heform up: error: the edge's signing key: {exc}", file=sys.stderr)
        return EXIT_CONFIG

    def child(name: str, argv: list[str], **kw: Any) -> ChildSpec:
        log_path = run_dir / f"{name}.log"
        files.logs[name] = log_path
        return ChildSpec(name=name, argv=argv, log_path=None if args.verbose else log_path, **kw)

    level = ["--log-level", "INFO" if args.verbose else "WARNING"]
    started = time.monotonic()
    viewer = None
    observer: Observer | None = None
    status = "failed"
    codes: dict[str, int] = {}
    try:
        rerun_flags, viewer = _rerun_children(args, sup)
        sup.start(
            child(
                "router",
                [*py, "router", "--listen", endpoint, *level],
                ready=lambda: port_accepting(host, port),
                ready_timeout_s=ROUTER_READY_S,
            )
        )
        session = open_session(ZenohOptions(connect=(endpoint,)), "client", stop=stop)
        with session:
            observer = Observer(session, args.fleet)
            edge_argv = [
                *py, "edge", *connect, *fleet, *level,
                "--workers", str(args.workers), "--pool", args.pool,
                "--metrics-out", str(edge_metrics), "--signing-key", str(files.signing_key),
            ]  # fmt: skip
            sup.start(
                child(
                    "edge",
                    edge_argv,
                    ready=observer.edge_alive.is_set,
                    ready_timeout_s=EDGE_READY_S,
                )
            )
            common = [
                *connect, *fleet, "--graph", args.graph, "--ts", str(args.ts),
                *[a for m in (args.mu or []) for a in ("--mu", m)],
            ]  # fmt: skip
            for i in range(n):
                argv = [
                    *py, "agent", "--id", str(i), *common, *level, *rerun_flags,
                    "--preset", args.preset, "--mode", args.mode,
                    "--on-deadline", args.on_deadline, "--metrics-out", str(agent_metrics[i]),
                    "--trust", str(files.trust_file),
                ]  # fmt: skip
                argv += ["--seed", str(args.seed)]  # the graph of rigid:N; keys: the OS
                if args.insecure_key_seed is not None:
                    argv += ["--insecure-key-seed", str(args.insecure_key_seed)]
                if args.lockstep:
                    argv.append("--lockstep")
                if args.deadline_ms is not None:
                    argv += ["--deadline-ms", str(args.deadline_ms)]
                sup.start(child(f"agent{i + 1}", argv, group="agents", may_exit=True), wait=False)
            sup.wait_ready(
                lambda: observer.agents_ready(n),
                AGENTS_READY_S,
                f"{n} agents registered with the edge and warmed up",
            )
            sim_argv = [
                *py, "sim", *common, *rerun_flags, "--world", args.world,
                "--duration", str(args.duration), "--seed", str(args.seed),
                "--state-out", str(state_path),
            ]  # fmt: skip
            if args.lockstep:
                sim_argv.append("--lockstep")
            sim = sup.start(child("sim", sim_argv, may_exit=True), wait=False)
            sup.wait_ready(
                lambda: observer.sim_seen.is_set() or not sim.alive(),
                SIM_READY_S,
                "the world (heform sim)",
            )
            sup.say(
                f"running {args.duration:g} {'simulated' if args.lockstep else 'wall'} seconds"
                f" ({round(args.duration / args.ts)} steps)"
            )
            timeout = args.timeout
            if timeout is None and not args.lockstep:
                timeout = args.duration + 60.0
            status = sup.wait_until(lambda: not sim.alive(), timeout)
            if status == "done" and sim.returncode == 0:
                sup.say("the world ended the run; waiting for the agents to leave")
                if sup.wait_exit([f"agent{i + 1}" for i in range(n)], AGENTS_EXIT_S):
                    status = "done"
                else:
                    status = "agents-timeout"
            elif status == "done":
                status = "failed"
            observer.close()
            observer = None
    except SupervisorError as exc:
        sup.say(f"error: {exc}")
        status = "stopped" if stop.is_set() else "failed"
    except (ZenohConfigError, RerunModeError, OSError, RuntimeError) as exc:  # incl. the viewer
        sup.say(f"error: {exc}")
        status = "failed"
    finally:
        if observer is not None:
            observer.close()
        failed = sup.failed()
        codes = sup.stop_all()
        wall = time.monotonic() - started
    try:
        return _finish(args, sup, scenario, files, (status, codes, failed, wall), viewer)
    finally:
        if viewer is not None:
            viewer.stop()


@dataclass
class RunFiles:
    """Where one run keeps its endpoint, logs, metrics and state."""

    host: str
    port: int
    endpoint: str
    run_dir: Path
    keep_dir: bool
    state_path: Path
    edge_metrics: Path
    agent_metrics: list[Path]
    logs: dict[str, Path] = field(default_factory=dict)

    @property
    def signing_key(self) -> Path:
        """The edge's reply-signing key (secret, 0600)."""
        return self.run_dir / "edge-signing.key"

    @property
    def trust_file(self) -> Path:
        """The agents' trust file: the edge's public key."""
        return self.run_dir / "trusted-edges.txt"


def _make_trust(files: RunFiles) -> None:
    """The edge's signing key (kept if the run dir has one) and the agents' trust file."""
    from agent_client.trust import write_trust_file
    from edge_server.signing import load_or_create_signing_key
    from protocol.auth import format_public_key

    signer = load_or_create_signing_key(files.signing_key)
    write_trust_file(files.trust_file, [format_public_key(signer.public_key)])


def _finish(
    args: argparse.Namespace,
    sup: Any,
    scenario: Any,
    files: RunFiles,
    outcome: tuple[str, dict[str, int], Any, float],
    viewer: Any,
) -> int:
    """Check how the run ended, aggregate and print its metrics; the exit code."""
    from heform.supervisor import port_accepting, read_json
    from protocol.crypto.params import get_preset

    status, codes, failed, wall = outcome
    host, port, endpoint, run_dir = files.host, files.port, files.endpoint, files.run_dir
    if port_accepting(host, port):
        sup.say(f"warning: something still listens on {endpoint}")
    bad = {k: v for k, v in codes.items() if v != 0}
    if status != "done" or bad:
        if failed is not None:
            sup.say(f"{failed.name} exited with code {failed.returncode}")
        sup.say(f"run {status}; exit codes {codes}")
        for name, path in files.logs.items():
            if name in bad or (failed is not None and name == failed.name):
                print(f"--- last lines of {name} ({path}):\n{_tail(path)}", file=sys.stderr)
        if not files.keep_dir:
            sup.say(f"logs kept in {run_dir}")
        return EXIT_INTERRUPTED if status == "stopped" else EXIT_FAILED

    state = read_json(files.state_path)
    agents = [read_json(p) for p in files.agent_metrics]
    out = aggregate(state, agents, scenario.graph.edge_labels)
    params = get_preset(args.preset)
    out.update(
        {
            "graph": scenario.graph.name,
            "preset": args.preset,
            "security_bits": round(params.security.bits, 1),
            "security_bits_he_standard_model": round(params.security.bits_he_standard, 1),
            "demonstration": params.demonstration or params.security.bits < 64,
            "security_note": params.security_note,
            "insecure_key_seed": args.insecure_key_seed,
            "mode": args.mode,
            "world": args.world,
            "lockstep": args.lockstep,
            "ts": args.ts,
            "duration_s": args.duration,
            "wall_time_s": wall,
            "endpoint": endpoint,
            "exit_codes": codes,
            "edge": read_json(files.edge_metrics),
            "agents": [None if a is None else _agent_brief(a) for a in agents],
            "sim": None if state is None else {k: state.get(k) for k in SIM_STATE_KEYS},
            "cpu_s": _cpu_by_role(read_json(files.edge_metrics), agents, state),
        }
    )
    if args.trace_out is not None:
        trace = merge_trace(state, agents, scenario.graph.edge_labels, args.ts)
        args.trace_out.write_text(json.dumps(trace))
        sup.say(f"per-step trace ({trace['steps']} steps) in {args.trace_out}")
    if args.json:
        print(json.dumps(out, sort_keys=True))
    else:
        _print_table(out)
    if viewer is not None and sys.stdin.isatty() and not sup.stop_event.is_set():
        # Interactive: the run is over but the viewer holds it; keep it up until Ctrl-C.
        sup.say(f"rerun web viewer still at {viewer.url} — Ctrl-C to quit")
        sup.stop_event.wait()
    if files.keep_dir:
        sup.say(f"logs, metrics and state in {run_dir}")
    else:
        shutil.rmtree(run_dir, ignore_errors=True)
    return 0

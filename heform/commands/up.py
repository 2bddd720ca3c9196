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
import json
import logging
import shutil
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

from heform.commands._up_files import RunFiles, make_trust, run_files, tail, writable
from heform.commands._up_report import (
    INSECURE_KEYS_WARNING,
    aggregate,
    merge_trace,
    print_table,
    run_report,
)
from heform.supervisor import (
    Child,
    ChildSpec,
    Supervisor,
    SupervisorError,
    free_port,
    port_accepting,
    tcp_endpoint,
)

if TYPE_CHECKING:
    import zenoh

    from heform.commands._up_observer import Observer
    from protocol.control.scenario import Scenario
    from runtime.rerun_sink import WebViewer

# aggregate and merge_trace are this command's public figures (tests, the live fleet).
__all__ = ["HELP", "NAME", "add_arguments", "aggregate", "merge_trace", "run"]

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


# -- before the run: flags, scenario, endpoint, files ------------------------------------------


def _error(text: str) -> int:
    """Print ``heform up: error: text`` on stderr; the exit code of a configuration error."""
    print(f"heform up: error: {text}", file=sys.stderr)
    return EXIT_CONFIG


def _load_scenario(args: argparse.Namespace) -> Scenario | None:
    """The run's scenario, with the preset checked (None after printing why not)."""
    from protocol.control.graphs import GraphError
    from protocol.control.law import ControlGains, GainsError
    from protocol.control.scenario import ScenarioError, build_scenario
    from protocol.crypto.errors import CryptoError
    from protocol.crypto.params import get_preset

    try:
        scenario = build_scenario(args.graph, args.mu, gains=ControlGains(ts=args.ts))
        get_preset(args.preset)
    except (GraphError, ScenarioError, GainsError, CryptoError) as exc:
        _error(str(exc))
        return None
    return scenario


def _flags_problem(args: argparse.Namespace, scenario: Scenario) -> str | None:
    """What is wrong with the agent count, trace file or duration (None: nothing)."""
    n = scenario.graph.n_agents
    n_agents = n if args.agents is None else args.agents
    if n_agents != n:
        return (
            f"--agents {n_agents} but graph {scenario.graph.name!r} has {n} agents (one per robot)"
        )
    if args.trace_out is not None and not writable(args.trace_out):
        return f"cannot write the trace to {args.trace_out}"
    if args.duration <= 0:
        return "--duration must be positive"
    return None


def _router_address(args: argparse.Namespace) -> tuple[str, int] | str:
    """The router's host and port (port 0: a free one), or why it cannot listen there."""
    hostport = tcp_endpoint(args.listen)
    if hostport is None:
        return f"--listen needs tcp/HOST:PORT, got {args.listen}"
    host, port = hostport
    if port == 0:
        port = free_port(host)
    if port_accepting(host, port):
        return f"something already listens on tcp/{host}:{port}"
    return host, port


# -- the supervised run ------------------------------------------------------------------------


@dataclass
class Outcome:
    """How the supervised part of a run ended: status, children's exit codes, wall time."""

    status: str
    codes: dict[str, int]
    failed: Child | None
    wall: float


@dataclass
class Launch:
    """How this run starts its children: interpreter, shared flags, where their logs go."""

    args: argparse.Namespace
    files: RunFiles
    rerun_flags: list[str] = field(default_factory=list)

    @property
    def py(self) -> list[str]:
        """This interpreter's ``heform``."""
        return [sys.executable, "-m", "heform"]

    @property
    def level(self) -> list[str]:
        """Every child's log level (INFO with --verbose)."""
        return ["--log-level", "INFO" if self.args.verbose else "WARNING"]

    @property
    def bus(self) -> list[str]:
        """The router to connect to and the fleet."""
        return ["--connect", self.files.endpoint, "--fleet", self.args.fleet]

    @property
    def common(self) -> list[str]:
        """What the agents and the world share: bus, graph, Ts and mismatches."""
        a = self.args
        return [
            *self.bus, "--graph", a.graph, "--ts", str(a.ts),
            *[x for m in (a.mu or []) for x in ("--mu", m)],
        ]  # fmt: skip

    def child(self, name: str, argv: list[str], **kw: Any) -> ChildSpec:
        """A child spec whose log goes to the run dir (stderr with --verbose)."""
        log_path = self.files.run_dir / f"{name}.log"
        self.files.logs[name] = log_path
        return ChildSpec(
            name=name, argv=argv, log_path=None if self.args.verbose else log_path, **kw
        )


def _rerun_children(
    args: argparse.Namespace, sup: Supervisor
) -> tuple[list[str], WebViewer | None]:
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


def _start_router(sup: Supervisor, launch: Launch) -> None:
    """The router, ready when its port accepts."""
    f = launch.files
    sup.start(
        launch.child(
            "router",
            [*launch.py, "router", "--listen", f.endpoint, *launch.level],
            ready=lambda: port_accepting(f.host, f.port),
            ready_timeout_s=ROUTER_READY_S,
        )
    )


def _start_edge(sup: Supervisor, launch: Launch, observer: Observer) -> None:
    """The edge, ready when its liveliness token appears."""
    a, f = launch.args, launch.files
    edge_argv = [
        *launch.py, "edge", *launch.bus, *launch.level,
        "--workers", str(a.workers), "--pool", a.pool,
        "--metrics-out", str(f.edge_metrics), "--signing-key", str(f.signing_key),
    ]  # fmt: skip
    sup.start(
        launch.child(
            "edge", edge_argv, ready=observer.edge_alive.is_set, ready_timeout_s=EDGE_READY_S
        )
    )


def _agent_argv(launch: Launch, i: int) -> list[str]:
    """Agent ``i``'s command line."""
    a = launch.args
    argv = [
        *launch.py, "agent", "--id", str(i), *launch.common, *launch.level, *launch.rerun_flags,
        "--preset", a.preset, "--mode", a.mode,
        "--on-deadline", a.on_deadline, "--metrics-out", str(launch.files.agent_metrics[i]),
        "--trust", str(launch.files.trust_file),
    ]  # fmt: skip
    argv += ["--seed", str(a.seed)]  # the graph of rigid:N; keys: the OS
    if a.insecure_key_seed is not None:
        argv += ["--insecure-key-seed", str(a.insecure_key_seed)]
    if a.lockstep:
        argv.append("--lockstep")
    if a.deadline_ms is not None:
        argv += ["--deadline-ms", str(a.deadline_ms)]
    return argv


def _start_agents(sup: Supervisor, launch: Launch, observer: Observer, n: int) -> None:
    """The n agents at once, ready when each has registered and warmed up."""
    for i in range(n):
        spec = launch.child(f"agent{i + 1}", _agent_argv(launch, i), group="agents", may_exit=True)
        sup.start(spec, wait=False)
    sup.wait_ready(
        lambda: observer.agents_ready(n),
        AGENTS_READY_S,
        f"{n} agents registered with the edge and warmed up",
    )


def _start_sim(sup: Supervisor, launch: Launch, observer: Observer) -> Child:
    """The world, ready when its status appears (or it has already ended)."""
    a = launch.args
    sim_argv = [
        *launch.py, "sim", *launch.common, *launch.rerun_flags, "--world", a.world,
        "--duration", str(a.duration), "--seed", str(a.seed),
        "--state-out", str(launch.files.state_path),
    ]  # fmt: skip
    if a.lockstep:
        sim_argv.append("--lockstep")
    sim = sup.start(launch.child("sim", sim_argv, may_exit=True), wait=False)
    sup.wait_ready(
        lambda: observer.sim_seen.is_set() or not sim.alive(),
        SIM_READY_S,
        "the world (heform sim)",
    )
    return sim


def _wait_for_end(sup: Supervisor, args: argparse.Namespace, sim: Child, n: int) -> str:
    """Wait until the world ends the run and the agents leave; the run's status."""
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
            return "done"
        return "agents-timeout"
    if status == "done":
        return "failed"
    return status


def _run_observed(sup: Supervisor, launch: Launch, session: zenoh.Session, n: int) -> str:
    """Edge, agents and world, each waited for through an observer; the run's status."""
    from heform.commands._up_observer import Observer

    observer = Observer(session, launch.args.fleet)
    try:
        _start_edge(sup, launch, observer)
        _start_agents(sup, launch, observer, n)
        sim = _start_sim(sup, launch, observer)
        return _wait_for_end(sup, launch.args, sim, n)
    finally:
        observer.close()


def _supervise(
    sup: Supervisor, launch: Launch, stop: threading.Event, n: int
) -> tuple[Outcome, WebViewer | None]:
    """Start everything in order, wait for the run to end, stop everything."""
    from runtime.rerun_sink import RerunModeError
    from runtime.zenoh_config import ZenohConfigError, ZenohOptions, open_session

    started = time.monotonic()
    viewer = None
    status = "failed"
    try:
        launch.rerun_flags, viewer = _rerun_children(launch.args, sup)
        _start_router(sup, launch)
        session = open_session(ZenohOptions(connect=(launch.files.endpoint,)), "client", stop=stop)
        with session:
            status = _run_observed(sup, launch, session, n)
    except SupervisorError as exc:
        sup.say(f"error: {exc}")
        status = "stopped" if stop.is_set() else "failed"
    except (ZenohConfigError, RerunModeError, OSError, RuntimeError) as exc:  # incl. the viewer
        sup.say(f"error: {exc}")
        status = "failed"
    finally:
        failed = sup.failed()
        codes = sup.stop_all()
        wall = time.monotonic() - started
    return Outcome(status, codes, failed, wall), viewer


def run(args: argparse.Namespace) -> int:
    """Start everything, wait for the run to end, stop everything, report."""
    from runtime.process import install_stop_handlers

    scenario = _load_scenario(args)
    if scenario is None:
        return EXIT_CONFIG
    if args.insecure_key_seed is not None:
        print(INSECURE_KEYS_WARNING.format(seed=args.insecure_key_seed), file=sys.stderr)
    problem = _flags_problem(args, scenario)
    if problem is not None:
        return _error(problem)
    address = _router_address(args)
    if isinstance(address, str):
        return _error(address)
    run_dir = args.run_dir or Path(tempfile.mkdtemp(prefix="heform-up-"))
    run_dir.mkdir(parents=True, exist_ok=True)
    stop = threading.Event()
    install_stop_handlers(stop, log)
    sup = Supervisor(stop=stop)
    n = scenario.graph.n_agents
    files = run_files(*address, run_dir, args.run_dir is not None, n)
    try:
        make_trust(files)
    except (OSError, ValueError) as exc:
        return _error(f"the edge's signing key: {exc}")
    outcome, viewer = _supervise(sup, Launch(args, files), stop, n)
    try:
        return _finish(args, sup, scenario, files, outcome, viewer)
    finally:
        if viewer is not None:
            viewer.stop()


# -- after the run -----------------------------------------------------------------------------


def _report_failure(sup: Supervisor, files: RunFiles, outcome: Outcome) -> int:
    """Say how the run failed, show the failed children's last log lines; the exit code."""
    bad = {k: v for k, v in outcome.codes.items() if v != 0}
    failed = outcome.failed
    if failed is not None:
        sup.say(f"{failed.name} exited with code {failed.returncode}")
    sup.say(f"run {outcome.status}; exit codes {outcome.codes}")
    for name, path in files.logs.items():
        if name in bad or (failed is not None and name == failed.name):
            print(f"--- last lines of {name} ({path}):\n{tail(path)}", file=sys.stderr)
    if not files.keep_dir:
        sup.say(f"logs kept in {files.run_dir}")
    return EXIT_INTERRUPTED if outcome.status == "stopped" else EXIT_FAILED


def _hold_viewer(sup: Supervisor, viewer: WebViewer | None) -> None:
    """Interactive: the run is over but the viewer holds it; keep it up until Ctrl-C."""
    if viewer is not None and sys.stdin.isatty() and not sup.stop_event.is_set():
        sup.say(f"rerun web viewer still at {viewer.url} — Ctrl-C to quit")
        sup.stop_event.wait()


def _finish(
    args: argparse.Namespace,
    sup: Supervisor,
    scenario: Scenario,
    files: RunFiles,
    outcome: Outcome,
    viewer: WebViewer | None,
) -> int:
    """Check how the run ended, aggregate and print its metrics; the exit code."""
    if port_accepting(files.host, files.port):
        sup.say(f"warning: something still listens on {files.endpoint}")
    if outcome.status != "done" or any(v != 0 for v in outcome.codes.values()):
        return _report_failure(sup, files, outcome)
    out, state, agents = run_report(args, scenario, files, outcome.codes, outcome.wall)
    if args.trace_out is not None:
        trace = merge_trace(state, agents, scenario.graph.edge_labels, args.ts)
        args.trace_out.write_text(json.dumps(trace))
        sup.say(f"per-step trace ({trace['steps']} steps) in {args.trace_out}")
    if args.json:
        print(json.dumps(out, sort_keys=True))
    else:
        print_table(out)
    _hold_viewer(sup, viewer)
    if files.keep_dir:
        sup.say(f"logs, metrics and state in {files.run_dir}")
    else:
        shutil.rmtree(files.run_dir, ignore_errors=True)
    return 0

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
import json
import subprocess
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Final

from heform.bench._host import host_info, speed_gauge_ms
from heform.supervisor import ChildSpec, Supervisor, SupervisorError, free_port, port_accepting
from runtime.stats import fmt

if TYPE_CHECKING:
    import zenoh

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
#: the bench's fleet, and how it starts the router and edge (this interpreter's heform)
FLEET: Final[str] = "bench"
PY: Final[tuple[str, ...]] = (sys.executable, "-m", "heform")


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


def judge(n_agents: int, preset: str, res: dict[str, Any]) -> dict[str, Any]:
    """The case's target and whether it was met (nothing for a case without a target)."""
    key = (n_agents, preset)
    if key in TARGET_P99_MS:
        target = TARGET_P99_MS[key]
        p99 = res["latency_ms_p99"]
        return {"target": f"p99 <= {target:g} ms", "met": p99 is not None and p99 <= target}
    if key in TARGET_NO_MISS:
        met = res["missed_deadlines"] == 0 and res["results"] > 0
        return {"target": "no missed deadline", "met": met}
    return {}


def run(args: argparse.Namespace) -> int:
    """Start router and edge, run every case, print the figures."""
    try:
        cases = [parse_case(c) for c in args.case] if args.case else list(DEFAULT_CASES)
        check_arguments(args, cases)
    except ValueError as exc:
        print(f"heform bench scale: error: {exc}", file=sys.stderr)
        return 2
    host = host_info()  # before the cases: the gauge should see an idle host
    sup = Supervisor(progress=sys.stderr)
    try:
        results = _run_cases(sup, cases, args)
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
    report = _report(host, args, results)
    if args.json:
        print(json.dumps(report, sort_keys=True))
    else:
        _print_table(results, host)
    return 0


def _run_cases(
    sup: Supervisor, cases: list[tuple[int, str, str | None]], args: argparse.Namespace
) -> list[dict[str, Any]]:
    """A router on a free loopback port, then every case against a fresh edge."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    sup.start(
        ChildSpec(
            "router",
            [*PY, "router", "--listen", endpoint, "--log-level", "WARNING"],
            ready=lambda: port_accepting("127.0.0.1", port),
        )
    )
    return [_one_case(sup, endpoint, case, args) for case in cases]


def _one_case(
    sup: Supervisor, endpoint: str, case: tuple[int, str, str | None], args: argparse.Namespace
) -> dict[str, Any]:
    """Start an edge for the case, drive it, stop the edge; the case's figures."""
    from heform.bench._scale_case import run_case  # zenoh and the agent's cryptography

    n_agents, preset, case_pool = case
    pool = case_pool or args.pool or "thread"
    # A fresh edge per case: its metrics and caches start empty.
    edge_argv = [
        *PY, "edge", "--connect", endpoint, "--fleet", FLEET,
        "--workers", str(args.workers), "--pool", pool,
        "--cache-size", str(max(64, 2 * n_agents)), "--log-level", "WARNING",
    ]  # fmt: skip
    edge = sup.start(
        ChildSpec(
            f"edge-{n_agents}x{preset}",
            edge_argv,
            ready=_edge_alive_probe(endpoint, FLEET),
        )
    )
    sup.say(f"case {n_agents} agents x {preset} (edge: {pool} pool): setting up")
    res = run_case(endpoint, FLEET, n_agents, preset, args)
    res.update(judge(n_agents, preset, res))
    res["edge_pool"] = pool
    res["edge_workers"] = args.workers
    sup.say(
        f"case {n_agents} x {preset}: p50 {fmt(res['latency_ms_p50'])} ms,"
        f" p99 {fmt(res['latency_ms_p99'])} ms, missed {res['missed_deadlines']}"
        f" of {res['ticks']} deadlines"
    )
    sup.stop_child(edge)
    sup.children.remove(edge)
    # This host's speed swings by 2× within an hour: each case says how fast it was.
    res["speed_gauge_ms"] = speed_gauge_ms()
    return res


def _report(
    host: dict[str, Any], args: argparse.Namespace, results: list[dict[str, Any]]
) -> dict[str, Any]:
    """The --json object: host, edge settings, how the load is made, every case."""
    return {
        "kind": "scale",
        "host": host,
        "edge": {"workers": args.workers},
        "load": "one process, one zenoh client session per simulated agent; K/3 copies of the"
        " paper's triangle; one encrypted step per agent re-sent with a fresh seq at the rate,"
        " random phase; router and edge are separate processes on loopback",
        "cases": results,
    }


def _print_table(results: list[dict[str, Any]], host: dict[str, Any]) -> None:
    """One line per case, then the host."""
    print(
        f"{'agents':>6} {'preset':>11} {'pool':>8} {'p50 ms':>8} {'p99 ms':>8}"
        f" {'eval p50':>9} {'missed':>7} {'gauge':>6} {'target':>22} met"
    )
    for r in results:
        print(
            f"{r['agents']:>6} {r['preset']:>11} {r.get('edge_pool', '-'):>8}"
            f" {fmt(r.get('latency_ms_p50')):>8}"
            f" {fmt(r.get('latency_ms_p99')):>8} {fmt(r.get('edge_eval_ms_p50')):>9}"
            f" {r.get('missed_deadlines', '-'):>7} {fmt(r.get('speed_gauge_ms')):>6}"
            f" {r.get('target', '-'):>22}"
            f" {r.get('met', '-')}{' (live)' if r.get('case') == 'live' else ''}"
        )
    print(
        f"host: {host['cpus']} cpus, load {host['loadavg']}, kernels"
        f" {'on' if host['kernels'] else 'off'}, speed gauge {host['speed_gauge_ms']} ms"
    )


def run_live(duration_s: float) -> dict[str, Any]:
    """The whole system in real time (router, edge, world, 3 agents) via ``heform up``."""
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


def _edge_alive_probe(endpoint: str, fleet: str) -> Callable[[], bool]:
    """A readiness condition: the edge's liveliness token is visible through the router."""
    from protocol import keys as K
    from runtime.zenoh_config import ZenohOptions, open_session  # zenoh: only when run

    state: dict[str, zenoh.Session] = {}

    def ready() -> bool:
        if "session" not in state:
            state["session"] = open_session(ZenohOptions(connect=(endpoint,)), "client")
        replies = state["session"].liveliness().get(K.edge_alive_pattern(fleet), timeout=0.5)
        found = any(getattr(r, "ok", None) is not None for r in replies)
        if found:
            state.pop("session").close()
        return found

    return ready


def main(argv: list[str] | None = None) -> int:
    """``python -m heform.bench.scale`` (until ``heform bench`` registers this kind)."""
    parser = argparse.ArgumentParser(prog="heform bench scale", description=HELP)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())

"""``heform agent``: one robot's controller; holds its key, asks the edge, drives the robot."""

from __future__ import annotations

import argparse
import logging
import sys
import threading
from pathlib import Path
from typing import Final

NAME: Final[str] = "agent"
HELP: Final[str] = "Run one agent: encrypt, ask the edge over Zenoh, decrypt, command the robot."

EXIT_CONFIG: Final[int] = 2
EXIT_REGISTER: Final[int] = 3

log = logging.getLogger("heform.agent")


#: the CLI's defaults (agent_client.daemon's, without importing it for --help)
WARM_UP_ROUNDS: Final[int] = 2
MAX_WARM_UP_ROUNDS: Final[int] = 50


def _rounds(text: str) -> int:
    """A round-trip count >= 0 (argparse type)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a round-trip count, got {text!r}") from None
    if not 0 <= value <= MAX_WARM_UP_ROUNDS:
        raise argparse.ArgumentTypeError(
            f"warm-up round trips are 0..{MAX_WARM_UP_ROUNDS}, got {value}"
        )
    return value


def _pool_capacity(text: str) -> int | None:
    """``auto`` (None) or a block count >= 0 (argparse type)."""
    if text.strip().lower() == "auto":
        return None
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a block count or auto, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"a pool capacity is >= 0, got {value}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the agent flags (plus the shared zenoh and rerun flags)."""
    from agent_client.faults import add_fault_arguments
    from runtime.cli_args import add_common_arguments
    from runtime.rerun_sink import add_rerun_arguments
    from runtime.zenoh_config import add_zenoh_arguments

    parser.add_argument(
        "--id", type=int, required=True, metavar="I",
        help="robot index, 0-based as on the wire (the paper's agent 1 is --id 0)",
    )  # fmt: skip
    parser.add_argument(
        "--graph", default="triangle", metavar="NAME",
        help="formation graph: triangle, square-diagonal, hexagon or rigid:N (default triangle)",
    )  # fmt: skip
    parser.add_argument(
        "--preset", default="paper", metavar="NAME",
        help="LWE parameter preset (default paper)",
    )  # fmt: skip
    parser.add_argument(
        "--mode", choices=("evolve", "refresh"), default="evolve",
        help="estimator state: evolve in ciphertext, or refresh (re-encrypt) every step",
    )  # fmt: skip
    parser.add_argument(
        "--mu", action="append", default=None, metavar="TAIL-HEAD=VALUE[@AGENT]",
        help="distance mismatch as for heform simulate (1-based agents; default the paper's)",
    )  # fmt: skip
    parser.add_argument(
        "--no-estimator", action="store_true", help="switch the mismatch estimators off"
    )
    parser.add_argument(
        "--on-deadline", choices=("hold", "stop"), default="hold",
        help="a late or lost result: hold the last command, or stand still (default hold)",
    )  # fmt: skip
    parser.add_argument(
        "--deadline-ms", type=float, default=None, metavar="X",
        help="measurement-to-command deadline (default 0.9·Ts real time, 5000 lockstep)",
    )  # fmt: skip
    parser.add_argument(
        "--lockstep", action="store_true", help="the world waits for every command (lockstep)"
    )
    parser.add_argument(
        "--ts", type=float, default=0.1, metavar="S", help="sampling period (default 0.1)"
    )
    parser.add_argument(
        "--key-file", type=Path, default=None, metavar="PATH",
        help="keep the key seed in PATH (created 0600; refused if group/others can access it)",
    )  # fmt: skip
    parser.add_argument(
        "--seed", type=int, default=0, metavar="S",
        help="world seed: picks the rigid:N graph, as heform sim --seed (default 0; never keys)",
    )  # fmt: skip
    parser.add_argument(
        "--insecure-key-seed", type=int, default=None, metavar="S",
        help="INSECURE: derive the keys from this public seed (as heform simulate"
        " --insecure-key-seed); anyone who knows S decrypts everything; tests only",
    )  # fmt: skip
    parser.add_argument(
        "--trust", type=Path, default=None, metavar="FILE",
        help="act only on replies signed by an edge key listed in FILE (ed25519:<hex> lines;"
        " heform up writes one, heform edge --signing-key PATH writes PATH.pub); required",
    )  # fmt: skip
    parser.add_argument(
        "--insecure-accept-unsigned", action="store_true",
        help="INSECURE: act on unsigned replies (anyone on the bus can steer the robot)",
    )  # fmt: skip
    parser.add_argument(
        "--no-verify", action="store_true",
        help="skip the plaintext check of each result against the integers the agent expects"
        " (range and noise checks stay; see docs/reliability.md)",
    )  # fmt: skip
    parser.add_argument(
        "--register-timeout", type=float, default=30.0, metavar="S",
        help="give up if no edge acknowledges the registration within S seconds (default 30)",
    )  # fmt: skip
    parser.add_argument(
        "--pool-capacity", type=_pool_capacity, default=None, metavar="N|auto",
        help="precompute N Enc2 zero blocks between steps in a background thread (default"
        " auto: two steps' worth, at most 64 MiB; 0: off)",
    )  # fmt: skip
    parser.add_argument(
        "--warm-up", type=_rounds, default=WARM_UP_ROUNDS, metavar="N",
        help=f"encrypted round trips on a made-up measurement after registering, results"
        f" dropped, before declaring the agent ready (default {WARM_UP_ROUNDS}; 0: none)",
    )  # fmt: skip
    add_common_arguments(parser, metrics_of="the agent")
    add_fault_arguments(parser)
    add_rerun_arguments(parser)
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Generate the key, register, run the control loop, write metrics on exit."""
    from agent_client.config import AgentConfig
    from agent_client.daemon import AgentDaemon, run_agent
    from agent_client.edge_client import RegistrationError
    from agent_client.faults import faults_from_args
    from agent_client.keyfile import KeyFileError
    from agent_client.sim_link import SimLink
    from protocol.control.graphs import GraphError
    from protocol.control.scenario import ScenarioError
    from protocol.crypto.errors import CryptoError
    from protocol.crypto.params import get_preset
    from runtime.malloc import retain_freed_buffers
    from runtime.process import install_stop_handlers, setup_logging
    from runtime.rerun_sink import (
        APP_ID,
        RerunModeError,
        agent_process,
        mode_from_args,
        open_recording,
    )
    from runtime.zenoh_config import ZenohConfigError, ZenohOptions, open_session

    retain_freed_buffers()  # the agent encrypts step after step: keep freed buffers
    setup_logging(args.log_level, f"agent[{args.id}]")
    stop = threading.Event()
    install_stop_handlers(stop, log)
    try:
        config = AgentConfig(
            agent_id=args.id,
            fleet=args.fleet,
            graph=args.graph,
            mu=None if args.mu is None else tuple(args.mu),
            preset=args.preset,
            mode=args.mode,
            estimator=not args.no_estimator,
            on_deadline=args.on_deadline,
            deadline_ms=args.deadline_ms,
            lockstep=args.lockstep,
            ts=args.ts,
            seed=args.seed,
            insecure_key_seed=args.insecure_key_seed,
            key_file=args.key_file,
            trust_file=args.trust,
            insecure_accept_unsigned=args.insecure_accept_unsigned,
            verify=not args.no_verify,
            register_timeout_s=args.register_timeout,
            pool_capacity=args.pool_capacity,
            warm_up_rounds=args.warm_up,
            metrics_out=args.metrics_out,
            faults=faults_from_args(args),
        )
        config.scenario()  # refuse a bad graph / mismatch / id before opening anything
        mode = mode_from_args(args)
        get_preset(args.preset)  # an unknown preset is a CryptoError here, before any session
    except (GraphError, ScenarioError, RerunModeError, CryptoError, ValueError) as exc:
        print(f"heform agent: error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    try:
        # zenoh's stock 16 MiB transport pool: large messages use the agent's own (shm.py).
        session = open_session(ZenohOptions.from_args(args), "client", stop=stop)
    except ZenohConfigError as exc:
        print(f"heform agent: error: {exc}", file=sys.stderr)
        return 1
    with (
        session,
        open_recording(
            APP_ID, args.rerun_recording_id, mode, process=agent_process(args.id), announce=False
        ) as sink,
    ):
        try:
            daemon = AgentDaemon(session, config, stop=stop, rerun=sink)
        except (KeyFileError, CryptoError, ValueError) as exc:  # TrustFileError included
            print(f"heform agent: error: {exc}", file=sys.stderr)
            return EXIT_CONFIG
        log.warning("parameter set %s: %s", daemon.params.name, daemon.params.security_note)
        link = SimLink(session, config.fleet, config.agent_id)
        try:
            daemon.watch_edges()
            daemon.register()
            daemon.warm_up()
            daemon.announce_ready()
            run_agent(daemon, link)
        except RegistrationError as exc:
            log.error("%s", exc)
            daemon.write_metrics()
            return EXIT_REGISTER
        finally:
            link.close()
            daemon.close()
        daemon.write_metrics()
        s = daemon.summary()
        log.info(
            "done: %d steps, %d missed deadlines, latency p50/p99 %s/%s ms, mu_hat %s,"
            " decrypt errors %d",
            s["steps"],
            s["missed_deadlines"],
            _fmt(s["latency_ms_p50"]),
            _fmt(s["latency_ms_p99"]),
            {k: round(v, 6) for k, v in s["mu_hat_final"].items()},
            s["decrypt_errors"],
        )
    return 0


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def main(argv: list[str] | None = None) -> int:
    """Parse the agent flags and run (``python -m agent_client``, ``heform agent``)."""
    parser = argparse.ArgumentParser(prog="python -m agent_client", description=HELP)
    add_arguments(parser)
    return run(parser.parse_args(argv))

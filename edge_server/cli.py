"""``heform edge``: the untrusted edge server (evaluates every agent's law on ciphertexts)."""

from __future__ import annotations

import argparse
import logging
import sys
import threading
from pathlib import Path
from typing import Final

NAME: Final[str] = "edge"
HELP: Final[str] = "Run the edge server: evaluate agents' encrypted control laws over Zenoh."

# Flag defaults (the daemon's EdgeConfig uses the same values; kept here so that building the
# CLI parser does not import the protocol stack).
DEFAULT_EDGE_ID: Final[str] = "edge-1"
DEFAULT_WORKERS: Final[int] = 2
DEFAULT_CACHE_SIZE: Final[int] = 256
DEFAULT_STATUS_PERIOD_S: Final[float] = 1.0
# = edge_server.limits.DEFAULT_RATE_PER_S / DEFAULT_RATE_BURST (tests/test_edge_limits.py)
DEFAULT_RATE_PER_S: Final[float] = 200.0
DEFAULT_RATE_BURST: Final[int] = 50

log = logging.getLogger("heform.edge")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the edge flags."""
    from runtime.cli_args import add_common_arguments
    from runtime.zenoh_config import add_zenoh_arguments

    add_common_arguments(parser, metrics_of="the edge")
    parser.add_argument(
        "--edge-id", default=DEFAULT_EDGE_ID, metavar="ID",
        help=f"this edge's id in key expressions (default {DEFAULT_EDGE_ID})",
    )  # fmt: skip
    parser.add_argument(
        "--workers", type=int, default=DEFAULT_WORKERS, metavar="W",
        help=f"parallel evaluations (default {DEFAULT_WORKERS})",
    )  # fmt: skip
    parser.add_argument(
        "--pool", choices=("thread", "process"), default="thread",
        help="worker threads, or one worker process per worker (default thread)",
    )  # fmt: skip
    parser.add_argument(
        "--cache-size", type=int, default=DEFAULT_CACHE_SIZE, metavar="C",
        help=f"registrations (key sets) kept, LRU (default {DEFAULT_CACHE_SIZE})",
    )  # fmt: skip
    parser.add_argument(
        "--status-period", type=float, default=DEFAULT_STATUS_PERIOD_S, metavar="S",
        help=f"seconds between EdgeStatus messages (default {DEFAULT_STATUS_PERIOD_S:g})",
    )  # fmt: skip
    parser.add_argument(
        "--signing-key", type=Path, default=None, metavar="PATH",
        help="Ed25519 key that signs every reply (PKCS#8 PEM, 0600; made with PATH.pub if"
        " missing). Default: a fresh key for this run, its public half logged",
    )  # fmt: skip
    parser.add_argument(
        "--rate-limit", type=float, default=DEFAULT_RATE_PER_S, metavar="R",
        help="requests (steps and registrations) per second and agent id; the excess is dropped"
        f" unanswered and counted as rate_limited (default {DEFAULT_RATE_PER_S:g}; 0: no limit)",
    )  # fmt: skip
    parser.add_argument(
        "--rate-burst", type=int, default=DEFAULT_RATE_BURST, metavar="B",
        help=f"requests an agent id may send at once above its rate (default {DEFAULT_RATE_BURST})",
    )  # fmt: skip
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Open a client session, serve until SIGINT/SIGTERM, drain and exit 0."""
    from edge_server.daemon import EdgeConfig, run_edge
    from edge_server.limits import EDGE_ZENOH_DEFAULTS, cap_malloc_arenas
    from edge_server.signing import load_or_create_signing_key
    from protocol.auth import AuthError, EdgeSigner, format_public_key
    from protocol.wire import ProtocolError
    from runtime.process import install_stop_handlers, setup_logging
    from runtime.zenoh_config import ZenohConfigError, ZenohOptions, open_session

    setup_logging(args.log_level, f"edge[{args.edge_id}]")
    stop = threading.Event()
    install_stop_handlers(stop, log)
    if args.workers < 1 or args.cache_size < 1 or args.status_period <= 0:
        print(
            "heform edge: error: --workers, --cache-size and --status-period must be positive",
            file=sys.stderr,
        )
        return 2
    if args.rate_limit < 0 or args.rate_burst < 1:
        print("heform edge: error: --rate-limit must be >= 0, --rate-burst >= 1", file=sys.stderr)
        return 2
    config = EdgeConfig(
        fleet=args.fleet,
        edge_id=args.edge_id,
        workers=args.workers,
        cache_size=args.cache_size,
        pool=args.pool,
        status_period_s=args.status_period,
        metrics_out=args.metrics_out,
        signing_key=args.signing_key,
        rate_per_s=args.rate_limit,
        rate_burst=args.rate_burst,
    )
    try:
        signer = (
            EdgeSigner.generate()
            if args.signing_key is None
            else load_or_create_signing_key(args.signing_key)
        )
    except AuthError as exc:
        print(f"heform edge: error: {exc}", file=sys.stderr)
        return 2
    log.info("reply-signing key: %s", format_public_key(signer.public_key))
    try:
        cap_malloc_arenas()  # before zenoh's threads exist (edge_server/limits.py)
        options = ZenohOptions.from_args(args)
        session = open_session(options, "client", stop=stop, defaults=EDGE_ZENOH_DEFAULTS)
    except ZenohConfigError as exc:
        print(f"heform edge: error: {exc}", file=sys.stderr)
        return 1
    with session:
        try:
            run_edge(session, config, stop, signer=signer)
        except (ProtocolError, ValueError) as exc:
            print(f"heform edge: error: {exc}", file=sys.stderr)
            return 2
    return 0


def main(argv: list[str] | None = None) -> int:
    """Parse the edge flags and run (``python -m edge_server``, ``heform edge``)."""
    parser = argparse.ArgumentParser(prog="python -m edge_server", description=HELP)
    add_arguments(parser)
    return run(parser.parse_args(argv))

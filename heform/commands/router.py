"""``heform router``: the Zenoh hub of the live system, as a Python session in router mode.

zenohd is not needed: zenoh-python opens a full router. Every other heform process is a client
of it. Scouting (multicast and gossip) is off unless ``--zenoh-config`` turns it on.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
from typing import Final

NAME: Final[str] = "router"
HELP: Final[str] = "Run the Zenoh router every other heform process connects to."

log = logging.getLogger("heform.router")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the router flags (the shared zenoh flags and a log level)."""
    from runtime.cli_args import add_log_level_argument
    from runtime.zenoh_config import add_zenoh_arguments

    add_zenoh_arguments(parser)
    add_log_level_argument(parser)


def run(args: argparse.Namespace) -> int:
    """Open the router session and hold it until SIGINT/SIGTERM."""
    from runtime.process import install_stop_handlers, setup_logging
    from runtime.zenoh_config import ZenohConfigError, ZenohOptions, build_config, describe

    setup_logging(args.log_level, "router")
    stop = threading.Event()
    install_stop_handlers(stop, log)
    import zenoh

    options = ZenohOptions.from_args(args)
    try:
        config = build_config(options, mode="router")
        log.info("starting: %s", describe(config))
        session = zenoh.open(config)
    except (ZenohConfigError, zenoh.ZError) as exc:
        print(f"heform router: error: {exc}", file=sys.stderr)
        return 1
    with session:
        log.info("router %s up", session.zid())
        stop.wait()
    log.info("router stopped")
    return 0

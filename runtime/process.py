"""Process plumbing every daemon shares: logging, stop signals, BLAS thread limits."""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
from typing import Final

log = logging.getLogger("heform")

#: thread-count variables of the BLAS libraries numpy may load
BLAS_THREAD_VARS: Final = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def limit_blas_threads() -> None:
    """One BLAS thread per process unless the environment says otherwise.

    On this project's 2-core targets BLAS threads fighting the other processes of a fleet made
    ×_C at N = 120 16× slower (8 ms instead of 0.5 ms). It only takes effect before numpy is
    first imported, so programs call it first thing (``heform``, ``python -m agent_client``,
    ``python -m edge_server``); importing a library module never sets it.
    """
    for var in BLAS_THREAD_VARS:
        os.environ.setdefault(var, "1")


def setup_logging(level: str, name: str) -> None:
    """One line per record on stderr, prefixed with the program name."""
    logging.basicConfig(
        level=getattr(logging, str(level).upper(), logging.INFO),
        stream=sys.stderr,
        format=f"%(asctime)s {name} %(levelname)s %(name)s: %(message)s",
    )


def install_stop_handlers(stop: threading.Event, logger: logging.Logger | None = None) -> None:
    """SIGINT and SIGTERM set ``stop``; the main thread then shuts down cleanly."""
    out = logger or log

    def handler(signum: int, _frame: object) -> None:
        out.info("received %s, shutting down", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)

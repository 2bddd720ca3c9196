"""Fault injection on the agent's uplink: drop or delay a chosen fraction of step messages.

A lossy or slow radio link between a robot and the edge, reproduced in the agent process so
that tests and experiments need no network emulator: ``heform agent --drop-rate 0.1
--delay-ms 30 --fault-seed 7`` drops 10 % of the StepRequests it publishes and delays every
other one by 30 ms. Only step messages are affected (registrations are rare and retried by
their own loop); the decisions come from a seeded PRNG, so a lockstep run drops the same steps
every time. What the agent does about a lost step is unchanged: it waits until its deadline,
counts a missed deadline and holds (or zeroes) its command.

    >>> cfg = FaultConfig(drop_rate=0.5, seed=1)
    >>> sent = []
    >>> class Pub:
    ...     def put(self, payload: bytes) -> None: sent.append(payload)
    ...     def undeclare(self) -> None: pass
    >>> pub = FaultyPublisher(Pub(), cfg)
    >>> for i in range(10):
    ...     pub.put(bytes([i]))
    >>> pub.stats()["dropped"] + len(sent)
    10
    >>> pub.undeclare()
"""

from __future__ import annotations

import argparse
import contextlib
import heapq
import itertools
import logging
import math
import random
import threading
import time
from dataclasses import dataclass
from typing import Any, Final, Protocol

log = logging.getLogger("heform.agent.faults")

# A delay longer than this is a lost message, not a slow one: refuse it as a configuration.
MAX_DELAY_MS: Final[float] = 60_000.0
# Delayed messages waiting to go out; beyond this the oldest would be dropped (bounded memory).
MAX_IN_FLIGHT: Final[int] = 1024


class Putter(Protocol):
    """What a zenoh publisher offers that this module needs."""

    def put(self, payload: bytes) -> Any:
        """Send one message."""

    def undeclare(self) -> Any:
        """Release the publisher."""


@dataclass(frozen=True)
class FaultConfig:
    """Which fraction of step messages to drop, how long to delay the others."""

    drop_rate: float = 0.0
    delay_ms: float = 0.0
    delay_rate: float = 1.0
    jitter_ms: float = 0.0
    seed: int | None = None

    def __post_init__(self) -> None:
        """Rates in [0, 1], delays finite and in [0, MAX_DELAY_MS]."""
        for name in ("drop_rate", "delay_rate"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"{name} must be in [0, 1], got {v!r}")
        for name in ("delay_ms", "jitter_ms"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= MAX_DELAY_MS):
                raise ValueError(f"{name} must be in [0, {MAX_DELAY_MS:g}] ms, got {v!r}")

    @property
    def active(self) -> bool:
        """True when any message can be dropped or delayed."""
        return self.drop_rate > 0 or (self.delay_rate > 0 and self.delay_ms + self.jitter_ms > 0)

    def describe(self) -> str:
        """One log line."""
        return (
            f"drop {self.drop_rate:.1%} of step messages, delay {self.delay_rate:.0%} of the"
            f" rest by {self.delay_ms:g} ms (+U[0, {self.jitter_ms:g}] ms), seed {self.seed}"
        )


class FaultyPublisher:
    """Wraps a publisher: drops some puts, hands others to a timer thread that sends them late."""

    def __init__(self, inner: Putter, config: FaultConfig) -> None:
        self.inner = inner
        self.config = config
        # Not for secrets: a reproducible stream of fault decisions.
        self._rng = random.Random(config.seed)
        self._heap: list[tuple[float, int, bytes]] = []
        self._order = itertools.count()
        self._cond = threading.Condition()
        self._closed = False
        self.sent = 0
        self.dropped = 0
        self.delayed = 0
        self._thread: threading.Thread | None = None

    def put(self, payload: bytes) -> None:
        """Send, drop or schedule ``payload`` according to the configuration."""
        cfg = self.config
        if cfg.drop_rate > 0 and self._rng.random() < cfg.drop_rate:
            with self._cond:
                self.dropped += 1
            log.debug("fault injection: dropped a step message (%d bytes)", len(payload))
            return
        delay_s = 0.0
        if cfg.delay_rate > 0 and self._rng.random() < cfg.delay_rate:
            delay_s = (cfg.delay_ms + self._rng.uniform(0.0, cfg.jitter_ms)) / 1000.0
        if delay_s <= 0:
            with self._cond:
                self.sent += 1
            self.inner.put(payload)
            return
        with self._cond:
            if self._closed:
                return
            if len(self._heap) >= MAX_IN_FLIGHT:
                heapq.heappop(self._heap)  # the link's buffer overflows: oldest lost
                self.dropped += 1
            heapq.heappush(self._heap, (time.monotonic() + delay_s, next(self._order), payload))
            self.delayed += 1
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._run, name="agent-fault-delay", daemon=True
                )
                self._thread.start()
            self._cond.notify()

    def _run(self) -> None:
        """Send each delayed message when it is due."""
        while True:
            with self._cond:
                while not self._closed and (not self._heap or self._heap[0][0] > time.monotonic()):
                    timeout = None if not self._heap else self._heap[0][0] - time.monotonic()
                    self._cond.wait(timeout)
                if self._closed:
                    return
                _, _, payload = heapq.heappop(self._heap)
                self.sent += 1
            try:
                self.inner.put(payload)
            except Exception as exc:  # the session may be closing: a late message is lost
                log.debug("fault injection: delayed put failed: %s", exc)

    def stats(self) -> dict[str, Any]:
        """Counters for the metrics JSON."""
        with self._cond:
            return {
                "drop_rate": self.config.drop_rate,
                "delay_ms": self.config.delay_ms,
                "delay_rate": self.config.delay_rate,
                "jitter_ms": self.config.jitter_ms,
                "seed": self.config.seed,
                "sent": self.sent,
                "dropped": self.dropped,
                "delayed": self.delayed,
                "pending": len(self._heap),
            }

    def undeclare(self) -> None:
        """Drop what is still delayed, stop the timer thread, release the inner publisher."""
        with self._cond:
            self._closed = True
            self._heap.clear()
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        with contextlib.suppress(Exception):
            self.inner.undeclare()


def wrap(inner: Putter, config: FaultConfig | None) -> Putter:
    """``inner`` itself without faults, else a FaultyPublisher around it."""
    if config is None or not config.active:
        return inner
    log.warning("FAULT INJECTION on the step uplink: %s", config.describe())
    return FaultyPublisher(inner, config)


def fault_stats(publisher: object) -> dict[str, Any] | None:
    """The fault counters of a wrapped publisher, None for a plain one."""
    return publisher.stats() if isinstance(publisher, FaultyPublisher) else None


def add_fault_arguments(parser: argparse.ArgumentParser) -> None:
    """Register --drop-rate, --delay-ms, --delay-rate, --delay-jitter-ms and --fault-seed."""
    group = parser.add_argument_group("fault injection (tests and experiments)")
    group.add_argument(
        "--drop-rate", type=float, default=0.0, metavar="P",
        help="drop this fraction of step messages before they leave (default 0)",
    )  # fmt: skip
    group.add_argument(
        "--delay-ms", type=float, default=0.0, metavar="X",
        help="delay step messages by X ms (default 0)",
    )  # fmt: skip
    group.add_argument(
        "--delay-rate", type=float, default=1.0, metavar="R",
        help="fraction of the kept step messages that are delayed (default 1)",
    )  # fmt: skip
    group.add_argument(
        "--delay-jitter-ms", type=float, default=0.0, metavar="J",
        help="add a uniform random 0..J ms to each delay (default 0)",
    )  # fmt: skip
    group.add_argument(
        "--fault-seed", type=int, default=None, metavar="S",
        help="seed of the fault decisions (default: fresh each run)",
    )  # fmt: skip


def faults_from_args(args: argparse.Namespace) -> FaultConfig | None:
    """The FaultConfig the flags ask for, None when they ask for nothing (ValueError if bad)."""
    cfg = FaultConfig(
        drop_rate=getattr(args, "drop_rate", 0.0),
        delay_ms=getattr(args, "delay_ms", 0.0),
        delay_rate=getattr(args, "delay_rate", 1.0),
        jitter_ms=getattr(args, "delay_jitter_ms", 0.0),
        seed=getattr(args, "fault_seed", None),
    )
    return cfg if cfg.active else None

"""Timing calls for ``heform bench crypto``: medians within a budget, deadlines, predictions.

The fast path is timed by repeated samples within :data:`OURS_BUDGET`. A slow path (the
pure-Python reference, eclib) may take minutes per call at large N: each call is predicted from
the same call at the largest smaller N measured, skipped when the prediction passes the
deadline, and otherwise run once under an alarm before more samples are taken.
"""

from __future__ import annotations

import contextlib
import signal
import statistics
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Final

#: seconds of repeated samples per row for the fast path and for the reference
OURS_BUDGET: Final = 10.0
REF_BUDGET: Final = 20.0

#: a callable that returns the callable to time (its own work untimed)
Setup = Callable[[], Callable[[], object]]


class DeadlinePassed(Exception):
    """A reference or eclib call ran past its deadline."""


@contextlib.contextmanager
def deadline_alarm(seconds: float) -> Iterator[None]:
    """Raise DeadlinePassed in the main thread after ``seconds`` (no-op where alarms are absent)."""
    if (
        not hasattr(signal, "setitimer")
        or threading.current_thread() is not threading.main_thread()
    ):
        yield
        return

    def _alarm(signum: int, frame: object) -> None:
        raise DeadlinePassed

    old = signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def timed(fn: Callable[[], object]) -> tuple[float, object]:
    """Seconds one call of ``fn`` took, and what it returned."""
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def median_time(
    fn: Callable[[], object],
    samples: int,
    budget: float,
    setup: Setup | None = None,
) -> tuple[float, int]:
    """Median of up to ``samples`` timed calls within ``budget`` seconds (at least one).

    With ``setup``, each sample times the callable that ``setup()`` returns (setup untimed).
    """
    times: list[float] = []
    while len(times) < samples and (not times or sum(times) < budget):
        call = setup() if setup else fn
        times.append(timed(call)[0])
    return statistics.median(times), len(times)


class Predictor:
    """Predicts a call's duration from the same call at the largest smaller N measured."""

    def __init__(self, growth: dict[str, int]) -> None:
        self.growth = growth
        self.last: dict[str, tuple[int, float]] = {}

    def predict(self, op: str, n: int) -> float | None:
        """Seconds of one ``op`` call at ``n`` (None before any measurement of ``op``)."""
        seen = self.last.get(op)
        if seen is None:
            return None
        n0, t0 = seen
        return t0 * (n / n0) ** self.growth[op]

    def record(self, op: str, n: int, seconds: float) -> None:
        """Remember one call of ``op`` at ``n`` took ``seconds``."""
        self.last[op] = (n, seconds)

    def skip(self, op: str, n: int, deadline: float) -> str:
        """A reason to skip the call, or ''."""
        est = self.predict(op, n)
        if est is not None and est > deadline:
            self.last[op] = (n, est)  # keep extrapolating from the estimate
            return f"{op}: one call ≈ {est:.0f} s > {deadline:.0f} s"
        return ""


@dataclass
class Slow:
    """A reference/eclib timing: median and samples, or None and why."""

    seconds: float | None = None
    samples: int = 0
    note: str = ""


def slow_time(
    op: str,
    n: int,
    fn: Callable[[], object],
    pred: Predictor,
    deadline: float,
    samples: int,
    setup: Setup | None = None,
) -> tuple[Slow, object]:
    """Time a slow-path call: skip if predicted past the deadline, else one call under an alarm,
    then more samples while the budget lasts. Returns the timing and the first call's result."""
    why = pred.skip(op, n, deadline)
    if why:
        return Slow(note=why), None
    call = setup() if setup else fn
    try:
        with deadline_alarm(deadline):
            first, out = timed(call)
    except DeadlinePassed:
        pred.record(op, n, deadline * 1.01)
        return Slow(note=f"{op}: cut at the {deadline:.0f} s deadline"), None
    pred.record(op, n, first)
    times = [first]
    budget = min(REF_BUDGET, deadline)
    while len(times) < samples and sum(times) + first < budget:
        times.append(timed(setup() if setup else fn)[0])
    return Slow(statistics.median(times), len(times)), out

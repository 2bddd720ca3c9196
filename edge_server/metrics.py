"""The edge's counters and per-step samples, and its CPU time."""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Final

from runtime.stats import percentile

# Per-step metrics kept for percentiles (a ring buffer; older samples fall out).
METRICS_WINDOW: Final[int] = 100_000


@dataclass
class EdgeMetrics:
    """Counters and per-step samples (evaluation time, time in the edge, queue depth)."""

    served: int = 0
    registrations: int = 0
    superseded: int = 0
    errors: dict[str, int] = field(default_factory=dict)
    eval_ms: deque[float] = field(default_factory=lambda: deque(maxlen=METRICS_WINDOW))
    service_ms: deque[float] = field(default_factory=lambda: deque(maxlen=METRICS_WINDOW))
    queue_depth_max: int = 0
    #: requests dropped at intake: over their agent's rate budget (edge_server/limits.py)
    rate_limited: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def error(self, code: str) -> None:
        """Count one error reply."""
        with self.lock:
            self.errors[code] = self.errors.get(code, 0) + 1

    @property
    def error_total(self) -> int:
        """All error replies sent."""
        with self.lock:
            return sum(self.errors.values())

    def summary(self) -> dict[str, Any]:
        """JSON-ready figures."""
        with self.lock:
            ev, sv = list(self.eval_ms), list(self.service_ms)
            return {
                "served": self.served,
                "registrations": self.registrations,
                "superseded": self.superseded,
                "errors": dict(self.errors),
                "eval_ms_p50": percentile(ev, 50),
                "eval_ms_p99": percentile(ev, 99),
                "service_ms_p50": percentile(sv, 50),
                "service_ms_p99": percentile(sv, 99),
                "queue_depth_max": self.queue_depth_max,
                "rate_limited": self.rate_limited,
                "cpu_s": _cpu_seconds(),
            }


def _cpu_seconds() -> float:
    """CPU time of this process (every thread) and of its reaped children (worker processes)."""
    import resource

    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return round(time.process_time() + kids.ru_utime + kids.ru_stime, 3)

"""Resource limits of the edge process against hostile input: largest message, malloc arenas.

* zenoh reassembles a fragmented message completely before the edge sees it, up to its
  ``transport/link/rx/max_message_size`` (1 GiB by default). The protocol's largest message is
  64 MiB (docs/protocol.md §8), so the edge's session drops anything above 65 MiB in the
  transport: no reassembly buffer beyond that size, no reply (a message up to 65 MiB still
  gets its typed ``OVERSIZE``).
* glibc gives every thread that allocates its own malloc arena (up to 8 per core), and each
  arena keeps the space of the largest buffer it ever held; zenoh reassembles in whichever of
  its threads is running. Capping the arenas caps that retention at a couple of maximum-size
  messages (measured in tests/test_fuzz_edge.py; see docs/reliability.md).

* Every agent id has a token bucket (:class:`AgentRateLimiter`): ``rate`` requests per
  second, ``burst`` at once. A request beyond it is dropped at intake, before its payload is
  copied, peeked at or queued, and counted (``rate_limited`` in the edge's metrics); it gets
  no reply, since answering a flood would double it (one error per flooded message, on the
  same bus) and a reply is no use to a sender that does not wait for one. One agent id
  flooding therefore takes at most its own budget of the queue and the workers; everybody
  else's requests go on as before.

    >>> EDGE_RX_MAX_MESSAGE_BYTES > 64 * 1024 * 1024
    True
    >>> now = [0.0]
    >>> limiter = AgentRateLimiter(rate=10.0, burst=2, clock=lambda: now[0])
    >>> [limiter.allow(7) for _ in range(3)], limiter.allow(8)
    ([True, True, False], True)
    >>> now[0] = 0.1  # one request's worth of tokens back
    >>> limiter.allow(7), limiter.allow(7), limiter.limited
    (True, False, 2)
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import Any, Final

from protocol.messages import MAX_AGENT_ID

log = logging.getLogger("heform.edge")

_MiB: Final[int] = 1024 * 1024
# The protocol's 64 MiB limit plus room for zenoh's own headers and the key expression.
EDGE_RX_MAX_MESSAGE_BYTES: Final[int] = 65 * _MiB
# zenoh settings of the edge's session, for keys a --zenoh-config file leaves unset.
EDGE_ZENOH_DEFAULTS: Final[dict[str, Any]] = {
    "transport/link/rx/max_message_size": EDGE_RX_MAX_MESSAGE_BYTES,
}
# malloc arenas of the edge process (glibc's M_ARENA_MAX; its default is 8 per core).
MALLOC_ARENAS: Final[int] = 2
M_ARENA_MAX: Final[int] = -8  # from glibc's malloc.h
# Per-agent request budget (registrations and steps together). An agent has one step in flight
# and re-sends it after 1 s, 2 s, …; a lockstep run goes as fast as its round trips, ~30-60
# steps/s per agent on the 2-core host. 200/s is a step every 5 ms sustained, at or below the
# round trip of the smallest step on loopback, so a well-behaved agent never reaches it.
DEFAULT_RATE_PER_S: Final[float] = 200.0
DEFAULT_RATE_BURST: Final[int] = 50
# Log a rate-limited agent at most this often (a flood must not flood the log either).
RATE_LOG_PERIOD_S: Final[float] = 10.0


def cap_malloc_arenas(arenas: int = MALLOC_ARENAS) -> bool:
    """Limit glibc's malloc arenas (call before zenoh starts its threads); False elsewhere.

    The edge deliberately does not keep freed buffers in its heap as agents do
    (``runtime/malloc.py``): it made a 26 MB N = 120 step cheaper (p99 81–111 → 62–77 ms in
    ``heform bench scale``), but raised the fuzz test's memory growth to 188 MiB in one run,
    above its 162 MiB bound.
    """
    from runtime.malloc import mallopt

    ok = mallopt(M_ARENA_MAX, arenas)
    log.debug("malloc arenas capped at %d: %s", arenas, ok)
    return ok


class AgentRateLimiter:
    """A token bucket per agent id: ``rate`` tokens a second up to ``burst``; one per request.

    O(1) per request and bounded memory: buckets are kept in last-use order, and each call
    first forgets up to two of the oldest that have been idle long enough to be full again
    (a full bucket and no bucket admit the same), so the map holds only ids active within
    the last ``burst / rate`` seconds, and never more than the id range (0..MAX_AGENT_ID).
    Thread-safe (the register and step subscribers call it from different zenoh threads).
    """

    def __init__(
        self,
        rate: float = DEFAULT_RATE_PER_S,
        burst: int = DEFAULT_RATE_BURST,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not rate > 0 or burst < 1:
            raise ValueError(f"rate must be > 0 and burst >= 1, got {rate} and {burst}")
        self.rate = float(rate)
        self.burst = int(burst)
        self._refill_s = self.burst / self.rate  # empty → full
        self._clock = clock
        self._lock = threading.Lock()
        self._buckets: OrderedDict[int, tuple[float, float]] = OrderedDict()  # id → tokens, t
        self._logged: dict[int, float] = {}
        #: requests refused so far (all agents)
        self.limited = 0

    def allow(self, agent_id: int) -> bool:
        """Take one token of ``agent_id``'s bucket: False (and counted) if it is empty."""
        if not 0 <= agent_id <= MAX_AGENT_ID:
            raise ValueError(f"agent id {agent_id} outside 0..{MAX_AGENT_ID}")
        with self._lock:
            now = self._clock()
            for _ in range(2):  # amortised pruning: at most one new entry per call
                if not self._buckets:
                    break
                oldest, (_, t) = next(iter(self._buckets.items()))
                if now - t < self._refill_s or oldest == agent_id:
                    break
                del self._buckets[oldest]
            entry = self._buckets.pop(agent_id, None)
            if entry is None:
                tokens = float(self.burst)
            else:
                tokens, t = entry
                tokens = min(float(self.burst), tokens + max(0.0, now - t) * self.rate)
            ok = tokens >= 1.0
            if ok:
                tokens -= 1.0
            else:
                self.limited += 1
            self._buckets[agent_id] = (tokens, now)  # to the end: the most recently used
            if ok:
                return True
            last = self._logged.get(agent_id)
            if last is not None and now - last < RATE_LOG_PERIOD_S:
                return False
            self._logged[agent_id] = now
            if len(self._logged) > 1024:  # a flood over many ids: keep the log bounded too
                self._logged = {agent_id: now}
        log.warning(
            "agent %d exceeds %g requests/s (burst %d): dropping its excess requests"
            " (logged at most every %g s)",
            agent_id,
            self.rate,
            self.burst,
            RATE_LOG_PERIOD_S,
        )
        return False

    def tracked(self) -> int:
        """Buckets currently kept (for tests and metrics)."""
        with self._lock:
            return len(self._buckets)

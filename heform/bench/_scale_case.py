"""One case of the scale bench: K simulated agents driven at the rate against a running edge.

The load generator is one thread with a heap of due ticks (random phase per agent, as
independent robots would have). Timing starts after a warm-up; periods the generator itself
slept through are skipped, not fired in a burst. Only the bench's ``run`` imports this module.
"""

from __future__ import annotations

import heapq
import math
import random
import time
from argparse import Namespace
from dataclasses import dataclass
from typing import Any, Final

import zenoh

from heform.bench._scale_agent import SimAgent
from protocol.crypto.params import get_preset
from runtime.stats import percentile
from runtime.zenoh_config import ZenohOptions, open_session

# Requests before this are not timed (zenoh routes, caches and allocators warm up).
WARMUP_S: Final[float] = 1.0
# ... and until every agent has had this many results (the first N = 120 round trips of a
# fresh edge can outlast the second: timing then began with requests of the warm-up in flight)
WARMUP_RESULTS: Final[int] = 2
# the warm-up gives up waiting for them after this long and times what there is
WARMUP_MAX_S: Final[float] = 10.0
# After the last tick, results still in flight get this long to arrive.
TAIL_S: Final[float] = 2.0


@dataclass
class Schedule:
    """The load generator's clock: the timed window (the warm-up may push it) and skips."""

    start: float
    period: float
    duration: float
    timed_from: float = 0.0
    end: float = 0.0
    timing: bool = False
    skipped: int = 0

    def __post_init__(self) -> None:
        self.timed_from = self.start + WARMUP_S
        self.end = self.timed_from + self.duration

    def warm_up(self, when: float, agents: list[SimAgent]) -> None:
        """Open the timed window at ``when`` once every agent has had its warm-up results."""
        if self.timing or when < self.timed_from:
            return
        if when < self.start + WARMUP_MAX_S:
            with_results = all(a.answered >= WARMUP_RESULTS for a in agents)
            if not with_results:  # warm-up still in flight: time from a period later
                self.timed_from = when + self.period
                self.end = self.timed_from + self.duration
                return
        self.timing = True
        for a in agents:
            with a.lock:
                a.timing = True

    def next_tick(self, when: float) -> float:
        """The tick after ``when``, past any periods the generator slept through."""
        # A robot whose clock stalled does not fire the periods it slept through in a
        # burst: skip them (counted; the load generator's own stall, not the edge's).
        nxt = when + self.period
        behind = time.perf_counter() - nxt
        if behind > 0:
            k = math.ceil(behind / self.period)
            nxt += k * self.period
            self.skipped += k if self.timing else 0
        return nxt


def open_agents(
    endpoint: str,
    fleet: str,
    n_agents: int,
    preset: str,
    args: Namespace,
    agents: list[SimAgent],
    sessions: list[zenoh.Session],
) -> None:
    """Open one client session per agent and set it up (into the caller's lists, to close)."""
    period = 1.0 / args.rate
    for i in range(n_agents):
        # Stock zenoh pool, as heform agent: the requests go through SimAgent's own (_put).
        s = open_session(ZenohOptions(connect=(endpoint,)), "client")
        sessions.append(s)
        a = SimAgent(i, s, fleet, preset, deadline_s=period)
        a.setup(args.seed)
        agents.append(a)


def drive(agents: list[SimAgent], args: Namespace) -> Schedule:
    """Tick every agent at the rate until the timed window has passed."""
    period = 1.0 / args.rate
    rnd = random.Random(args.seed)
    clock = Schedule(time.perf_counter() + 0.2, period, args.duration)
    heap = [(clock.start + rnd.uniform(0, period), i) for i in range(len(agents))]
    heapq.heapify(heap)
    while heap:
        when, i = heapq.heappop(heap)
        if when >= clock.end:
            continue
        delay = when - time.perf_counter()
        if delay > 0:
            time.sleep(delay)  # the load generator's clock: a tick is due at ``when``
        clock.warm_up(when, agents)
        agents[i].tick()
        heapq.heappush(heap, (clock.next_tick(when), i))
    return clock


def drain(agents: list[SimAgent]) -> None:
    """Let in-flight results arrive (bounded): each agent's last request; count the rest."""
    tail_end = time.perf_counter() + TAIL_S
    while time.perf_counter() < tail_end and any(a.outstanding is not None for a in agents):
        time.sleep(0.01)
    for a in agents:
        with a.lock:
            a.timing = False
            if a.outstanding is not None:
                a.missed += 1  # never answered


def figures(
    agents: list[SimAgent], preset: str, args: Namespace, setup_s: float, clock: Schedule
) -> dict[str, Any]:
    """The case's report: counts, latency and edge evaluation percentiles, how requests left."""
    lat = [x for a in agents for x in a.latencies_ms]
    ev = [x for a in agents for x in a.eval_ms]
    return {
        "agents": len(agents),
        "preset": preset,
        "N": get_preset(preset).n,
        "rate_hz": args.rate,
        "duration_s": args.duration,
        "setup_s": round(setup_s, 2),
        "ticks": sum(a.ticks for a in agents),
        "requests": sum(a.requests for a in agents),
        "results": sum(a.results for a in agents),
        "missed_deadlines": sum(a.missed for a in agents),
        "generator_skipped_ticks": clock.skipped,
        "warmup_s": round(clock.timed_from - clock.start, 2),
        "latency_ms_p50": percentile(lat, 50),
        "latency_ms_p99": percentile(lat, 99),
        "latency_ms_max": max(lat) if lat else None,
        "edge_eval_ms_p50": percentile(ev, 50),
        "edge_eval_ms_p99": percentile(ev, 99),
        "decrypt_errors": sum(a.decrypt_errors for a in agents),
        "errors": sum(a.errors for a in agents),
        # how the requests left: through the agents' shared memory, or copied by zenoh
        "shm_puts": sum(a.shm.shm_puts for a in agents if a.shm is not None),
        "copied_puts": sum(a.shm.copied_puts if a.shm is not None else a.requests for a in agents),
    }


def run_case(
    endpoint: str, fleet: str, n_agents: int, preset: str, args: Namespace
) -> dict[str, Any]:
    """Open K sessions, register K agents, drive them at the rate, collect the figures."""
    agents: list[SimAgent] = []
    sessions: list[zenoh.Session] = []
    t_setup = time.perf_counter()
    try:
        open_agents(endpoint, fleet, n_agents, preset, args, agents, sessions)
        setup_s = time.perf_counter() - t_setup
        clock = drive(agents, args)
        drain(agents)
    finally:
        for a in agents:
            a.close()
        for s in sessions:
            s.close()
    return figures(agents, preset, args, setup_s, clock)

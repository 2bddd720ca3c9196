"""Faults of the live system: kill -9 and restart the edge or an agent, two edge replicas with
takeover, a frozen (SIGSTOP) edge detected by lease expiry. Real processes on loopback.

Measured figures (takeover, detection times, missed deadlines) are printed (``pytest -s``) and
reported in docs/reliability.md.
"""

from __future__ import annotations

import logging
import math
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import msgpack
import pytest
from live_fleet import Fleet, assert_converged, fleet_dir, wait_until

from edge_server.replicas import (
    GAP_S,
    HANDOVER_TEXT,
    ReplicaSet,
    peek_seq,
    rendezvous_owner,
)
from protocol.wire import ErrorCode, ProtocolError

AGENTS: Final[tuple[int, ...]] = (0, 1, 2)
# Lockstep agents with this deadline (ms) notice a dead edge within a second.
KILL_DEADLINE_MS: Final[float] = 1000.0
TAKEOVER_BOUND_S: Final[float] = 1.0
LEASE_MS: Final[int] = 1000


def _report(what: str, **figures: object) -> None:
    """One line of measured figures (visible with ``pytest -s``)."""
    print(f"[reliability] {what}: " + ", ".join(f"{k}={v}" for k, v in figures.items()))


# -- rendezvous hashing and the replica state machine, in process -----------------------------


def test_rendezvous_spreads_agents_and_moves_only_the_departed_share() -> None:
    replicas = {f"edge-{i}" for i in range(4)}
    agents = range(2000)
    before = {a: rendezvous_owner(replicas, "f", a) for a in agents}
    counts = {e: sum(1 for o in before.values() if o == e) for e in replicas}
    assert all(400 <= n <= 600 for n in counts.values()), counts  # 500 each, binomial spread
    after = {a: rendezvous_owner(replicas - {"edge-2"}, "f", a) for a in agents}
    moved = {a for a in agents if before[a] != after[a]}
    assert moved == {a for a in agents if before[a] == "edge-2"}  # nobody else's agent moves
    back = {a: rendezvous_owner(replicas, "f", a) for a in agents}
    assert back == before  # a returning replica takes back exactly its share


@pytest.mark.parametrize(
    "payload",
    [b"", b"\xc1", b"\x80", b"\xdf\xff\xff\xff\xff", b"\xc6\xff\xff\xff\xff",
     msgpack.packb({"seq": -1}), msgpack.packb({"seq": 2**64 - 1}), msgpack.packb({"seq": "7"}),
     msgpack.packb([1, 2, 3]), msgpack.packb({"seq": True})],
)  # fmt: skip
def test_peek_seq_refuses_hostile_bytes(payload: bytes) -> None:
    assert peek_seq(payload) is None


def test_peek_seq_reads_a_canonical_step() -> None:
    data = msgpack.packb({"v": 1, "type": "step", "agent_id": 3, "key_set_id": "a" * 64,
                          "seq": 2**40, "mode": "evolve", "edges": [b"x" * 100_000]})  # fmt: skip
    assert peek_seq(data) == 2**40


class _FakeInfo:
    def routers_zid(self) -> list[str]:
        return ["router"]


@dataclass
class _FakeSample:
    key_expr: str
    kind: Any


@dataclass
class _Harness:
    """A ReplicaSet driven by hand: fake clock, recorded callbacks, no zenoh session."""

    me: str = "edge-a"
    now: float = 100.0
    cpu: float = 0.0
    errors: list[tuple[int, ProtocolError]] = field(default_factory=list)
    requeued: list[tuple[str, int, bytes]] = field(default_factory=list)
    rs: ReplicaSet = field(init=False)

    def __post_init__(self) -> None:
        session: Any = type("S", (), {"info": _FakeInfo()})()
        self.rs = ReplicaSet(
            session, "f", self.me, settle_s=0.25,
            clock=lambda: self.now, cpu_clock=lambda: self.cpu,
            reply_error=lambda a, e: self.errors.append((a, e)),
            requeue=lambda k, a, p: self.requeued.append((k, a, p)),
        )  # fmt: skip

    def advance(self, dt: float, step_s: float = 0.05) -> None:
        """Move the clock forward, ticking like the tick thread (and using some CPU)."""
        for _ in range(round(dt / step_s)):
            self.now += step_s
            self.cpu += step_s / 2
            self.rs.tick()

    def token(self, edge: str, put: bool) -> None:
        import zenoh

        kind = zenoh.SampleKind.PUT if put else zenoh.SampleKind.DELETE
        self.rs._on_token(_FakeSample(f"heform/f/edge/{edge}/alive", kind))


def _step(seq: int) -> bytes:
    return msgpack.packb({"v": 1, "type": "step", "agent_id": 0, "seq": seq})


def _agent_owned_by(owner: str, members: set[str], but_not: str | None = None) -> int:
    for a in range(1000):
        if rendezvous_owner(members, "f", a) == owner and (
            but_not is None or rendezvous_owner(members - {owner}, "f", a) != but_not
        ):
            return a
    raise AssertionError("no such agent")


def test_a_starting_replica_holds_steps_until_settled_then_serves_them() -> None:
    h = _Harness()
    assert h.rs.admit("register", 7, b"reg")  # registrations: at once (idempotent)
    assert not h.rs.admit("step", 7, _step(11))  # steps: held while settling
    h.advance(0.3)
    assert h.requeued == [("step", 7, _step(11))] and not h.errors
    assert h.rs.admit("step", 7, _step(12))


def test_a_held_step_replaced_by_a_newer_one_is_dropped_without_a_reply() -> None:
    # Settling holds one step per agent, the newest; an older one may have been answered by
    # the replica that served the agent meanwhile, so it gets no second reply from here.
    h = _Harness()
    assert not h.rs.admit("step", 7, _step(11))
    assert not h.rs.admit("step", 7, _step(12))
    h.advance(0.3)
    assert h.requeued == [("step", 7, _step(12))] and not h.errors


def test_peek_seq_reads_past_a_short_prefix() -> None:
    # seq after a large bin (not the canonical order): found by reading the whole message
    data = msgpack.packb({"v": 1, "blob": b"x" * 5000, "seq": 77})
    assert peek_seq(data) == 77 and peek_seq(data[:3000]) is None


def test_the_new_owner_answers_the_departed_replicas_pending_step() -> None:
    h = _Harness()
    h.token("edge-b", put=True)
    h.advance(0.3)
    theirs = _agent_owned_by("edge-b", {"edge-a", "edge-b"})
    ours = _agent_owned_by("edge-a", {"edge-a", "edge-b"})
    assert h.rs.admit("step", ours, _step(1))
    assert not h.rs.admit("step", theirs, _step(41))  # edge-b's agent: dropped, seq kept
    assert not h.rs.admit("register", theirs, b"reg")
    h.token("edge-b", put=False)  # edge-b dies
    assert not h.rs.admit("step", theirs, _step(42))  # ours now, but not settled: held
    assert h.rs.admit("step", ours, _step(2))  # our own agents never pause
    h.advance(0.3)
    assert h.requeued == [("step", theirs, _step(42))]  # the newest, held one is served
    h.token("edge-b", put=True)
    h.advance(0.3)
    assert not h.rs.admit("step", theirs, _step(43))  # edge-b is back: stop at once
    h.token("edge-b", put=False)
    h.advance(0.3)
    assert [(a, e.code, e.seq, e.message) for a, e in h.errors] == [
        (theirs, ErrorCode.UNKNOWN_KEY_SET, 43, HANDOVER_TEXT)
    ]


def test_a_joining_replica_waits_for_the_others_to_see_it() -> None:
    h = _Harness(me="edge-b")
    h.advance(0.3)
    theirs = _agent_owned_by("edge-a", {"edge-a", "edge-b"})
    assert h.rs.admit("step", theirs, _step(1))  # alone: serves everyone
    h.token("edge-a", put=True)
    assert not h.rs.admit("step", theirs, _step(2))  # edge-a took it: stop at once


def test_a_starved_but_running_replica_keeps_serving() -> None:
    h = _Harness()
    h.advance(0.3)
    h.now += GAP_S + 1.0  # a late tick, but the process was busy (CPU time went on)
    h.cpu += 1.0
    assert h.rs.admit("step", 3, _step(1))
    h.advance(0.1)
    assert h.rs.counters.resettles == 0


def test_own_token_lost_and_back_means_resettle() -> None:
    h = _Harness()
    h.token("edge-a", put=True)
    h.advance(0.3)
    assert h.rs.admit("step", 3, _step(1))
    h.token("edge-a", put=False)  # the router dropped our session
    assert not h.rs.admit("step", 3, _step(2))
    h.token("edge-a", put=True)
    assert not h.rs.admit("step", 3, _step(3))  # others must see us first
    h.advance(0.3)
    assert h.rs.admit("step", 3, _step(4))
    assert [r[2] for r in h.requeued] == [_step(3)]


def test_a_frozen_replica_resettles_before_serving() -> None:
    h = _Harness()
    h.advance(0.3)
    assert h.rs.admit("step", 3, _step(1))
    h.now += GAP_S + 1.0  # SIGSTOP .. SIGCONT: no tick ran
    assert not h.rs.admit("step", 3, _step(2))  # others may have taken over meanwhile
    h.advance(0.1)
    assert not h.rs.admit("step", 3, _step(3))
    h.advance(0.3)
    assert h.rs.admit("step", 3, _step(4))
    assert h.rs.counters.resettles == 1


# -- live runs -------------------------------------------------------------------------------


def _start_triangle(f: Fleet, *agent_extra: str, duration: float = 30.0) -> None:
    """Agents 0..2 and the lockstep pymunk world (router and edges already up)."""
    f.start_agents(3, *agent_extra)
    f.start_sim(duration=duration)


def _results_from(f: Fleet, agent: int, edge_id: str, after: float, before: float) -> int:
    with f.obs.lock:
        return sum(1 for t, a, _, e in f.obs.results if a == agent and e == edge_id
                   and after < t < before)  # fmt: skip


def test_edge_kill9_and_restart_agents_ride_through(tmp_path: Path) -> None:
    """kill -9 the only edge at step 100 and start a new one: missed deadlines, bounded."""
    with fleet_dir(tmp_path) as f:
        f.start_router()
        f.start_edge()
        _start_triangle(f, "--deadline-ms", str(KILL_DEADLINE_MS))
        f.wait_sim_t(100)
        t_kill = f.procs["edge-1"].kill9()
        f.start_edge()  # the same id: a restarted edge with an empty cache
        t_up = f.obs.token_time("edge-1", "PUT", t_kill)
        assert t_up is not None
        wait_until(lambda: all(f.obs.first_result(a, t_up) for a in AGENTS), 30, "served again")
        served = [f.obs.first_result(a, t_up) for a in AGENTS]
        out = f.finish()
    downtime = t_up - t_kill
    missed = [a["missed_deadlines"] for a in out["agents"]]
    bound = math.ceil(downtime / (KILL_DEADLINE_MS / 1000)) + 2
    _report(
        "edge kill -9 + restart",
        downtime_s=round(downtime, 2),
        back_s=[round(t - t_kill, 2) for t in served if t],
        missed=missed,
        bound=bound,
        registrations=[a["registrations"] for a in out["agents"]],
    )
    # An agent whose step was in flight at the kill misses that one; one that was waiting for
    # the world may get its next step through the new edge and miss none.
    assert sum(missed) >= 1 and all(m <= bound for m in missed), (missed, bound)
    assert all(a["registrations"] >= 2 for a in out["agents"])
    assert out["steps"] == 300
    assert_converged(out, tol_mu=2e-3, tol_d=2e-3)


def _replica_ids() -> tuple[str, str]:
    """Two edge ids that split the triangle's three agents between them."""
    a, b = "edge-a", "edge-b"
    owners = {rendezvous_owner({a, b}, "default", i) for i in AGENTS}
    assert owners == {a, b}
    return a, b


def _owned(edge: str, members: set[str]) -> list[int]:
    return [i for i in AGENTS if rendezvous_owner(members, "default", i) == edge]


def _check_replies(f: Fleet) -> None:
    """No seq got two results; every step got a reply; a result never came from a non-owner."""
    assert f.obs.duplicate_results() == []
    # The last step of a run may still be in flight when the world says done; none before it.
    missing = f.obs.unanswered_steps(AGENTS)
    assert len(missing) <= len(AGENTS), missing
    with f.obs.lock:
        errors = [(a, c, m) for _, a, c, _, m in f.obs.errors]
    assert all(c in ("UNKNOWN_KEY_SET", "UNKNOWN_AGENT") for _, c, _ in errors), errors


def test_two_replicas_take_over_a_killed_one_within_a_second(tmp_path: Path) -> None:
    """Each agent is served by one replica; kill -9 one, the other serves its agents."""
    a, b = _replica_ids()
    both = {a, b}
    with fleet_dir(tmp_path) as f:
        f.start_router()
        f.start_edge(a)
        f.start_edge(b)
        _start_triangle(f, duration=40.0)
        f.wait_sim_t(80)
        victim = max(both, key=lambda e: len(_owned(e, both)))
        survivor = (both - {victim}).pop()
        moved = _owned(victim, both)
        t0 = time.monotonic()
        for i in AGENTS:  # before the kill every agent is served by its owner only
            owner = rendezvous_owner(both, "default", i)
            assert _results_from(f, i, owner, 0, t0) > 50
            assert _results_from(f, i, (both - {owner}).pop(), 0, t0) == 0
        t_kill = f.procs[victim].kill9()
        wait_until(
            lambda: all(f.obs.first_result(i, t_kill, survivor) for i in moved), 10, "takeover"
        )
        takeover = [f.obs.first_result(i, t_kill, survivor) - t_kill for i in moved]  # type: ignore[operator]
        t_gone = f.obs.token_time(victim, "DELETE", t_kill)
        f.wait_sim_t(f.obs.sim_t + 50)
        t_back = time.monotonic()
        f.start_edge(victim)  # it comes back and takes its share again
        t_up = f.obs.token_time(victim, "PUT", t_back)
        assert t_up is not None
        wait_until(lambda: all(f.obs.first_result(i, t_up, victim) for i in moved), 10, "handback")
        handback = [f.obs.first_result(i, t_up, victim) - t_up for i in moved]  # type: ignore[operator]
        out = f.finish()
        _check_replies(f)
    _report(
        "replica takeover",
        victim=victim,
        agents_moved=moved,
        token_gone_s=None if t_gone is None else round(t_gone - t_kill, 3),
        takeover_s=[round(x, 3) for x in takeover],
        handback_s=[round(x, 3) for x in handback],
        missed=[m["missed_deadlines"] for m in out["agents"]],
    )
    assert max(takeover) < TAKEOVER_BOUND_S, takeover
    assert out["missed_deadlines"] == 0  # lockstep: the handover fits in one deadline
    assert_converged(out)


def test_agent_kill9_and_restart_makes_a_new_key_and_rejoins(tmp_path: Path) -> None:
    """kill -9 agent 0 (paper's agent 1, biased) at step 100; a fresh one re-converges."""
    with fleet_dir(tmp_path) as f:
        f.start_router()
        f.start_edge()
        _start_triangle(f, duration=40.0)
        f.wait_sim_t(100)
        with f.obs.lock:
            old_ksid = next(k for _, a, k, _ in f.obs.acks if a == 0)
        t_kill = f.procs["agent0"].kill9()
        f.start_agent(0, seed=None)  # no --seed, no key file: a brand-new key
        wait_until(lambda: f.obs.acked([0], t_kill), 60, "agent 0 registered again")
        with f.obs.lock:
            t_ack, new_ksid = next((t, k) for t, a, k, _ in f.obs.acks if a == 0 and t > t_kill)
        wait_until(lambda: f.obs.first_result(0, t_ack) is not None, 30, "agent 0 stepping")
        t_result = f.obs.first_result(0, t_ack)
        out = f.finish()
        f.stop("edge-1")
        edge = f.edge_metrics()
    _report(
        "agent kill -9 + restart",
        rejoin_s=round(t_result - t_kill, 2),  # type: ignore[operator]
        steps_after=out["agents"][0]["steps"],
        mu_hat=out["mu_hat_final"],
    )
    assert new_ksid != old_ksid
    assert out["agents"][0]["key_set_id"] == new_ksid
    assert out["agents"][0]["steps"] >= 290 and out["agents"][0]["decrypt_errors"] == 0
    assert edge is not None and edge["registrations"] >= 4  # the new key set replaced the old
    assert out["steps"] == 400
    assert_converged(out, tol_mu=2e-3, tol_d=2e-3)


def test_frozen_edge_is_detected_by_lease_expiry(tmp_path: Path) -> None:
    """SIGSTOP a replica: its token goes after the lease, the other takes over; SIGCONT."""
    a, b = _replica_ids()
    both = {a, b}
    lease = tmp_path / "lease.json5"
    lease.write_text(f"{{transport: {{link: {{tx: {{lease: {LEASE_MS}, keep_alive: 4}}}}}}}}\n")
    with fleet_dir(tmp_path) as f:
        f.start_router()
        for e in (a, b):
            f.start_edge(e, "--zenoh-config", str(lease))
        _start_triangle(f, duration=40.0)
        f.wait_sim_t(80)
        victim = max(both, key=lambda e: len(_owned(e, both)))
        survivor = (both - {victim}).pop()
        moved = _owned(victim, both)
        t_stop = f.procs[victim].signal(signal.SIGSTOP)
        wait_until(lambda: f.obs.token_time(victim, "DELETE", t_stop) is not None, 10,
                   "token gone")  # fmt: skip
        detected = f.obs.token_time(victim, "DELETE", t_stop) - t_stop  # type: ignore[operator]
        wait_until(
            lambda: all(f.obs.first_result(i, t_stop, survivor) for i in moved), 10, "takeover"
        )
        takeover = [f.obs.first_result(i, t_stop, survivor) - t_stop for i in moved]  # type: ignore[operator]
        f.wait_sim_t(f.obs.sim_t + 30)
        t_cont = f.procs[victim].signal(signal.SIGCONT)
        wait_until(lambda: f.obs.token_time(victim, "PUT", t_cont) is not None, 10,
                   "token back")  # fmt: skip
        back = f.obs.token_time(victim, "PUT", t_cont) - t_cont  # type: ignore[operator]
        wait_until(
            lambda: all(f.obs.first_result(i, t_cont, victim) for i in moved), 10, "handback"
        )
        handback = [f.obs.first_result(i, t_cont, victim) - t_cont for i in moved]  # type: ignore[operator]
        out = f.finish()
        _check_replies(f)
    _report(
        "frozen edge (SIGSTOP)",
        lease_ms=LEASE_MS,
        token_gone_s=round(detected, 3),
        takeover_s=[round(x, 3) for x in takeover],
        token_back_s=round(back, 3),
        handback_s=[round(x, 3) for x in handback],
        missed=[m["missed_deadlines"] for m in out["agents"]],
    )
    assert 0.25 * LEASE_MS / 1000 <= detected <= 1.5 * LEASE_MS / 1000, detected
    assert max(takeover) < LEASE_MS / 1000 + TAKEOVER_BOUND_S
    assert out["missed_deadlines"] == 0
    assert_converged(out)


def test_first_own_token_is_routine_and_its_return_a_warning(
    caplog: pytest.LogCaptureFixture,
) -> None:
    h = _Harness()
    with caplog.at_level(logging.INFO, logger="heform.edge.replicas"):
        h.token("edge-a", put=True)  # every start: INFO
        h.advance(0.3)
        h.token("edge-a", put=False)
        h.token("edge-a", put=True)  # back after the router dropped us: WARNING
    levels = [r.levelno for r in caplog.records if "own token visible" in r.getMessage()]
    assert levels == [logging.INFO, logging.WARNING]

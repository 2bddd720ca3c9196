"""The replica handback race (edge_server/replicas.py), on a hand-driven ReplicaSet.

When an agent's owner returns, the replica that served it meanwhile sees the owner's token
and stops. A zenoh subscriber can see that token *before* the router routes the agent's steps
to the returning replica's subscription (tests: ~1 in 20 handbacks for a step sent within a
millisecond of it), so a step the yielding replica gets in that moment may never reach the
owner. It used to be dropped there without a word, and the agent waited for its re-send (1 s)
or, without re-sends, its whole deadline (5.03 s once in CI). Now the yielding replica answers
it with the handover error once the owner has had time to settle and answer it (late errors
are ignored by an agent that has its result); the agent registers with the owner and retries.

Functional checks only (who answers what); the times are in ``heform bench handback``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import msgpack

from edge_server.replicas import HANDOVER_GRACE, HANDOVER_TEXT, ReplicaSet, rendezvous_owner
from protocol.wire import ErrorCode, ProtocolError

SETTLE_S = 0.25
GRACE_S = HANDOVER_GRACE * SETTLE_S


class _Info:
    def routers_zid(self) -> list[str]:
        return ["router"]


@dataclass
class _Sample:
    key_expr: str
    kind: Any


@dataclass
class Replica:
    """A ReplicaSet on a fake clock, its replies and requeued steps recorded."""

    me: str
    now: float = 100.0
    cpu: float = 0.0
    errors: list[tuple[int, ProtocolError]] = field(default_factory=list)
    requeued: list[tuple[str, int, bytes]] = field(default_factory=list)
    rs: ReplicaSet = field(init=False)

    def __post_init__(self) -> None:
        session: Any = type("S", (), {"info": _Info()})()
        self.rs = ReplicaSet(
            session, "f", self.me, settle_s=SETTLE_S,
            clock=lambda: self.now, cpu_clock=lambda: self.cpu,
            reply_error=lambda a, e: self.errors.append((a, e)),
            requeue=lambda k, a, p: self.requeued.append((k, a, p)),
        )  # fmt: skip
        self.token(self.me, put=True)

    def advance(self, dt: float, step_s: float = 0.05) -> None:
        for _ in range(round(dt / step_s)):
            self.now += step_s
            self.cpu += step_s / 2
            self.rs.tick()

    def token(self, edge: str, put: bool) -> None:
        import zenoh

        kind = zenoh.SampleKind.PUT if put else zenoh.SampleKind.DELETE
        self.rs._on_token(_Sample(f"heform/f/edge/{edge}/alive", kind))

    def handovers(self) -> list[tuple[int, ErrorCode, int | None]]:
        return [(a, e.code, e.seq) for a, e in self.errors if e.message == HANDOVER_TEXT]


def _step(seq: int) -> bytes:
    return msgpack.packb({"v": 1, "type": "step", "agent_id": 0, "seq": seq})


def _agent_of(owner: str) -> int:
    return next(a for a in range(1000) if rendezvous_owner({"edge-a", "edge-b"}, "f", a) == owner)


def test_the_yielding_replica_answers_a_step_it_gets_right_after_the_owner_returns() -> None:
    survivor = Replica("edge-b")
    survivor.advance(0.3)  # alone: serves every agent
    agent = _agent_of("edge-a")
    assert survivor.rs.admit("step", agent, _step(10))
    survivor.token("edge-a", put=True)  # the owner is back
    # The step may not have reached edge-a (its route can lag its token): answered from here,
    # once edge-a has had time to settle and answer it if it has it.
    assert not survivor.rs.admit("step", agent, _step(11))
    survivor.advance(SETTLE_S + 0.1)
    assert survivor.handovers() == []
    survivor.advance(GRACE_S)
    assert survivor.handovers() == [(agent, ErrorCode.UNKNOWN_KEY_SET, 11)]
    # never a result: nothing requeued for it, and nothing more afterwards
    survivor.advance(1.0)
    assert survivor.requeued == [] and len(survivor.errors) == 1
    assert survivor.rs.summary()["handback_answers"] == 1


def test_the_owners_answer_comes_first_when_it_has_the_step() -> None:
    # Both replicas get the step: the owner's answer (it settles, then serves the held step)
    # must reach the agent before the yielding replica's handover error, or the error would
    # send the agent round again (its retry would land in the same window).
    survivor, owner = Replica("edge-b"), Replica("edge-a")
    survivor.advance(0.3)
    agent = _agent_of("edge-a")
    owner.token("edge-b", put=True)
    survivor.token("edge-a", put=True)
    assert not survivor.rs.admit("step", agent, _step(20))
    assert not owner.rs.admit("step", agent, _step(20))  # held while settling
    order = []
    for _ in range(40):  # both clocks in step, 50 ms ticks
        survivor.advance(0.05)
        owner.advance(0.05)
        if owner.requeued and "owner" not in order:
            order.append("owner")
        if survivor.handovers() and "survivor" not in order:
            order.append("survivor")
    assert order == ["owner", "survivor"]
    assert owner.errors == []  # the owner serves it; it never refuses it


def test_a_handback_request_is_answered_by_one_replica_or_the_other() -> None:
    # The same step delivered to both replicas, to the yielding one only, to the owner only.
    for delivered in ({"edge-a", "edge-b"}, {"edge-b"}, {"edge-a"}):
        survivor, owner = Replica("edge-b"), Replica("edge-a")
        survivor.advance(0.3)
        agent = _agent_of("edge-a")
        owner.token("edge-b", put=True)
        survivor.token("edge-a", put=True)
        if "edge-b" in delivered:
            assert not survivor.rs.admit("step", agent, _step(20))
        if "edge-a" in delivered:
            assert not owner.rs.admit("step", agent, _step(20))
        survivor.advance(1.0)
        owner.advance(1.0)
        answered = {a_s[2] for a_s in survivor.handovers()} | {
            msgpack.unpackb(p)["seq"] for _, _, p in owner.requeued
        }
        assert answered == {20}, delivered


def test_an_agent_that_moved_on_gets_no_late_handover() -> None:
    # The owner answered step 30 and the agent sent 31: the survivor forgets 30 (31 arrives
    # after its window: the owner surely has it, nothing to answer here either).
    survivor = Replica("edge-b")
    survivor.advance(0.3)
    agent = _agent_of("edge-a")
    survivor.token("edge-a", put=True)
    assert not survivor.rs.admit("step", agent, _step(30))
    survivor.advance(SETTLE_S + 0.05)
    assert not survivor.rs.admit("step", agent, _step(31))
    survivor.advance(1.0)
    assert survivor.errors == []


def test_a_step_queued_before_the_owner_returned_is_refused_at_dispatch_at_once() -> None:
    survivor = Replica("edge-b")
    survivor.advance(0.3)
    agent = _agent_of("edge-a")
    assert survivor.rs.admit("step", agent, _step(40))  # queued while it was ours
    survivor.token("edge-a", put=True)
    assert not survivor.rs.serving("step", agent, _step(40))
    assert survivor.handovers() == [(agent, ErrorCode.UNKNOWN_KEY_SET, 40)]


def test_once_the_handback_has_settled_the_other_replicas_steps_are_left_alone() -> None:
    survivor = Replica("edge-b")
    survivor.advance(0.3)
    agent = _agent_of("edge-a")
    survivor.token("edge-a", put=True)
    survivor.advance(SETTLE_S + 0.1)  # routes long in place: the owner has every step
    assert not survivor.rs.admit("step", agent, _step(12))
    survivor.advance(1.0)
    assert survivor.errors == [] and survivor.requeued == []
    assert survivor.rs.admit("step", _agent_of("edge-b"), _step(13))  # its own: served


def test_a_register_in_the_handback_is_not_answered_by_the_yielding_replica() -> None:
    survivor = Replica("edge-b")
    survivor.advance(0.3)
    agent = _agent_of("edge-a")
    survivor.token("edge-a", put=True)
    assert not survivor.rs.admit("register", agent, b"reg")  # the owner acks registrations
    survivor.advance(1.0)
    assert survivor.errors == []

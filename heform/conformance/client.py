"""The suite's Zenoh side: one client session, reliable publishers, per-agent reply inboxes.

Every reply the edge sends to a test agent (``register_ack``, ``result``, ``error``) lands in
that agent's :class:`Inbox`, decoded strictly as the type its key carries; a reply that does
not decode is kept with the decoder's complaint, because an edge that sends invalid messages
fails conformance too. Waiting is always on a condition variable with a deadline.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Final

from protocol import keys as K
from protocol.codec import decode
from protocol.messages import EdgeStatus, ErrorMessage, RegisterAck, StepResult
from protocol.wire import ProtocolError, WireModel

if TYPE_CHECKING:
    import zenoh

#: the keys an agent listens on, and the message each one must carry
REPLY_TYPES: Final[dict[str, type[WireModel]]] = {
    "register_ack": RegisterAck,
    "result": StepResult,
    "error": ErrorMessage,
}


@dataclass(frozen=True)
class Reply:
    """One sample the edge published on a test agent's reply key."""

    channel: str
    key_agent: int
    message: WireModel | None
    problem: str | None
    size: int
    arrived: float
    payload: bytes = b""
    #: the Zenoh attachment: the edge's signature (protocol/auth.py), None if unsigned
    attachment: bytes | None = None

    def describe(self) -> str:
        """Short text for failure details."""
        if self.message is None:
            return f"undecodable {self.channel} ({self.size} bytes): {self.problem}"
        m = self.message
        if isinstance(m, ErrorMessage):
            return f"error {m.code.value} (seq {m.seq}): {m.message[:160]!r}"
        if isinstance(m, StepResult):
            return f"result (agent {m.agent_id}, seq {m.seq})"
        if isinstance(m, RegisterAck):
            return f"register_ack (agent {m.agent_id}, key set {m.key_set_id[:12]}…)"
        return type(m).__name__


def decode_reply(
    channel: str, key_agent: int, payload: bytes, attachment: bytes | None = None
) -> Reply:
    """Decode one reply strictly as the type of its key; keep the complaint if it fails."""
    message: WireModel | None = None
    problem: str | None = None
    try:
        message = decode(payload, REPLY_TYPES[channel])
    except ProtocolError as exc:
        problem = f"{exc.code.value}: {exc.message}"
    return Reply(
        channel, key_agent, message, problem, len(payload), time.monotonic(), payload, attachment
    )


class Inbox:
    """The replies of one test agent in arrival order; each can be matched once."""

    def __init__(self, agent_id: int) -> None:
        self.agent_id = agent_id
        self._cond = threading.Condition()
        self._items: list[Reply] = []
        self._taken: set[int] = set()

    def push(self, reply: Reply) -> None:
        """Add a reply (zenoh callback thread) and wake the waiters."""
        with self._cond:
            self._items.append(reply)
            self._cond.notify_all()

    def wait(self, match: Callable[[Reply], bool], timeout_s: float) -> Reply | None:
        """The first not yet matched reply satisfying ``match``, or None after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for i, r in enumerate(self._items):
                    if i not in self._taken and match(r):
                        self._taken.add(i)
                        return r
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)

    def unmatched(self) -> list[Reply]:
        """Replies no wait has matched (so far)."""
        with self._cond:
            return [r for i, r in enumerate(self._items) if i not in self._taken]

    def replies(self) -> list[Reply]:
        """Every reply so far (a snapshot)."""
        with self._cond:
            return list(self._items)


class StatusWatch:
    """Every EdgeStatus seen on the fleet's status keys (valid or not), in arrival order."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.statuses: list[tuple[str, EdgeStatus | None, str | None]] = []

    def on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh callback: decode and keep."""
        key = str(sample.key_expr)
        try:
            status: EdgeStatus | None = decode(sample.payload.to_bytes(), EdgeStatus)
            problem = None
        except ProtocolError as exc:
            status, problem = None, f"{exc.code.value}: {exc.message}"
        with self._cond:
            self.statuses.append((key, status, problem))
            self._cond.notify_all()

    def wait_any(self, timeout_s: float) -> bool:
        """True once at least one status (valid or not) has arrived."""
        with self._cond:
            return self._cond.wait_for(lambda: bool(self.statuses), timeout_s)

    def snapshot(self) -> list[tuple[str, EdgeStatus | None, str | None]]:
        """Everything so far."""
        with self._cond:
            return list(self.statuses)


class EdgeWatch:
    """Edge ids whose liveliness token is up, and every token that went away."""

    def __init__(self, fleet: str) -> None:
        self.fleet = fleet
        self._cond = threading.Condition()
        self.alive: set[str] = set()
        self.lost: list[str] = []

    def on_sample(self, sample: zenoh.Sample) -> None:
        """Liveliness callback: PUT is a token appearing, DELETE one vanishing."""
        import zenoh

        try:
            edge_id = K.parse_edge_key(str(sample.key_expr), self.fleet).edge_id
        except ProtocolError:
            return
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(edge_id)
            else:
                self.alive.discard(edge_id)
                self.lost.append(edge_id)
            self._cond.notify_all()

    def wait_alive(self, timeout_s: float) -> list[str]:
        """The live edge ids once there is at least one (empty after ``timeout_s``)."""
        with self._cond:
            self._cond.wait_for(lambda: bool(self.alive), timeout_s)
            return sorted(self.alive)

    def lost_count(self) -> int:
        """How many tokens have vanished so far."""
        with self._cond:
            return len(self.lost)


class SuiteLink:
    """The suite's Zenoh session for one fleet: reply subscriptions and BLOCK publishers."""

    def __init__(self, session: zenoh.Session, fleet: str) -> None:
        self.session = session
        self.fleet = K.validate_fleet(fleet)
        self._inboxes: dict[int, Inbox] = {}
        self._subscribers: dict[int, list[Any]] = {}
        self._publishers: dict[str, Any] = {}
        self._lock = threading.Lock()
        self.status = StatusWatch()
        self._status_sub = session.declare_subscriber(
            K.edge_status_pattern(self.fleet), self.status.on_sample
        )
        self.edges = EdgeWatch(self.fleet)
        # history: tokens declared before the suite started are reported too
        self._edge_sub = session.liveliness().declare_subscriber(
            K.edge_alive_pattern(self.fleet), self.edges.on_sample, history=True
        )

    def watch(self, agent_id: int) -> Inbox:
        """Subscribe to the agent's three reply keys (before it sends anything)."""
        with self._lock:
            if agent_id in self._inboxes:
                return self._inboxes[agent_id]
            inbox = Inbox(agent_id)
            self._inboxes[agent_id] = inbox
        subs = []
        for channel in REPLY_TYPES:
            key = K.agent_key(self.fleet, agent_id, channel)  # type: ignore[arg-type]
            subs.append(self.session.declare_subscriber(key, _callback(inbox, channel, agent_id)))
        with self._lock:
            self._subscribers[agent_id] = subs
        return inbox

    def inbox(self, agent_id: int) -> Inbox:
        """The inbox of a watched agent."""
        return self._inboxes[agent_id]

    def unwatch(self, agent_id: int) -> None:
        """Drop the agent's subscriptions and publishers."""
        with self._lock:
            subs = self._subscribers.pop(agent_id, [])
            self._inboxes.pop(agent_id, None)
            prefix = f"{K.PREFIX}/{self.fleet}/agent/{agent_id}/"
            pubs = [k for k in self._publishers if k.startswith(prefix)]
            dropped = [self._publishers.pop(k) for k in pubs]
        for entity in [*subs, *dropped]:
            with contextlib.suppress(Exception):
                entity.undeclare()

    def publish(self, key: str, payload: bytes) -> None:
        """Put with congestion control BLOCK and reliable delivery (large messages must arrive)."""
        import zenoh

        with self._lock:
            pub = self._publishers.get(key)
            if pub is None:
                pub = self.session.declare_publisher(
                    key,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    reliability=zenoh.Reliability.RELIABLE,
                )
                self._publishers[key] = pub
        pub.put(payload)

    def close(self) -> None:
        """Undeclare everything (the session itself belongs to the caller)."""
        for agent_id in list(self._subscribers):
            self.unwatch(agent_id)
        with self._lock:
            pubs = list(self._publishers.values())
            self._publishers.clear()
        for entity in [*pubs, self._status_sub, self._edge_sub]:
            with contextlib.suppress(Exception):
                entity.undeclare()


def _callback(inbox: Inbox, channel: str, agent_id: int) -> Callable[[zenoh.Sample], None]:
    """A subscriber callback feeding ``inbox`` (replies are small: decoding here is cheap)."""

    def on_sample(sample: zenoh.Sample) -> None:
        att = None if sample.attachment is None else sample.attachment.to_bytes()
        inbox.push(decode_reply(channel, agent_id, sample.payload.to_bytes(), att))

    return on_sample

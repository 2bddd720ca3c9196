"""Edge replicas: which live edge serves which agent, by rendezvous hashing over liveliness.

Several ``heform edge`` processes (distinct ``--edge-id``) may serve one fleet. Each subscribes
to every agent's requests, and each agent is served by exactly one of them: the live replica
(a liveliness token on ``heform/{fleet}/edge/*/alive``) of highest rendezvous weight
H(fleet, edge_id, agent_id). With highest-random-weight hashing a departing replica's agents
spread over the others and nobody else's move; a returning replica takes back just its share.

**No seq gets two results.** A replica *stops* serving an agent as soon as its view names
another owner, but *starts* only after its view has named itself the owner for ``settle_s``
without a break, and ``settle_s`` after it started, got its router back or resumed from a
freeze (a gap in its own clock ticks). Two replicas' views differ only while a liveliness change
propagates (milliseconds on a LAN), so with ``settle_s`` above that they never serve one agent
at the same time.

**The agent does not wait out its deadline.** A step of an agent this replica owns but does
not serve yet (settling) is held and queued once it may be served: it is only late, by at most
``settle_s``. A step of an agent this replica served until less than ``settle_s`` ago, whose
owner has just returned, is not left to the owner alone: seeing the owner's token does not mean
the owner has the step, since a subscriber can see a token a moment before the router routes to
the subscription declared ahead of it (1 – 2 % of handbacks lost a step that way and cost the
agent a re-send or its deadline, 5.03 s once in CI; ``heform bench handback``). Such a step is
answered with the handover error ``UNKNOWN_KEY_SET`` (never a result) ``HANDOVER_GRACE``
× ``settle_s`` after it arrived: by then the owner, settled, has answered it if it got it, and
the agent, waiting for another seq, ignores the late error; if the owner never got it, the
agent registers with the owner and retries instead of waiting out its deadline. (Answering at
once would pre-empt the owner's answer: the agent's retry lands in the same window, and so
on.) A step that was queued here before the change is answered at dispatch, at once.
A step of an agent another replica owns is dropped, but its seq is remembered; if this replica
takes the agent over it answers that seq with ``UNKNOWN_KEY_SET``, so the agent registers with
its new replica and retries at once. A registration is accepted as soon as this replica is the
owner in its current view (an early second ack is harmless: registering is idempotent).

    >>> owner = rendezvous_owner({"edge-a", "edge-b"}, "default", 7)
    >>> owner in {"edge-a", "edge-b"}, rendezvous_owner({owner}, "default", 7) == owner
    (True, True)
    >>> peek_seq(b"\\x83\\xa1v\\x01\\xa4type\\xa4step\\xa3seq\\x2a")
    42
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Final, Literal

from protocol import keys as K
from protocol.messages import MAX_SEQ
from protocol.peek import peek
from protocol.wire import ErrorCode, ProtocolError

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger("heform.edge.replicas")

TaskKind = Literal["register", "step"]
Verdict = Literal["serve", "hold", "refuse", "drop"]

# Longer than a liveliness change takes to reach every replica (ms on a LAN), short against a
# step deadline: the price of a handover is one deferred step, answered after this.
DEFAULT_SETTLE_S: Final[float] = 0.25
# The tick thread's period: handover answers go out at most this late after settle_s.
TICK_S: Final[float] = 0.05
# A tick this late, during which the process used almost no CPU, means it was frozen (SIGSTOP,
# a VM pause): others may have taken its agents meanwhile, so it re-settles. A merely starved
# Python thread does not count: zenoh's own threads kept the lease, and the CPU time shows it.
# GAP_S must stay below the zenoh lease (>= 1 s).
GAP_S: Final[float] = 0.5
FREEZE_CPU_FRACTION: Final[float] = 0.05
# How often the liveliness view is re-read with a query, in case an event was missed.
RECONCILE_S: Final[float] = 2.0
RECONCILE_TIMEOUT_S: Final[float] = 1.0
# A step older than this is not answered at handover (its agent gave up long ago).
PENDING_MAX_AGE_S: Final[float] = 10.0
# Agents whose last dropped step is remembered (one seq each): bounded memory under floods.
MAX_PENDING: Final[int] = 4096
# A step of an agent just handed back is answered "handover" this many settle_s after it
# arrived (module docstring): the owner settles within settle_s and answers what it holds.
HANDOVER_GRACE: Final[float] = 2.0
# Bytes of held (settling) steps; beyond it a held step keeps only its seq, like a dropped one.
MAX_HELD_BYTES: Final[int] = 64 * 1024 * 1024
HANDOVER_TEXT: Final[str] = "this edge replica serves you from now on: register again"


@functools.lru_cache(maxsize=65536)
def rendezvous_weight(fleet: str, edge_id: str, agent_id: int) -> int:
    """H(fleet, edge_id, agent_id): 64 bits of BLAKE2b, the same on every replica."""
    digest = hashlib.blake2b(
        f"{fleet}\x00{edge_id}\x00{agent_id}".encode(), digest_size=8, person=b"heform-hrw"
    ).digest()
    return int.from_bytes(digest, "big")


def rendezvous_owner(members: Iterable[str], fleet: str, agent_id: int) -> str:
    """The member of highest weight for ``agent_id`` (ties, practically impossible, by id)."""
    return max(members, key=lambda e: (rendezvous_weight(fleet, e, agent_id), e))


def peek_seq(payload: bytes) -> int | None:
    """The ``seq`` of an encoded step without decoding its ciphertexts; None if unreadable."""
    seq = peek(payload, "seq")
    return seq if type(seq) is int and 0 <= seq <= MAX_SEQ else None


@dataclass(frozen=True)
class _View:
    """The replicas this one saw alive from ``since`` on (itself included)."""

    since: float
    members: frozenset[str]


@dataclass(frozen=True)
class _Pending:
    """The newest step of one agent that was not served: its seq, when, and (if held) itself."""

    seq: int
    seen: float
    payload: bytes | None


@dataclass
class _Counters:
    """What the metrics JSON reports about replication."""

    view_changes: int = 0
    resettles: int = 0
    ignored_steps: int = 0
    deferred_steps: int = 0
    ignored_registers: int = 0
    refused_steps: int = 0
    handovers: int = 0
    handback_answers: int = 0
    dropped_at_dispatch: int = 0


class ReplicaSet:
    """This replica's view of the fleet's live edges and the ownership decisions it implies."""

    def __init__(
        self,
        session: zenoh.Session,
        fleet: str,
        edge_id: str,
        *,
        reply_error: Callable[[int, ProtocolError], None],
        requeue: Callable[[TaskKind, int, bytes], None],
        settle_s: float = DEFAULT_SETTLE_S,
        clock: Callable[[], float] = time.monotonic,
        cpu_clock: Callable[[], float] = time.process_time,
    ) -> None:
        if settle_s < 0:
            raise ValueError(f"settle_s must be >= 0, got {settle_s}")
        self.session = session
        self.fleet = K.validate_fleet(fleet)
        self.edge_id = K.validate_edge_id(edge_id)
        self.settle_s = settle_s
        self._reply_error = reply_error
        self._requeue = requeue
        self._clock = clock
        self._cpu_clock = cpu_clock
        self._lock = threading.Lock()
        now = clock()
        self._others: dict[str, float] = {}  # other live replicas → when last seen (PUT/query)
        self._views: list[_View] = [_View(now, frozenset({edge_id}))]
        self._epoch: float | None = now  # trusted to serve since; None while without a router
        self._last_tick = now
        self._last_tick_cpu = cpu_clock()
        self._own_token = False  # our own token, as our liveliness subscriber sees it
        self._scan_at: float | None = now + settle_s
        self._pending: OrderedDict[int, _Pending] = OrderedDict()
        # steps of agents just handed back: agent → (seq, when to answer "handover")
        self._handbacks: OrderedDict[int, tuple[int, float]] = OrderedDict()
        self._held_bytes = 0
        self._ever_connected = False
        self.counters = _Counters()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._sub: Any = None

    # -- lifecycle ------------------------------------------------------------------------------
    def start(self) -> None:
        """Watch the replicas' tokens, read the current ones, then start the settle clock."""
        self._sub = self.session.liveliness().declare_subscriber(
            K.edge_alive_pattern(self.fleet), self._on_token, history=True
        )
        self._reconcile()
        with self._lock:
            now = self._clock()
            self._epoch = self._last_tick = now
            self._last_tick_cpu = self._cpu_clock()
            self._scan_at = now + self.settle_s
        for target, name in ((self._tick_loop, "tick"), (self._reconcile_loop, "reconcile")):
            t = threading.Thread(target=target, name=f"edge-replicas-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        log.info("replica %s: replicas %s", self.edge_id, sorted(self.members()))

    def close(self) -> None:
        """Stop the threads and the liveliness watch."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout=RECONCILE_TIMEOUT_S + 1.0)
        if self._sub is not None:
            with contextlib.suppress(Exception):
                self._sub.undeclare()

    # -- the view -------------------------------------------------------------------------------
    def members(self) -> frozenset[str]:
        """The live replicas in the current view (this one included)."""
        with self._lock:
            return self._views[-1].members

    def owner(self, agent_id: int) -> str:
        """The replica that owns ``agent_id`` in the current view."""
        with self._lock:
            return rendezvous_owner(self._views[-1].members, self.fleet, agent_id)

    def _on_token(self, sample: zenoh.Sample) -> None:
        """Liveliness callback: a replica appeared or vanished."""
        import zenoh

        try:
            edge_id = K.parse_edge_key(str(sample.key_expr), self.fleet).edge_id
        except ProtocolError:
            return
        put = sample.kind == zenoh.SampleKind.PUT
        if edge_id == self.edge_id:  # always in our own view; its events tell our presence
            with self._lock:
                if put and not self._own_token:
                    # Others see us from now on (first declaration, or back after the router
                    # dropped our session): wait for them to notice before taking agents.
                    # The first time is every start: not worth a warning; a return is.
                    first = self.counters.resettles == 0
                    self._resettle_locked(
                        self._clock(), "own token visible", logging.INFO if first else None
                    )
                elif not put and self._epoch is not None:
                    self._epoch = None
                    self.counters.resettles += 1
                    log.warning("replica %s: own token gone; serving nobody", self.edge_id)
                self._own_token = put
            return
        with self._lock:
            if put:
                self._others[edge_id] = self._clock()
            else:
                self._others.pop(edge_id, None)
            self._new_view_locked()

    def _new_view_locked(self) -> None:
        """Record a view change (lock held); answer deferred steps once it has settled."""
        now = self._clock()
        members = frozenset(self._others) | {self.edge_id}
        if members == self._views[-1].members:
            return
        self._views.append(_View(now, members))
        self._prune_locked(now)
        self.counters.view_changes += 1
        self._scan_at = now + self.settle_s
        log.info("replica %s: live replicas now %s", self.edge_id, sorted(members))

    def _prune_locked(self, now: float) -> None:
        """Forget views that ended more than settle_s ago (the current one always stays)."""
        while len(self._views) > 1 and self._views[1].since <= now - self.settle_s:
            self._views.pop(0)

    def _reconcile(self) -> None:
        """Re-read the live tokens with a query (covers a missed liveliness event)."""
        seen: set[str] = set()
        try:
            for reply in self.session.liveliness().get(
                K.edge_alive_pattern(self.fleet), timeout=RECONCILE_TIMEOUT_S
            ):
                if reply.ok is None:
                    continue
                with contextlib.suppress(ProtocolError):
                    seen.add(K.parse_edge_key(str(reply.ok.key_expr), self.fleet).edge_id)
        except Exception as exc:  # no router right now: the events and the next round decide
            log.debug("replica view query failed: %s", exc)
            return
        seen.discard(self.edge_id)
        with self._lock:
            now = self._clock()
            for e in seen:
                self._others[e] = now
            for e in [e for e, t in self._others.items() if e not in seen]:
                if now - self._others[e] > RECONCILE_S:  # not just announced: really gone
                    del self._others[e]
            self._new_view_locked()

    def _reconcile_loop(self) -> None:
        while not self._stop.wait(RECONCILE_S):
            self._reconcile()

    # -- decisions ------------------------------------------------------------------------------
    def _settled_locked(self, agent_id: int, now: float) -> bool:
        """Owner without a break for settle_s, trusted for settle_s (lock held)."""
        if self._epoch is None or now - self._epoch < self.settle_s:
            return False
        if self._frozen_locked(now):
            return False  # frozen until a moment ago: the tick thread re-settles
        self._prune_locked(now)
        return all(
            rendezvous_owner(v.members, self.fleet, agent_id) == self.edge_id for v in self._views
        )

    def _frozen_locked(self, now: float) -> bool:
        """The process stood still since the last tick (a late tick with ~no CPU used)."""
        wall = now - self._last_tick
        if wall <= GAP_S:
            return False
        return self._cpu_clock() - self._last_tick_cpu < FREEZE_CPU_FRACTION * wall

    def _owner_now_locked(self, agent_id: int) -> bool:
        """Owner in the current view and connected (lock held)."""
        if self._epoch is None:
            return False
        return rendezvous_owner(self._views[-1].members, self.fleet, agent_id) == self.edge_id

    def _decide_locked(self, kind: TaskKind, agent_id: int, now: float) -> Verdict:
        """serve, hold (ours, settling), refuse (just lost it) or drop (another's); lock held."""
        self._prune_locked(now)
        if self._settled_locked(agent_id, now):
            return "serve"
        if self._owner_now_locked(agent_id):
            return "serve" if kind == "register" else "hold"
        if kind == "step" and any(
            rendezvous_owner(v.members, self.fleet, agent_id) == self.edge_id for v in self._views
        ):
            return "refuse"  # ours until a moment ago (the caller decides what that means)
        return "drop"

    def admit(self, kind: TaskKind, agent_id: int, payload: bytes) -> bool:
        """Intake: True to queue the request; False if this replica does not serve it now."""
        with self._lock:
            verdict = self._decide_locked(kind, agent_id, self._clock())
        if verdict == "serve":
            return True
        # "refuse": ours until a moment ago. It arrived after this replica saw the new owner's
        # token, but that does not prove the new owner has it: the router may route to its
        # subscription a moment after the token (tests/test_replica_handback.py). The handover
        # error goes out once the owner has had time to answer it (module docstring).
        self._unserved(kind, agent_id, payload, verdict, at_intake=True)
        return False

    def serving(self, kind: TaskKind, agent_id: int, payload: bytes) -> bool:
        """Dispatch: still ours? (ownership may have moved while the request was queued)."""
        with self._lock:
            verdict = self._decide_locked(kind, agent_id, self._clock())
            if verdict != "serve":
                self.counters.dropped_at_dispatch += 1
        if verdict == "serve":
            return True
        # "refuse": queued while ours, so it may have reached the router before the new owner
        # subscribed; an error now (never a result) makes the agent retry with the new owner.
        self._unserved(kind, agent_id, payload, verdict)
        return False

    def _unserved(
        self,
        kind: TaskKind,
        agent_id: int,
        payload: bytes,
        verdict: Verdict,
        *,
        at_intake: bool = False,
    ) -> None:
        """Hold, refuse or drop-and-remember a request this replica does not serve now."""
        with self._lock:
            if kind == "register":
                self.counters.ignored_registers += 1
            elif verdict == "hold":
                self.counters.deferred_steps += 1
            elif verdict == "refuse":
                self.counters.refused_steps += 1
            else:
                self.counters.ignored_steps += 1
        if kind == "register":
            return
        seq = peek_seq(payload)
        with self._lock:
            # A newer step of the agent: it has moved on, so the older one needs no answer.
            old = self._handbacks.get(agent_id)
            if old is not None and old[0] != seq:
                del self._handbacks[agent_id]
            if verdict == "refuse" and at_intake and seq is not None:
                due = self._clock() + HANDOVER_GRACE * self.settle_s
                self._handbacks[agent_id] = (seq, due)
                while len(self._handbacks) > MAX_PENDING:
                    self._handbacks.popitem(last=False)
                return
        if verdict == "refuse":
            if seq is not None:
                self._handover(agent_id, seq)
            return
        self._remember(agent_id, payload, hold=verdict == "hold")

    def _handover(self, agent_id: int, seq: int) -> None:
        """Tell the agent to register again (with whichever replica serves it now)."""
        self._reply_error(
            agent_id,
            ProtocolError(ErrorCode.UNKNOWN_KEY_SET, HANDOVER_TEXT, seq=seq, agent_id=agent_id),
        )

    def _remember(self, agent_id: int, payload: bytes, *, hold: bool) -> None:
        """Keep an unserved step: itself if ``hold`` (and memory allows), else its seq."""
        seq = peek_seq(payload)
        if seq is None and not hold:
            return  # an unreadable step of another replica's agent: nothing to answer later
        with self._lock:
            old = self._pending.pop(agent_id, None)
            if old is not None and old.payload is not None:
                # Replaced without a reply: the agent has moved on to the newer step, and the
                # older one may have been answered by the replica that served it meanwhile.
                self._held_bytes -= len(old.payload)
            keep = hold and self._held_bytes + len(payload) <= MAX_HELD_BYTES
            if not keep and seq is None:
                return
            self._pending[agent_id] = _Pending(
                -1 if seq is None else seq, self._clock(), payload if keep else None
            )
            if keep:
                self._held_bytes += len(payload)
            while len(self._pending) > MAX_PENDING:
                _, dropped = self._pending.popitem(last=False)
                if dropped.payload is not None:
                    self._held_bytes -= len(dropped.payload)

    # -- the tick thread ------------------------------------------------------------------------
    def _connected(self) -> bool | None:
        """Whether the session has a router now (None: not a router client, don't know)."""
        try:
            n = len(list(self.session.info.routers_zid()))
        except Exception:
            return None
        if n:
            self._ever_connected = True
            return True
        return False if self._ever_connected else None

    def _tick_loop(self) -> None:
        while not self._stop.wait(TICK_S):
            self.tick()

    def tick(self) -> None:
        """Detect freezes and lost routers, then answer steps whose agents became ours."""
        connected = self._connected()
        answers: list[tuple[int, _Pending]] = []
        with self._lock:
            now = self._clock()
            if self._frozen_locked(now):
                self._resettle_locked(now, f"frozen for {now - self._last_tick:.2f} s")
            self._last_tick = now
            self._last_tick_cpu = self._cpu_clock()
            if connected is False and self._epoch is not None:
                self._epoch = None
                self.counters.resettles += 1
                log.warning("replica %s: lost the router; serving nobody", self.edge_id)
            elif connected and self._epoch is None:
                self._resettle_locked(now, "router back")
            if self._scan_at is not None and now >= self._scan_at:
                self._scan_at = None
                for agent_id, pending in list(self._pending.items()):
                    settled = self._settled_locked(agent_id, now)
                    if settled or now - pending.seen > PENDING_MAX_AGE_S:
                        del self._pending[agent_id]
                        if pending.payload is not None:
                            self._held_bytes -= len(pending.payload)
                    if settled and now - pending.seen <= PENDING_MAX_AGE_S:
                        answers.append((agent_id, pending))
            due = [(a, seq) for a, (seq, t) in self._handbacks.items() if now >= t]
            for agent_id, _ in due:
                del self._handbacks[agent_id]
                self.counters.handback_answers += 1
        for agent_id, seq in due:
            self._handover(agent_id, seq)  # late and ignored if the owner has answered it
        for agent_id, pending in answers:
            if pending.payload is not None:
                self._requeue("step", agent_id, pending.payload)  # late by < settle_s, served
                continue
            with self._lock:
                self.counters.handovers += 1
            log.info(
                "replica %s now serves agent %d (its seq %d)", self.edge_id, agent_id, pending.seq
            )
            self._handover(agent_id, pending.seq)

    def _resettle_locked(self, now: float, why: str, level: int | None = None) -> None:
        """Serve nothing new for settle_s from now (lock held); logged at WARNING by default."""
        self._epoch = now
        self._scan_at = now + self.settle_s
        self.counters.resettles += 1
        log.log(
            logging.WARNING if level is None else level,
            "replica %s: %s; re-settling for %.2f s",
            self.edge_id,
            why,
            self.settle_s,
        )

    # -- metrics --------------------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        """JSON-ready figures."""
        with self._lock:
            c = self.counters
            return {
                "edge_id": self.edge_id,
                "members": sorted(self._views[-1].members),
                "settle_s": self.settle_s,
                "view_changes": c.view_changes,
                "resettles": c.resettles,
                "ignored_steps": c.ignored_steps,
                "deferred_steps": c.deferred_steps,
                "ignored_registers": c.ignored_registers,
                "refused_steps": c.refused_steps,
                "handovers": c.handovers,
                "handback_answers": c.handback_answers,
                "dropped_at_dispatch": c.dropped_at_dispatch,
                "pending": len(self._pending),
            }

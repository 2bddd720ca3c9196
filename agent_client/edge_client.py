"""An agent's end of the edge bus: register, send steps, take signed replies only.

Replies (register_ack, result, error) count only when a pinned edge key signed them for this
agent, key set and seq (protocol/auth.py); anything else is dropped unread and counted.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Final

from agent_client.faults import FaultConfig, fault_stats, wrap
from protocol import keys as K
from protocol.auth import ReplyType, TrustedEdges
from protocol.codec import decode
from protocol.messages import ErrorMessage, RegisterAck, StepResult
from protocol.wire import ErrorCode, ProtocolError

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger("heform.agent")

# Registration: first wait for the ack, doubling per attempt up to the cap, within a total bound.
REGISTER_FIRST_WAIT_S: Final[float] = 0.5
REGISTER_MAX_WAIT_S: Final[float] = 4.0
# Granularity of every wait: how fast SIGINT/SIGTERM is noticed at worst.
POLL_S: Final[float] = 0.05
#: log the first unauthenticated reply, then one in this many (a forger must not flood the log)
UNAUTHENTICATED_LOG_EVERY: Final[int] = 100


class RegistrationError(RuntimeError):
    """No edge acknowledged the registration in time, or an edge refused it."""


@dataclass
class _Mailbox:
    """Replies from the edge, matched to the request that is waiting for them."""

    cond: threading.Condition = field(default_factory=threading.Condition)
    results: dict[int, StepResult] = field(default_factory=dict)
    errors: dict[int | None, ErrorMessage] = field(default_factory=dict)
    acks: dict[str, RegisterAck] = field(default_factory=dict)
    waiting: set[int] = field(default_factory=set)
    late: int = 0
    late_errors: int = 0
    rejected: int = 0
    #: replies dropped unread: no signature, or not a trusted edge's for this request
    unauthenticated: int = 0
    resent: int = 0


class EdgeClient:
    """An agent's end of the edge bus: register, send steps, receive results and errors."""

    def __init__(
        self,
        session: zenoh.Session,
        fleet: str,
        agent_id: int,
        faults: FaultConfig | None = None,
        *,
        largest_step_bytes: int = 0,
        trusted: TrustedEdges | None = None,
        key_set_id: str | None = None,
    ) -> None:
        import zenoh

        from agent_client.shm import ShmPublisher, ShmPutter

        self.fleet = K.validate_fleet(fleet)
        self.agent_id = agent_id
        # None: unsigned replies accepted (insecure_accept_unsigned); else only signed ones.
        self.trusted = trusted
        self.key_set_id = key_set_id
        self.box = _Mailbox()
        # Replies first: our subscriptions reach the router before our first request does.
        self._subs = [
            session.declare_subscriber(K.result_key(fleet, agent_id), self._on_result),
            session.declare_subscriber(K.error_key(fleet, agent_id), self._on_error),
            session.declare_subscriber(K.register_ack_key(fleet, agent_id), self._on_ack),
        ]
        opts = {
            "congestion_control": zenoh.CongestionControl.BLOCK,
            "reliability": zenoh.Reliability.RELIABLE,
        }
        # Large messages go through a shared-memory buffer of ours (agent_client/shm.py).
        self.shm = ShmPutter(largest_step_bytes)
        # express: send at once instead of waiting to fill a batch (halves the round trip here).
        self._raw_step_pub = ShmPublisher(
            session.declare_publisher(K.step_key(fleet, agent_id), express=True, **opts), self.shm
        )
        # The faults model a lossy control loop: warm-up steps go around them (raw_step_pub).
        self._step_pub = wrap(self._raw_step_pub, faults)  # --drop-rate / --delay-ms, if asked
        self._reg_pub = ShmPublisher(
            session.declare_publisher(K.register_key(fleet, agent_id), **opts), self.shm
        )

    # -- callbacks (zenoh threads) --------------------------------------------------------------
    def _signed(
        self,
        sample: zenoh.Sample,
        payload: bytes,
        msg_type: ReplyType,
        key_sets: tuple[str | None, ...],
        seq: int | None,
    ) -> bool:
        """True if a trusted edge signed this reply to this agent's request; else count it."""
        trusted = self.trusted
        if trusted is None:
            return True
        att = None if sample.attachment is None else sample.attachment.to_bytes()
        for ksid in key_sets:
            if trusted.verify(att, self.fleet, msg_type, self.agent_id, ksid, seq, payload):
                return True
        with self.box.cond:
            self.box.unauthenticated += 1
            count = self.box.unauthenticated
        if count == 1 or count % UNAUTHENTICATED_LOG_EVERY == 0:
            log.warning(
                "dropped %s %s reply (%s; seq %s): not signed by a trusted edge",
                count, msg_type, "no signature" if att is None else "bad signature", seq,
            )  # fmt: skip
        return False

    def _on_result(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        try:
            res = decode(payload, StepResult)
            if res.agent_id != self.agent_id:
                raise ProtocolError(ErrorCode.MALFORMED, "result for another agent")
        except ProtocolError as exc:
            with self.box.cond:
                self.box.rejected += 1
            log.warning("rejected a result: %s", exc)
            return
        if not self._signed(sample, payload, "result", (self.key_set_id,), res.seq):
            return
        with self.box.cond:
            if res.seq in self.box.waiting:
                self.box.results[res.seq] = res
                self.box.cond.notify_all()
            else:
                self.box.late += 1  # after its deadline, or a second edge's duplicate

    def _on_error(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        try:
            err = decode(payload, ErrorMessage)
        except ProtocolError as exc:
            log.warning("rejected an error message: %s", exc)
            return
        # An edge names the request's key set, or none if it could not read one.
        if not self._signed(sample, payload, "error", (self.key_set_id, None), err.seq):
            return
        with self.box.cond:
            if err.seq is not None and err.seq not in self.box.waiting:
                # e.g. STALE_SEQ for a step given up at its deadline and superseded at the edge
                self.box.late_errors += 1
                return
            self.box.errors[err.seq] = err
            self.box.cond.notify_all()

    def _on_ack(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        try:
            ack = decode(payload, RegisterAck)
        except ProtocolError as exc:
            log.warning("rejected a register ack: %s", exc)
            return
        if ack.agent_id != self.agent_id or not self._signed(
            sample, payload, "register_ack", (ack.key_set_id,), None
        ):
            return
        with self.box.cond:
            self.box.acks[ack.key_set_id] = ack
            self.box.cond.notify_all()

    # -- requests ----------------------------------------------------------------------------
    def register(
        self,
        payload: bytes,
        ksid: str,
        *,
        timeout_s: float,
        stop: threading.Event | None = None,
    ) -> RegisterAck:
        """Publish Register until an ack for ``ksid`` arrives (bounded waits, bounded total)."""
        deadline = time.monotonic() + timeout_s
        wait = REGISTER_FIRST_WAIT_S
        attempt = 0
        with self.box.cond:
            self.box.acks.pop(ksid, None)
            self.box.errors.pop(None, None)
        while True:
            attempt += 1
            self._reg_pub.put(payload)
            until = min(deadline, time.monotonic() + wait)
            with self.box.cond:
                while True:
                    ack = self.box.acks.pop(ksid, None)
                    if ack is not None:
                        log.info(
                            "registered key set %s… with edge %s (attempt %d)",
                            ksid[:12],
                            ack.edge_id,
                            attempt,
                        )
                        return ack
                    err = self.box.errors.pop(None, None)
                    if err is not None:
                        raise RegistrationError(
                            f"edge refused registration: {err.code.value}: {err.message}"
                        )
                    left = until - time.monotonic()
                    if left <= 0 or (stop is not None and stop.is_set()):
                        break
                    self.box.cond.wait(min(left, POLL_S))
            if stop is not None and stop.is_set():
                raise RegistrationError("interrupted while registering")
            if time.monotonic() >= deadline:
                raise RegistrationError(
                    f"no edge acknowledged the registration within {timeout_s:g} s"
                    f" ({attempt} attempts)"
                )
            log.info("no register ack after %.1f s; retrying", wait)
            wait = min(REGISTER_MAX_WAIT_S, 2 * wait)

    def request(
        self,
        payload: bytes | Sequence[bytes | memoryview],
        seq: int,
        *,
        until: float,
        stop: threading.Event | None = None,
        resend_after: float | None = None,
        faults: bool = True,
    ) -> StepResult | ErrorMessage | None:
        """Publish a step and wait until ``until`` (monotonic) for its result or error.

        With ``resend_after`` the same step (same seq) is published again after that many
        seconds of silence, then after twice as long, and so on: a request lost in a replica
        handover is answered by the new owner instead of costing the whole deadline. The edge
        computes a seq once; DUPLICATE_SEQ for a re-sent seq only says it is under way.
        ``payload`` may be the pieces of :func:`protocol.codec.encode_chunks`; ``faults=False``
        sends around the injected faults (warm-up steps).
        """
        pub = self._step_pub if faults else self._raw_step_pub
        with self.box.cond:
            self.box.waiting.add(seq)
        resent = 0
        wait = resend_after
        next_send = None if wait is None else time.monotonic() + wait
        try:
            self._send(pub, payload)
            with self.box.cond:
                while True:
                    res = self.box.results.pop(seq, None)
                    if res is not None:
                        return res
                    err = self.box.errors.pop(seq, None)
                    if err is not None and not (resent and err.code is ErrorCode.DUPLICATE_SEQ):
                        return err
                    now = time.monotonic()
                    left = until - now
                    if left <= 0 or (stop is not None and stop.is_set()):
                        return None
                    if next_send is not None and wait is not None and now >= next_send:
                        resent += 1
                        self.box.resent += 1
                        log.info("seq %d: no reply after %.1f s; sending it again", seq, wait)
                        self._send(pub, payload)
                        wait *= 2
                        next_send = now + wait
                        continue
                    step = left if next_send is None else min(left, next_send - now)
                    self.box.cond.wait(min(step, POLL_S))
        finally:
            with self.box.cond:
                self.box.waiting.discard(seq)
                self.box.results.pop(seq, None)

    def _send(self, pub: Any, payload: bytes | Sequence[bytes | memoryview]) -> None:
        """One put: pieces straight to the plain publisher, one ``bytes`` to the fault injector.

        A delayed put is sent after the next step has been encoded, so it must own its bytes
        rather than refer to the encoder's arrays.
        """
        if pub is self._raw_step_pub:
            pub.put(payload)
        else:
            pub.put(payload if isinstance(payload, bytes) else b"".join(payload))

    def fault_stats(self) -> dict[str, int] | None:
        """What the fault injector did to this client's steps (None without faults)."""
        return fault_stats(self._step_pub)

    def __enter__(self) -> EdgeClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Undeclare everything."""
        for entity in (*self._subs, self._step_pub, self._reg_pub):
            with contextlib.suppress(Exception):
                entity.undeclare()

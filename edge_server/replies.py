"""The edge's replies to agents: one declared publisher per key, every reply signed.

register_ack and result go through declared publishers (BLOCK congestion control, reliable,
express); an error is a plain put, because any sender can name any agent id and each declared
key costs the session memory for good. Every one carries the edge's Ed25519 signature over the
request it answers (protocol/auth.py).
"""

from __future__ import annotations

import contextlib
import logging
import threading
from typing import TYPE_CHECKING, Any

from protocol import keys as K
from protocol.auth import EdgeSigner, ReplyType
from protocol.codec import encode, error_reply
from protocol.messages import ErrorMessage

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger("heform.edge")


class Replies:
    """Publishers and signatures of one edge's replies."""

    def __init__(self, session: zenoh.Session, fleet: str, signer: EdgeSigner) -> None:
        self.session = session
        self.fleet = fleet
        self.signer = signer
        self._publishers: dict[str, Any] = {}
        self._lock = threading.Lock()

    def _publisher(self, key: str) -> Any:
        """A declared publisher per key: BLOCK congestion control, reliable, express.

        express sends each reply at once rather than waiting to batch it with others: on
        loopback it takes the N = 10 round trip from ~9 ms to ~5 ms.
        """
        import zenoh

        with self._lock:
            pub = self._publishers.get(key)
            if pub is None:
                pub = self.session.declare_publisher(
                    key,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    reliability=zenoh.Reliability.RELIABLE,
                    express=True,
                )
                self._publishers[key] = pub
            return pub

    def publish(self, key: str, data: bytes) -> None:
        """An unsigned put on a declared publisher (the edge's own status)."""
        self._publisher(key).put(data)

    def reply(
        self,
        key: str,
        data: bytes,
        msg_type: ReplyType,
        agent_id: int,
        key_set_id: str | None,
        seq: int | None,
    ) -> None:
        """A reply to an agent with its signature attached."""
        att = self.signer.attachment(self.fleet, msg_type, agent_id, key_set_id, seq, data)
        self._publisher(key).put(data, attachment=att)

    def error(
        self,
        agent_id: int,
        exc: BaseException,
        level: int = logging.INFO,
        *,
        key_set_id: str | None = None,
    ) -> str:
        """Send the signed ErrorMessage for a refused request (never raises); its code.

        ``key_set_id`` is the request's, when it names one: the signature covers it.
        """
        msg: ErrorMessage = error_reply(exc, agent_id=agent_id)
        log.log(
            level,
            "agent %d: %s%s: %s",
            agent_id,
            msg.code.value,
            "" if msg.seq is None else f" (seq {msg.seq})",
            msg.message,
        )
        try:
            import zenoh

            data = encode(msg)
            att = self.signer.attachment(self.fleet, "error", agent_id, key_set_id, msg.seq, data)
            self.session.put(
                K.error_key(self.fleet, agent_id),
                data,
                congestion_control=zenoh.CongestionControl.BLOCK,
                express=True,
                attachment=att,
            )
        except Exception:
            log.exception("could not publish an error reply to agent %d", agent_id)
        return msg.code.value

    def close(self) -> None:
        """Undeclare every publisher."""
        with self._lock:
            for pub in self._publishers.values():
                with contextlib.suppress(Exception):
                    pub.undeclare()
            self._publishers.clear()

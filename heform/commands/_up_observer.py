"""What ``heform up`` sees of the system it started: edge and agent tokens, the world's status."""

from __future__ import annotations

import contextlib
import threading

import zenoh

from protocol import keys as K
from protocol import sim_messages as S


class Observer:
    """A passive client session: sees the edge's and agents' tokens and the world's status."""

    def __init__(self, session: zenoh.Session, fleet: str) -> None:
        self.edge_alive = threading.Event()
        self.sim_seen = threading.Event()
        self.ready: set[int] = set()
        self._lock = threading.Lock()
        self._entities: list[zenoh.Subscriber[None]] = [
            session.liveliness().declare_subscriber(
                K.edge_alive_pattern(fleet), self._on_token, history=True
            ),
            session.liveliness().declare_subscriber(
                K.agent_alive_pattern(fleet), self._on_agent_token, history=True
            ),
            session.declare_subscriber(S.status_key(fleet), self._on_status),
        ]

    def _on_token(self, sample: zenoh.Sample) -> None:
        """The edge's liveliness token appeared (zenoh's callback thread)."""
        if sample.kind == zenoh.SampleKind.PUT:
            self.edge_alive.set()

    def _on_agent_token(self, sample: zenoh.Sample) -> None:
        """An agent's token appeared (registered and warmed up) or went."""
        try:
            agent = K.parse_agent_key(str(sample.key_expr)).agent_id
        except Exception:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.ready.add(agent)
            else:
                self.ready.discard(agent)

    def _on_status(self, _sample: zenoh.Sample) -> None:
        """The world published its status: it runs."""
        self.sim_seen.set()

    def agents_ready(self, n: int) -> bool:
        """Every agent 0..n-1 holds its liveliness token (registered and warmed up)."""
        with self._lock:
            return all(i in self.ready for i in range(n))

    def close(self) -> None:
        """Undeclare the subscriptions."""
        for e in self._entities:
            with contextlib.suppress(Exception):
                e.undeclare()

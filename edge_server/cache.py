"""The edge's only memory: a bounded LRU of registrations and per-key-set sequence numbers.

Nothing here is needed for correctness across restarts: a step naming a key set the edge does
not hold is answered UNKNOWN_KEY_SET and the agent registers again. Sequence numbers are kept
per (agent, key set) so that a re-registration with new keys starts a fresh sequence.

Only a served result consumes a seq (docs/protocol.md §2, §7): :meth:`RegistrationCache.check_seq`
*reserves* a seq while its step is evaluated, :meth:`~RegistrationCache.commit` makes it the
newest served one once the result is out, and :meth:`~RegistrationCache.release` forgets the
reservation when the step is refused after all, so a valid retry at that seq is served.

    >>> c = RegistrationCache(capacity=2)
    >>> [c.put(k, f"keys-{k[1]}") for k in [(0, "a"), (1, "b"), (2, "c")]]
    [True, True, True]
    >>> c.get((0, "a")) is None, c.get((2, "c")), len(c)
    (True, 'keys-c', 2)
    >>> c.check_seq((2, "c"), 5), c.check_seq((2, "c"), 5), c.check_seq((2, "c"), 4)
    ('ok', 'duplicate', 'stale')
    >>> c.release((2, "c"), 5); c.check_seq((2, "c"), 4)
    'ok'
    >>> c.commit((2, "c"), 4); c.check_seq((2, "c"), 4), c.put((2, "c"), "new edges")
    ('duplicate', False)
    >>> c.get((2, "c")), c.check_seq((2, "c"), 3)
    ('new edges', 'stale')
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Hashable
from dataclasses import dataclass, field
from typing import Generic, Literal, TypeVar

V = TypeVar("V")
SeqVerdict = Literal["ok", "duplicate", "stale", "unknown"]


@dataclass
class _Entry(Generic[V]):
    """One cached key set, the newest seq served for it and the seqs being evaluated."""

    value: V
    newest_seq: int | None = None  # the newest seq answered with a result
    in_flight: set[int] = field(default_factory=set)  # reserved: being evaluated

    def newest(self) -> int | None:
        """The newest seq served or being served (None: none yet)."""
        top = max(self.in_flight, default=None)
        if self.newest_seq is None:
            return top
        return self.newest_seq if top is None else max(top, self.newest_seq)


class RegistrationCache(Generic[V]):
    """Thread-safe LRU: (agent_id, key_set_id) → registration material, plus seq tracking."""

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"cache capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self._items: OrderedDict[Hashable, _Entry[V]] = OrderedDict()
        self._lock = threading.Lock()
        self.evictions = 0

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)

    def put(self, key: Hashable, value: V) -> bool:
        """Store ``key`` (or replace its value); True if it was new. Evicts the LRU entry.

        The same key set again replaces the value (a re-registration may name other edges)
        and keeps the key set's sequence state.
        """
        with self._lock:
            entry = self._items.get(key)
            if entry is not None:
                entry.value = value
                self._items.move_to_end(key)
                return False
            self._items[key] = _Entry(value)
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)
                self.evictions += 1
            return True

    def get(self, key: Hashable) -> V | None:
        """The cached value (and mark it recently used), or None."""
        with self._lock:
            entry = self._items.get(key)
            if entry is None:
                return None
            self._items.move_to_end(key)
            return entry.value

    def check_seq(self, key: Hashable, seq: int) -> SeqVerdict:
        """Reserve ``seq`` if newer than every seq served or being served.

        'duplicate' for the newest one (or one being evaluated), 'stale' for an older one. An
        'ok' must be followed by :meth:`commit` (result sent) or :meth:`release` (refused).
        """
        with self._lock:
            entry = self._items.get(key)
            if entry is None:
                return "unknown"
            newest = entry.newest()
            if seq in entry.in_flight or seq == newest:
                return "duplicate"
            if newest is not None and seq < newest:
                return "stale"
            entry.in_flight.add(seq)
            return "ok"

    def commit(self, key: Hashable, seq: int) -> None:
        """The reserved ``seq`` was answered with a result: it is consumed."""
        with self._lock:
            entry = self._items.get(key)
            if entry is None:
                return  # evicted meanwhile: its seq state went with it
            entry.in_flight.discard(seq)
            if entry.newest_seq is None or seq > entry.newest_seq:
                entry.newest_seq = seq

    def release(self, key: Hashable, seq: int) -> None:
        """The reserved ``seq`` was refused after all: a retry at it may be served."""
        with self._lock:
            entry = self._items.get(key)
            if entry is not None:
                entry.in_flight.discard(seq)

    def agents(self) -> set[int]:
        """Distinct agent ids with at least one cached key set (keys are (agent, key set))."""
        with self._lock:
            return {k[0] for k in self._items if isinstance(k, tuple) and k}

    def discard_agent(self, agent_id: int, keep: Hashable) -> int:
        """Drop the agent's other key sets (a new registration replaces the old keys)."""
        with self._lock:
            stale = [k for k in self._items if isinstance(k, tuple) and k[0] == agent_id]
            stale = [k for k in stale if k != keep]
            for k in stale:
                del self._items[k]
            return len(stale)

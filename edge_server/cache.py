"""The edge's only memory: a bounded LRU of registrations and per-key-set sequence numbers.

Nothing here is needed for correctness across restarts: a step naming a key set the edge does
not hold is answered UNKNOWN_KEY_SET and the agent registers again. Sequence numbers are kept
per (agent, key set) so that a re-registration with new keys starts a fresh sequence.

    >>> c = RegistrationCache(capacity=2)
    >>> [c.put(k, f"keys-{k[1]}") for k in [(0, "a"), (1, "b"), (2, "c")]]
    [True, True, True]
    >>> c.get((0, "a")) is None, c.get((2, "c")), len(c)
    (True, 'keys-c', 2)
    >>> c.check_seq((2, "c"), 5), c.check_seq((2, "c"), 5), c.check_seq((2, "c"), 4)
    ('ok', 'duplicate', 'stale')
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Hashable
from dataclasses import dataclass
from typing import Generic, Literal, TypeVar

V = TypeVar("V")
SeqVerdict = Literal["ok", "duplicate", "stale", "unknown"]


@dataclass
class _Entry(Generic[V]):
    """One cached key set and the newest sequence number accepted for it."""

    value: V
    newest_seq: int | None = None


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
        """Store (or refresh) ``key``; True if it was new. Evicts the least recently used."""
        with self._lock:
            entry = self._items.get(key)
            if entry is not None:
                self._items.move_to_end(key)
                return False  # same key set again: keep its sequence state (idempotent)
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
        """Accept ``seq`` if newer than every accepted one; else 'duplicate' or 'stale'."""
        with self._lock:
            entry = self._items.get(key)
            if entry is None:
                return "unknown"
            if entry.newest_seq is not None:
                if seq == entry.newest_seq:
                    return "duplicate"
                if seq < entry.newest_seq:
                    return "stale"
            entry.newest_seq = seq
            return "ok"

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

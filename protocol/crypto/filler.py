"""A bounded stock of precomputed items, refilled by a daemon thread while its owner is idle.

Both pools of encryptions of zero use it: the LWE scheme's Enc(0) blocks (protocol.crypto.pool)
and the ring family's RGSW-of-zero (protocol.crypto.rlwe.keys). ``produce`` makes one batch
from the filler's own random stream; the owner pauses the filler while its step is on the
clock, so the precomputation only uses the idle part of the period.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable, Sequence
from typing import Generic, TypeVar

from protocol.crypto.rng import CryptoRng

T = TypeVar("T")

#: granularity of the filler's waits: how soon it notices close() or room in the stock
WAIT_S = 0.5


class Filler(Generic[T]):
    """Up to ``capacity`` items, made ``batch`` at a time by ``produce(rng)``."""

    def __init__(
        self,
        produce: Callable[[CryptoRng], Sequence[T]],
        *,
        capacity: int,
        batch: int,
        rng: CryptoRng,
        name: str,
    ) -> None:
        self._produce = produce
        self.batch = max(1, batch)
        self.capacity = max(1, capacity)
        self._rng = rng  # owned by the filler thread
        self.items: deque[T] = deque()
        self.cond = threading.Condition()
        self._stop = threading.Event()
        # Set while the filler may run; the owner clears it for the busy part of its period.
        self._idle = threading.Event()
        self._idle.set()
        self._name = name
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Start the background filler (once)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._fill, name=self._name, daemon=True)
            self._thread.start()

    def _fill(self) -> None:
        while not self._stop.is_set():
            with self.cond:
                while len(self.items) + self.batch > self.capacity and not self._stop.is_set():
                    self.cond.wait(WAIT_S)
            while not self._idle.wait(WAIT_S):
                if self._stop.is_set():
                    return
            if self._stop.is_set():
                return
            made = self._produce(self._rng)
            with self.cond:
                self.items.extend(made)
                self.cond.notify_all()

    def pause(self) -> None:
        """Hold the filler after its current batch (the owner's step is on the clock)."""
        self._idle.clear()

    def resume(self) -> None:
        """Let the filler run again (the owner is idle until its next step)."""
        self._idle.set()

    def __len__(self) -> int:
        with self.cond:
            return len(self.items)

    def wait_filled(self, count: int, timeout: float) -> bool:
        """Block until at least ``count`` items are ready or ``timeout`` seconds pass."""
        with self.cond:
            return self.cond.wait_for(lambda: len(self.items) >= count, timeout)

    def pop(self, count: int) -> list[T]:
        """Up to ``count`` items, oldest first (fewer if the stock is short)."""
        with self.cond:
            got = [self.items.popleft() for _ in range(min(count, len(self.items)))]
            self.cond.notify_all()
        return got

    def close(self) -> None:
        """Stop the filler thread."""
        self._stop.set()
        self._idle.set()
        with self.cond:
            self.cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=5)

"""Offline/online split: encryptions of zero precomputed in the background.

An online Enc2 then costs one copy plus l·(N+1) modular additions of m·B^i (the non-zero
entries of m·R), instead of drawing l·(N+1)·N fresh uniform entries and an A·sk product.
"""

from __future__ import annotations

import threading
from collections import deque

import numpy as np

from protocol.crypto.ring import Elems
from protocol.crypto.rng import CryptoRng
from protocol.crypto.secret import SecretContext, SecretKey


class ZeroPool:
    """A bounded pool of Enc(0_{l(N+1)}) blocks, refilled by a daemon thread.

    >>> ctx = SecretContext.for_preset("paper")
    >>> rng = CryptoRng.from_seed(3)
    >>> sk = ctx.keygen(rng)
    >>> with ZeroPool(ctx, sk, capacity=4, rng=rng.spawn("pool")) as pool:
    ...     _ = pool.wait_filled(4, timeout=30.0)
    ...     ctx.dec(sk, ctx.mult(ctx.enc2(sk, [7], pool=pool), ctx.enc(sk, [6], rng))).tolist()
    [42]
    """

    def __init__(
        self,
        ctx: SecretContext,
        sk: SecretKey,
        capacity: int = 64,
        rng: CryptoRng | None = None,
        batch: int = 4,
        start: bool = True,
    ) -> None:
        self.ctx = ctx
        self._sk = sk
        self._batch = max(1, batch)
        # Whole batches only: a take of ``batch`` blocks is then one contiguous slice.
        self.capacity = -(-max(capacity, 1) // self._batch) * self._batch
        self._rng = rng or CryptoRng()
        # The filler thread owns _rng; on-the-spot misses draw from their own stream.
        self._miss_rng = self._rng.spawn("miss")
        # (block array, index): consecutive indices of one array can leave as a view
        self._items: deque[tuple[Elems, int]] = deque()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        # Set while the filler may run; an agent clears it for the busy part of its period.
        self._idle = threading.Event()
        self._idle.set()
        self.misses = 0
        self._thread: threading.Thread | None = None
        if start:
            self.start()

    def start(self) -> None:
        """Start the background filler."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._fill, name="zero-pool", daemon=True)
            self._thread.start()

    def _fill(self) -> None:
        while not self._stop.is_set():
            with self._cond:
                while len(self._items) + self._batch > self.capacity and not self._stop.is_set():
                    self._cond.wait(0.5)
            while not self._idle.wait(0.5):
                if self._stop.is_set():
                    return
            if self._stop.is_set():
                return
            want = self._batch
            block = self.ctx.enc_zero_block(self._sk, want, self._rng)
            with self._cond:
                self._items.extend((block, i) for i in range(want))
                self._cond.notify_all()

    def pause(self) -> None:
        """Hold the filler after its current batch (the owner's step is on the clock)."""
        self._idle.clear()

    def resume(self) -> None:
        """Let the filler run again (the owner is idle until its next step)."""
        self._idle.set()

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)

    def wait_filled(self, count: int, timeout: float) -> bool:
        """Block until at least ``count`` blocks are ready or ``timeout`` seconds pass."""
        with self._cond:
            return self._cond.wait_for(lambda: len(self._items) >= count, timeout)

    def take(self, count: int) -> Elems:
        """``count`` blocks, stacked; computed on the spot (and counted) when the pool is dry."""
        if count == 0:
            # np.stack refuses an empty list; an empty message still needs a well-shaped O.
            ps = self.ctx.params
            return self.ctx.ring.zeros((0, ps.rows, ps.n + 1))
        got: list[tuple[Elems, int]] = []
        with self._cond:
            while self._items and len(got) < count:
                got.append(self._items.popleft())
            self._cond.notify_all()
        missing = count - len(got)
        if not missing:
            base, first = got[0]
            if all(b is base and i == first + k for k, (b, i) in enumerate(got)):
                # The popped blocks are ours alone and adjacent: a view, no copy of megabytes.
                return base[first : first + count]
        out = [b[i] for b, i in got]
        if missing:
            self.misses += missing
            fresh = self.ctx.enc_zero_block(self._sk, missing, self._miss_rng)
            out.extend(fresh[i] for i in range(missing))
        return np.stack(out)

    def close(self) -> None:
        """Stop the filler thread."""
        self._stop.set()
        self._idle.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def __enter__(self) -> ZeroPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

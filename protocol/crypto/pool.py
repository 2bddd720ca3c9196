"""Offline/online split: encryptions of zero precomputed in the background.

An online Enc2 then costs one copy plus l·(N+1) modular additions of m·B^i (the non-zero
entries of m·R), instead of drawing l·(N+1)·N fresh uniform entries and an A·sk product.
"""

from __future__ import annotations

import numpy as np

from protocol.crypto.filler import Filler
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
        rng = rng or CryptoRng()
        # The filler thread owns rng; on-the-spot misses draw from their own stream.
        self._miss_rng = rng.spawn("miss")
        # (block array, index): consecutive indices of one array can leave as a view
        self._filler: Filler[tuple[Elems, int]] = Filler(
            self._blocks, capacity=self.capacity, batch=self._batch, rng=rng, name="zero-pool"
        )
        self.misses = 0
        if start:
            self.start()

    def _blocks(self, rng: CryptoRng) -> list[tuple[Elems, int]]:
        block = self.ctx.enc_zero_block(self._sk, self._batch, rng)
        return [(block, i) for i in range(self._batch)]

    def start(self) -> None:
        """Start the background filler."""
        self._filler.start()

    def pause(self) -> None:
        """Hold the filler after its current batch (the owner's step is on the clock)."""
        self._filler.pause()

    def resume(self) -> None:
        """Let the filler run again (the owner is idle until its next step)."""
        self._filler.resume()

    def __len__(self) -> int:
        return len(self._filler)

    def wait_filled(self, count: int, timeout: float) -> bool:
        """Block until at least ``count`` blocks are ready or ``timeout`` seconds pass."""
        return self._filler.wait_filled(count, timeout)

    def take(self, count: int) -> Elems:
        """``count`` blocks, stacked; computed on the spot (and counted) when the pool is dry."""
        if count == 0:
            # np.stack refuses an empty list; an empty message still needs a well-shaped O.
            ps = self.ctx.params
            return self.ctx.ring.zeros((0, ps.rows, ps.n + 1))
        got = self._filler.pop(count)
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
        self._filler.close()

    def __enter__(self) -> ZeroPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

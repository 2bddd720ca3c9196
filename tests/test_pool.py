"""Tests of protocol.crypto.pool: pooled Enc2, miss counting, shutdown."""

from __future__ import annotations

from typing import Final

import numpy as np
import pytest

from protocol.crypto.pool import ZeroPool
from protocol.crypto.rng import CryptoRng
from protocol.crypto.secret import SecretContext

TIMEOUT: Final = 30.0  # generous: the machine may be busy; nothing here sleeps


@pytest.mark.parametrize(
    ("name", "limbs"), [("paper", False), ("u64@N16", False), ("u64@N16", True)]
)
def test_pooled_enc2_decrypts(name: str, limbs: bool) -> None:
    ctx = SecretContext.for_preset(name, prefer_limbs=limbs)
    rng = CryptoRng.from_seed(f"pool/{name}")
    sk = ctx.keygen(rng)
    with ZeroPool(ctx, sk, capacity=6, rng=rng.spawn("pool"), batch=3) as pool:
        assert pool.wait_filled(6, timeout=TIMEOUT)
        assert len(pool) == 6
        m = ctx.enc2(sk, [7, -8, 9], pool=pool)
        c = ctx.enc(sk, [6, 5, -4], rng)
        assert ctx.dec(sk, ctx.mult(m, c)).tolist() == [42, -40, -36]
        assert pool.misses == 0


def test_misses_are_counted_and_still_correct() -> None:
    ctx = SecretContext.for_preset("paper")
    rng = CryptoRng.from_seed("miss")
    sk = ctx.keygen(rng)
    pool = ZeroPool(ctx, sk, capacity=4, rng=rng.spawn("pool"), start=False)
    try:
        assert len(pool) == 0
        m = ctx.enc2(sk, [3, 4, 5], pool=pool)
        assert pool.misses == 3
        c = ctx.enc(sk, [2, 2, 2], rng)
        assert ctx.dec(sk, ctx.mult(m, c)).tolist() == [6, 8, 10]
        pool.start()
        assert pool.wait_filled(4, timeout=TIMEOUT)
        ctx.enc2(sk, [1, 1, 1, 1, 1, 1], pool=pool)  # four from the pool, two on the spot
        assert pool.misses == 5
    finally:
        pool.close()


def test_pool_blocks_are_fresh_each_time() -> None:
    ctx = SecretContext.for_preset("u64@N16")
    rng = CryptoRng.from_seed("fresh")
    sk = ctx.keygen(rng)
    with ZeroPool(ctx, sk, capacity=4, rng=rng.spawn("pool")) as pool:
        assert pool.wait_filled(2, timeout=TIMEOUT)
        a = pool.take(1)
        assert pool.wait_filled(2, timeout=TIMEOUT)
        b = pool.take(1)
        assert not np.array_equal(a, b)  # an encryption of zero is never handed out twice


def test_close_stops_the_thread() -> None:
    ctx = SecretContext.for_preset("u64@N16")
    rng = CryptoRng.from_seed("close")
    sk = ctx.keygen(rng)
    pool = ZeroPool(ctx, sk, capacity=2, rng=rng.spawn("pool"))
    assert pool.wait_filled(2, timeout=TIMEOUT)  # full: the filler waits on its condition
    thread = pool._filler._thread
    assert thread is not None and thread.is_alive()
    pool.close()
    thread.join(timeout=TIMEOUT)
    assert not thread.is_alive()
    # a closed pool still serves, on the spot
    before = pool.misses
    pool.take(len(pool) + 1)
    assert pool.misses == before + 1


def test_empty_message_takes_no_blocks() -> None:
    ctx = SecretContext.for_preset("paper")
    rng = CryptoRng.from_seed("empty")
    sk = ctx.keygen(rng)
    pool = ZeroPool(ctx, sk, capacity=2, rng=rng.spawn("pool"), start=False)
    m = ctx.enc2(sk, np.zeros(0, dtype=np.int64), pool=pool)
    assert m.shape == (0,)
    assert ctx.ring.shape(m.data) == (0, 264, 11)
    assert pool.misses == 0


def test_a_whole_batch_leaves_as_one_contiguous_view() -> None:
    # An agent takes a step's Enc2 masks at once: no copy of megabytes, and still fresh masks.
    ctx = SecretContext.for_preset("paper")
    rng = CryptoRng.from_seed("batch-view")
    sk = ctx.keygen(rng)
    with ZeroPool(ctx, sk, capacity=5, rng=rng.spawn("pool"), batch=3) as pool:
        assert pool.capacity == 6  # whole batches only
        assert pool.wait_filled(6, timeout=TIMEOUT)
        pool.close()
        first = pool.take(3)
        second = pool.take(3)
        assert first.base is not None and first.flags.c_contiguous
        assert first.dtype == np.uint16  # the limb ring's storage form
        assert not np.shares_memory(first, second)
        m = ctx.enc2(sk, [2, 3, 4], pool=None, rng=rng)
        assert m.data.dtype == np.uint16
        # A take that spans two batches is stacked, and decrypts all the same.
    with ZeroPool(ctx, sk, capacity=4, rng=rng.spawn("pool2"), batch=2) as pool:
        assert pool.wait_filled(4, timeout=TIMEOUT)
        pool.close()
        pool.take(1)
        spanning = ctx.enc2(sk, [5, 6], pool=pool)
        c = ctx.enc(sk, [7, 8], rng)
        assert ctx.dec(sk, ctx.mult(spanning, c)).tolist() == [35, 48]
        assert pool.misses == 0


def test_a_paused_pool_does_not_refill_until_resumed() -> None:
    ctx = SecretContext.for_preset("paper@N4")
    rng = CryptoRng.from_seed("pool/pause")
    sk = ctx.keygen(rng)
    with ZeroPool(ctx, sk, capacity=4, rng=rng.spawn("pool"), batch=2) as pool:
        # Full: the filler waits for room, so no batch is under way when pause() comes.
        assert pool.wait_filled(4, timeout=TIMEOUT)
        pool.pause()
        pool.take(4)
        # Paused: nothing arrives within a bounded wait, though there is room for it.
        assert not pool.wait_filled(2, timeout=1.0)
        assert len(pool) == 0
        pool.resume()
        assert pool.wait_filled(4, timeout=TIMEOUT)
        m = ctx.enc2(sk, [3, 4], pool=pool)
        assert ctx.dec(sk, ctx.mult(m, ctx.enc(sk, [5, 6], rng))).tolist() == [15, 24]


def test_close_stops_a_paused_filler() -> None:
    ctx = SecretContext.for_preset("paper@N4")
    rng = CryptoRng.from_seed("pool/pause-close")
    pool = ZeroPool(ctx, ctx.keygen(rng), capacity=2, rng=rng.spawn("pool"), batch=2)
    pool.pause()
    pool.close()
    assert pool._filler._thread is not None and not pool._filler._thread.is_alive()

"""agent_client/shm.py: large messages through the agent's own shared-memory pool, bit for bit."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from typing import Any

import pytest
import zenoh

from agent_client.shm import SHM_MIN_BYTES, ShmPublisher, ShmPutter
from heform.supervisor import free_port, port_accepting, wait_for
from runtime.zenoh_config import ZenohOptions, open_session

PY = [sys.executable, "-m", "heform"]
KEY = "heform-test/shm"


@pytest.fixture(scope="module")
def sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """A router process on a free loopback port and two client sessions of it."""
    port = free_port()
    proc = subprocess.Popen(
        [*PY, "router", "--listen", f"tcp/127.0.0.1:{port}", "--log-level", "WARNING"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    wait_for(lambda: port_accepting("127.0.0.1", port), 30, "router")
    endpoint = f"tcp/127.0.0.1:{port}"
    tx = open_session(ZenohOptions(connect=(endpoint,)))
    rx = open_session(ZenohOptions(connect=(endpoint,)))
    yield tx, rx
    tx.close()
    rx.close()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(15) == 0


class Inbox:
    """Payloads received on KEY, with a condition to wait on."""

    def __init__(self) -> None:
        self.got: list[bytes] = []
        self.cond = threading.Condition()

    def on_sample(self, sample: zenoh.Sample) -> None:
        with self.cond:
            self.got.append(sample.payload.to_bytes())
            self.cond.notify_all()

    def wait(self, n: int) -> list[bytes]:
        with self.cond:
            assert self.cond.wait_for(lambda: len(self.got) >= n, 20), len(self.got)
            return list(self.got)


@contextmanager
def link(sessions: tuple[zenoh.Session, ...]) -> Iterator[tuple[Any, Inbox]]:
    """A publisher on KEY from the first session, matched by an Inbox on the second."""
    tx, rx = sessions
    inbox = Inbox()
    sub = rx.declare_subscriber(KEY, inbox.on_sample)
    pub = tx.declare_publisher(KEY, congestion_control=zenoh.CongestionControl.BLOCK)
    try:
        wait_for(lambda: pub.matching_status.matching, 10, "subscriber")
        yield pub, inbox
    finally:
        sub.undeclare()
        with suppress(zenoh.ZError):  # a test may have undeclared it already
            pub.undeclare()


def test_pieces_arrive_as_their_concatenation(sessions: tuple[zenoh.Session, ...]) -> None:
    with link(sessions) as (pub, inbox):
        big = os.urandom(3 * SHM_MIN_BYTES + 17)  # odd lengths: no padding may slip in
        messages = [
            [
                b"\x85",
                b"head" * 3,
                big[: SHM_MIN_BYTES + 5],
                b"\xc6",
                memoryview(big)[SHM_MIN_BYTES + 5 :],
            ],
            [bytearray(big)],
            [b"small", b" message"],  # below SHM_MIN_BYTES: a plain put
        ]
        putter = ShmPutter(largest_bytes=len(big) + 100)
        assert putter.enabled
        how = [putter.put(pub, m) for m in messages]
        got = inbox.wait(len(messages))
    assert how == ["shm", "shm", "bytes"]
    assert got == [b"".join(bytes(p) for p in m) for m in messages]
    assert (putter.shm_puts, putter.copied_puts) == (2, 1)


def test_a_full_pool_falls_back_to_a_plain_put(sessions: tuple[zenoh.Session, ...]) -> None:
    # A pool for one message and a message that does not fit it: nothing is lost or cut.
    with link(sessions) as (pub, inbox):
        putter = ShmPutter(largest_bytes=2 * SHM_MIN_BYTES, buffers=1)
        data = os.urandom(3 * SHM_MIN_BYTES)
        how = putter.put(pub, [data])
        got = inbox.wait(1)
    assert how == "bytes"
    assert got == [data]


def test_small_fleets_make_no_pool() -> None:
    assert not ShmPutter(largest_bytes=SHM_MIN_BYTES - 1).enabled
    assert ShmPutter(largest_bytes=SHM_MIN_BYTES).enabled


def test_delayed_puts_leave_through_the_pool_from_the_timer_thread(
    sessions: tuple[zenoh.Session, ...],
) -> None:
    # heform agent --delay-ms: the fault injector's thread puts through the same pool, and
    # every delayed message arrives whole, in order.
    from agent_client.faults import FaultConfig, FaultyPublisher

    with link(sessions) as (pub, inbox):
        putter = ShmPutter(largest_bytes=2 * SHM_MIN_BYTES)
        faulty = FaultyPublisher(ShmPublisher(pub, putter), FaultConfig(delay_ms=20.0, seed=1))
        messages = [os.urandom(SHM_MIN_BYTES + i) for i in range(3)]
        for m in messages:
            faulty.put(m)
        got = inbox.wait(len(messages))
        stats = faulty.stats()
        faulty.undeclare()  # stops the timer thread (and undeclares the publisher)
    assert got == messages
    assert stats["delayed"] == 3 and stats["dropped"] == 0
    assert (putter.shm_puts, putter.copied_puts) == (3, 0)

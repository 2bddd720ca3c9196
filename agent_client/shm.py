"""Large step requests written straight into a zenoh shared-memory buffer of the agent's own.

A ``put`` of ``bytes`` makes zenoh copy the message into its transport pool before a process
on the same host (the router) maps it; at N = 120 on the paper's modulus that copy is 26 MB.
Writing the encoded pieces (:func:`protocol.codec.encode_chunks`) into a buffer from this
process's :class:`zenoh.shm.ShmProvider` and putting the buffer skips both that copy and the
join of the pieces into one ``bytes``. Measured on the 2-core host: put of a 26 MB message
6.4 → 2.8 ms, and a fresh 26 MB join (3.6 ms with retained heap buffers, 15 ms without) no
longer happens. A receiver on another host gets the same bytes over the network.

Only ciphertexts and public metadata ever go through these buffers (they are what the edge
receives anyway); the secret key and the plaintexts never leave the agent's heap.

Everything falls back to a plain put: no shared memory on the host, a pool that is full
(a slow receiver still holds earlier buffers), or a message below :data:`SHM_MIN_BYTES`.
Every large message of the agent takes this path (steps, delayed steps of the fault injector,
the Register with its 17.6 MB of evaluation keys), so zenoh's own transport pool keeps its
stock 16 MiB: an agent at N = 120 holds one 79 MB pool in /dev/shm, not two.

    >>> putter = ShmPutter(largest_bytes=1000)  # small messages: no pool at all
    >>> putter.enabled
    False
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Sequence
from typing import Any, Final

log = logging.getLogger("heform.agent")

__all__ = ["SHM_BUFFERS", "SHM_MIN_BYTES", "ShmPublisher", "ShmPutter"]

_MiB: Final[int] = 1024 * 1024
#: below this a message is put as bytes: zenoh's own copy is cheap, and a pool costs memory
SHM_MIN_BYTES: Final[int] = 1 * _MiB
#: the pool holds this many largest messages: one being written, one in flight, one spare
SHM_BUFFERS: Final[int] = 3
#: pieces shorter than this are gathered into one write (each write is a call into zenoh)
_GATHER_BELOW: Final[int] = 64 * 1024


class ShmPutter:
    """Puts messages of ≥ SHM_MIN_BYTES through this process's own shared-memory pool."""

    def __init__(
        self,
        largest_bytes: int,
        *,
        min_bytes: int = SHM_MIN_BYTES,
        buffers: int = SHM_BUFFERS,
    ) -> None:
        self.min_bytes = min_bytes
        self.shm_puts = 0
        self.copied_puts = 0
        self._lock = threading.Lock()
        self._provider: Any = None
        if largest_bytes < min_bytes:
            return
        try:
            import zenoh.shm

            self._provider = zenoh.shm.ShmProvider.default_backend(buffers * largest_bytes)
            self._policy = zenoh.shm.GarbageCollect()
        except Exception as exc:  # no /dev/shm, a build without SHM, a container limit …
            log.info("no shared-memory pool for step requests (%s): plain puts", exc)
            self._provider = None

    @property
    def enabled(self) -> bool:
        """Whether large messages go through shared memory."""
        return self._provider is not None

    def put(self, publisher: Any, chunks: bytes | Sequence[bytes | bytearray | memoryview]) -> str:
        """Put the concatenation of ``chunks``; returns "shm" or "bytes" (how it went)."""
        parts = [chunks] if isinstance(chunks, bytes | bytearray) else list(chunks)
        size = sum(len(p) for p in parts)
        buf = self._alloc(size) if self._provider is not None and size >= self.min_bytes else None
        if buf is None:
            with self._lock:
                self.copied_puts += 1
            publisher.put(parts[0] if len(parts) == 1 else b"".join(parts))
            return "bytes"
        at = 0
        small = bytearray()

        def write(piece: bytes | bytearray) -> None:
            nonlocal at
            buf[at : at + len(piece)] = piece
            at += len(piece)

        for p in parts:
            if len(p) < _GATHER_BELOW:
                small += p
                continue
            if small:
                write(small)
                small.clear()
            # ZShmMut takes bytes or bytearray; a memoryview piece is copied once here.
            write(p if isinstance(p, bytes | bytearray) else bytes(p))
        if small:
            write(small)
        publisher.put(buf)
        with self._lock:
            self.shm_puts += 1
        return "shm"

    def _alloc(self, size: int) -> Any:
        """A buffer of ``size`` bytes from the pool, or None when it has no room now."""
        try:
            with self._lock:  # the fault injector's timer thread puts too
                return self._provider.alloc(size, policy=self._policy)
        except Exception as exc:
            log.debug("shared-memory pool full for %d bytes (%s): plain put", size, exc)
            return None


class ShmPublisher:
    """A zenoh publisher whose puts go through a :class:`ShmPutter` (same put/undeclare)."""

    def __init__(self, publisher: Any, putter: ShmPutter) -> None:
        self.publisher = publisher
        self.putter = putter

    def put(self, payload: bytes | Sequence[bytes | bytearray | memoryview]) -> str:
        """Put ``payload`` (or the concatenation of its pieces); returns "shm" or "bytes"."""
        return self.putter.put(self.publisher, payload)

    def undeclare(self) -> None:
        """Undeclare the publisher."""
        self.publisher.undeclare()

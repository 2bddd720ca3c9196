"""Resource limits of the edge process against hostile input: largest message, malloc arenas.

* zenoh reassembles a fragmented message completely before the edge sees it, up to its
  ``transport/link/rx/max_message_size`` (1 GiB by default). The protocol's largest message is
  64 MiB (docs/protocol.md §8), so the edge's session drops anything above 65 MiB in the
  transport: no reassembly buffer beyond that size, no reply (a message up to 65 MiB still
  gets its typed ``OVERSIZE``).
* glibc gives every thread that allocates its own malloc arena (up to 8 per core), and each
  arena keeps the space of the largest buffer it ever held; zenoh reassembles in whichever of
  its threads is running. Capping the arenas caps that retention at a couple of maximum-size
  messages (measured in tests/test_fuzz_edge.py; see docs/reliability.md).
* Within that cap, freed buffers below 64 MiB stay in the heap (glibc's mmap and trim
  thresholds): a step at N = 120 is 26 MB and was page-faulted anew on every request. The fuzz
  test measured the same memory growth with and without it.

    >>> EDGE_RX_MAX_MESSAGE_BYTES > 64 * 1024 * 1024
    True
"""

from __future__ import annotations

import logging
from typing import Any, Final

log = logging.getLogger("heform.edge")

_MiB: Final[int] = 1024 * 1024
# The protocol's 64 MiB limit plus room for zenoh's own headers and the key expression.
EDGE_RX_MAX_MESSAGE_BYTES: Final[int] = 65 * _MiB
# zenoh settings of the edge's session, for keys a --zenoh-config file leaves unset.
EDGE_ZENOH_DEFAULTS: Final[dict[str, Any]] = {
    "transport/link/rx/max_message_size": EDGE_RX_MAX_MESSAGE_BYTES,
}
# malloc arenas of the edge process (glibc's M_ARENA_MAX; its default is 8 per core).
MALLOC_ARENAS: Final[int] = 2
# Freed buffers up to one protocol message stay in the heap for the next request (a 26 MB
# step page-faulted its copies again every time), but at most this much free heap is kept.
EDGE_MMAP_THRESHOLD: Final[int] = 64 * _MiB
EDGE_TRIM_THRESHOLD: Final[int] = 64 * _MiB
M_ARENA_MAX: Final[int] = -8  # from glibc's malloc.h


def cap_malloc_arenas(arenas: int = MALLOC_ARENAS) -> bool:
    """Limit glibc's malloc arenas and heap retention (call before zenoh starts its threads).

    False where glibc's mallopt is missing or refused a setting.
    """
    from heform.malloc import mallopt, retain_freed_buffers

    ok = mallopt(M_ARENA_MAX, arenas)
    ok = retain_freed_buffers(EDGE_MMAP_THRESHOLD, EDGE_TRIM_THRESHOLD) and ok
    log.debug("malloc arenas capped at %d: %s", arenas, ok)
    return ok

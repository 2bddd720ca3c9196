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
M_ARENA_MAX: Final[int] = -8  # from glibc's malloc.h


def cap_malloc_arenas(arenas: int = MALLOC_ARENAS) -> bool:
    """Limit glibc's malloc arenas (call before zenoh starts its threads); False elsewhere.

    The edge deliberately does not keep freed buffers in its heap as agents do
    (``heform/malloc.py``): it made a 26 MB N = 120 step cheaper (p99 81–111 → 62–77 ms in
    ``heform bench scale``), but raised the fuzz test's memory growth to 188 MiB in one run,
    above its 162 MiB bound.
    """
    from heform.malloc import mallopt

    ok = mallopt(M_ARENA_MAX, arenas)
    log.debug("malloc arenas capped at %d: %s", arenas, ok)
    return ok

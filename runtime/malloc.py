"""Process-wide malloc tuning for the processes that encrypt (agents, simulations, benches).

A step at N = 120 on the paper's modulus allocates and frees tens of megabytes of numpy
buffers (fresh Enc2 masks, their A-parts and candidates). glibc serves buffers above its mmap
threshold with fresh ``mmap`` pages and returns them on free, so every step page-faults the
same megabytes again: measured ≈ 20 ms of an 85 ms fresh step (``heform reproduce keylength``
sampling, paper-N120). Raising the mmap and trim thresholds keeps freed buffers in the heap for
the next step. The edge does not call this: it holds hostile input and caps its malloc arenas
instead (``edge_server/limits.py``, where the measured trade is written down).

    >>> isinstance(retain_freed_buffers(), bool)
    True
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import sys
from typing import Final

log = logging.getLogger("runtime.malloc")

_MiB: Final[int] = 1024 * 1024
#: buffers up to this size come from the heap (glibc's default grows to at most 32 MiB)
MMAP_THRESHOLD: Final[int] = 128 * _MiB
#: free heap kept before glibc trims it back to the OS
TRIM_THRESHOLD: Final[int] = 512 * _MiB
_M_TRIM_THRESHOLD: Final[int] = -1  # glibc malloc.h
_M_MMAP_THRESHOLD: Final[int] = -3


def mallopt(param: int, value: int) -> bool:
    """glibc's ``mallopt(param, value)``; False where there is none (not Linux, musl, …)."""
    if not sys.platform.startswith("linux"):
        return False
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        return bool(ctypes.CDLL(name).mallopt(param, value))
    except (OSError, AttributeError):  # musl and friends: no mallopt
        return False


def retain_freed_buffers(
    mmap_threshold: int = MMAP_THRESHOLD, trim_threshold: int = TRIM_THRESHOLD
) -> bool:
    """Keep freed large buffers for reuse (glibc only); False where there is nothing to tune."""
    ok = mallopt(_M_MMAP_THRESHOLD, mmap_threshold)
    ok = mallopt(_M_TRIM_THRESHOLD, trim_threshold) and ok
    log.debug("malloc keeps freed buffers up to %d bytes: %s", mmap_threshold, ok)
    return ok

"""What a benchmark records about its host, including a speed gauge to compare hosts by.

Absolute milliseconds move with the machine: the same code measured 2026-12-14 and 2026-12-17
on "2 vCPUs" differed 3× in the pure-Python reference alone. :func:`speed_gauge_ms` times a
fixed pure-Python workload of the kind the reference runs (84-bit modular products), so a
figure can be read against the host it was measured on: ratios within one run compare code,
the gauge compares hosts.
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from typing import Any, Final

#: 10^25 (the paper's modulus at N = 120) and a fixed multiplier: no input, no randomness
_Q: Final[int] = 10**25
_ROUNDS: Final[int] = 200_000
_REPEATS: Final[int] = 5


def speed_gauge_ms() -> float:
    """Median milliseconds of 200 000 modular products of 84-bit ints (lower is faster)."""
    times = []
    for _ in range(_REPEATS):
        x = 1234567890123456789012345
        t0 = time.perf_counter()
        for _ in range(_ROUNDS):
            x = (x * 7654321987654321 + 12345) % _Q
        times.append(1000.0 * (time.perf_counter() - t0))
    return round(statistics.median(times), 2)


def host_info() -> dict[str, Any]:
    """CPUs, Python, machine, load average, whether the compiled kernels run, the gauge."""
    from protocol.crypto import kernels

    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = None
    return {
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "machine": platform.machine(),
        "loadavg": load,
        "kernels": kernels.enabled(),
        "speed_gauge_ms": speed_gauge_ms(),
    }

"""Small figures every report prints: nearest-rank percentiles and their text."""

from __future__ import annotations

from collections.abc import Sequence


def percentile(values: Sequence[float], q: float) -> float | None:
    """The q-th percentile (nearest rank on sorted samples), None without samples.

    >>> percentile([3.0, 1.0, 2.0], 50), percentile([], 99)
    (2.0, None)
    """
    if not values:
        return None
    s = sorted(values)
    return float(s[max(0, min(len(s) - 1, round(q / 100.0 * (len(s) - 1))))])


def fmt(x: float | None, spec: str = ".2f") -> str:
    """``x`` formatted, or "-" for a missing figure.

    >>> fmt(1.2345), fmt(None), fmt(0.5, ".1%")
    ('1.23', '-', '50.0%')
    """
    return "-" if x is None else format(x, spec)

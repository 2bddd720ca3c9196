"""Transient metrics of a distance-error trace and the statistics over Monte Carlo runs.

Settling time: the first time after which |e(t)| stays below max(2 % of |e(0)|, 5 mm) up to the
end of the horizon (``inf`` if it never does, or if the run diverged). Peak overshoot: how far
the error crosses zero on the far side of where it started, max(0, −sign(e(0))·e(t)), in metres.
The band of a set of runs is the 2.5–97.5 percentile range across runs at each time (the
run-to-run variability the paper's "95 % confidence interval" describes); the interval of a
mean is a seeded percentile bootstrap.

>>> t = np.linspace(0.0, 10.0, 1001)
>>> e = 0.2 * np.exp(-t)
>>> round(settling_time(t, e), 2)
3.69
>>> peak_overshoot(e)
0.0
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np
import numpy.typing as npt

__all__ = [
    "BOOTSTRAP_RESAMPLES",
    "SETTLE_ABS",
    "SETTLE_REL",
    "Band",
    "band",
    "band_gap",
    "integrated_abs_error",
    "mean_ci",
    "peak_overshoot",
    "settling_threshold",
    "settling_time",
]

F64 = npt.NDArray[np.float64]

SETTLE_REL: Final[float] = 0.02  # fraction of the initial error
SETTLE_ABS: Final[float] = 0.005  # metres; the floor wins for the paper's 0.2 m initial error
BAND_LO: Final[float] = 2.5
BAND_HI: Final[float] = 97.5
BOOTSTRAP_RESAMPLES: Final[int] = 2000


def settling_threshold(e0: float) -> float:
    """max(2 % of |e(0)|, 5 mm)."""
    return max(SETTLE_REL * abs(e0), SETTLE_ABS)


def settling_time(t: F64, e: F64) -> float:
    """First time after which |e| stays below the threshold; inf if never (NaN = diverged)."""
    thr = settling_threshold(float(e[0]))
    outside = ~(np.abs(e) < thr)  # NaN counts as outside
    if not outside.any():
        return float(t[0])
    last = int(np.flatnonzero(outside)[-1])
    return float(t[last + 1]) if last + 1 < len(t) else math.inf


def peak_overshoot(e: F64) -> float:
    """max(0, −sign(e0)·e) over the finite part of the trace (metres)."""
    finite = e[np.isfinite(e)]
    if finite.size == 0:
        return 0.0
    sign = 1.0 if finite[0] >= 0 else -1.0
    return float(max(0.0, float(np.max(-sign * finite))))


def integrated_abs_error(t: F64, e: F64, cap: float) -> float:
    """∫|e| dt over the horizon, counting a diverged (NaN) stretch as |e| = cap."""
    a = np.where(np.isfinite(e), np.minimum(np.abs(e), cap), cap)
    return float(np.sum(0.5 * (a[1:] + a[:-1]) * np.diff(t)))


def mean_ci(values: npt.ArrayLike, seed: int = 0) -> tuple[float, float, float] | None:
    """(mean, lo, hi): the mean of the finite values with a 95 % percentile bootstrap interval."""
    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return None
    if x.size == 1:
        v = float(x[0])
        return v, v, v
    rng = np.random.default_rng([seed, 0xB007])
    means = rng.choice(x, size=(BOOTSTRAP_RESAMPLES, x.size), replace=True).mean(axis=1)
    lo, hi = np.percentile(means, [BAND_LO, BAND_HI])
    return float(x.mean()), float(lo), float(hi)


class Band:
    """Mean and 2.5–97.5 percentile band over runs at each time, over the runs still alive."""

    def __init__(self, traces: F64) -> None:
        """``traces`` is (runs, T) with NaN after a run's divergence."""
        alive = np.isfinite(traces)
        self.alive: npt.NDArray[np.int64] = alive.sum(axis=0)
        safe = np.where(alive, traces, 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            self.mean: F64 = np.where(self.alive > 0, safe.sum(axis=0) / self.alive, np.nan)
        lo = np.full(traces.shape[1], np.nan)
        hi = np.full(traces.shape[1], np.nan)
        for j in np.flatnonzero(self.alive > 0):
            col = traces[alive[:, j], j]
            lo[j], hi[j] = np.percentile(col, [BAND_LO, BAND_HI])
        self.lo: F64 = lo
        self.hi: F64 = hi
        self.runs = int(traces.shape[0])

    @property
    def width(self) -> F64:
        """hi − lo per time."""
        return self.hi - self.lo


def band(traces: F64) -> Band:
    """The Band of a (runs, T) array."""
    return Band(traces)


def band_gap(a: Band, b: Band, slack: int = 0) -> float:
    """Largest gap between two bands (0 where they intersect; inf where runs of one diverged).

    With ``slack`` = w samples, each band is compared against the other's envelope over
    [t − w, t + w]: differences in *when* a sampled-data loop does something, smaller than the
    window, do not count as a gap.
    """
    both = (a.alive == a.runs) & (b.alive == b.runs)
    if not both.all():
        return math.inf

    def envelope(x: Band) -> tuple[F64, F64]:
        """Running min of lo and max of hi over ±slack samples (edges held)."""
        if slack <= 0:
            return x.lo, x.hi
        lo = np.pad(x.lo, slack, mode="edge")
        hi = np.pad(x.hi, slack, mode="edge")
        win = 2 * slack + 1
        view = np.lib.stride_tricks.sliding_window_view
        return view(lo, win).min(axis=1), view(hi, win).max(axis=1)

    a_lo, a_hi = envelope(a)
    b_lo, b_hi = envelope(b)
    gap_ab = np.maximum(0.0, np.maximum(b.lo - a_hi, a_lo - b.hi))
    gap_ba = np.maximum(0.0, np.maximum(a.lo - b_hi, b_lo - a.hi))
    return float(max(np.max(gap_ab), np.max(gap_ba)))

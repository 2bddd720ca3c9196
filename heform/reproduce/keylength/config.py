"""The key-length study's settings: its series, run sizes, constants and scenario."""

from __future__ import annotations

import math
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Final, Literal

import numpy as np
import numpy.typing as npt

from protocol.control.scenario import PAPER_MISMATCHES, Scenario, build_scenario

F64 = npt.NDArray[np.float64]
Implementation = Literal["project", "python"]
Family = Literal["paper", "fast"]

INITIAL_SIDE: Final[float] = 1.0
TRACE_EDGE: Final[int] = 0  # edge 1→2: agent 1's distance to agent 2
PAPER_NS: Final[tuple[int, ...]] = (30, 60, 90, 120)
EXT_NS: Final[tuple[int, ...]] = (256, 512, 1024)
VALUES_PRESET: Final[str] = "fast@N10"
# Long enough for the delay-free loop to settle (≈ 7.2 s) with margin; the full run uses 20 s.
QUICK_HORIZON: Final[float] = 12.0
FIXED_TIME: Final[float] = 5.0
# Bands are compared with one sampling period of slack in time (Ts / output grid step) and the
# 5 mm settling tolerance in error: a sampled loop's timing is only defined to within Ts.
TS_SAMPLES: Final[int] = 20
TS: Final[float] = 0.1
# Sampled steps are preceded by untimed (but checked) steps: one-off first-use costs.
WARMUP_STEPS: Final[int] = 2
# This project's steps are cheap: at least this many are sampled per point, even in --quick.
PROJECT_SAMPLES: Final[int] = 10
# Band CSV resolution (the plot uses the full 5 ms grid).
CSV_DT: Final[float] = 0.02
# Constant delays of the plaintext sweep that locates the loop's delay-stability limit.
SWEEP_TAUS: Final[tuple[float, ...]] = (
    *(round(0.025 * i, 3) for i in range(25)),
    0.6,
    0.8,
    1.0,
    1.5,
    2.0,
    3.0,
    5.0,
    10.0,
)


@dataclass(frozen=True)
class Series:
    """One implementation with one parameter family over some key lengths."""

    key: str
    implementation: Implementation
    ns: tuple[int, ...]
    label: str
    fast_from: int = 256  # N from which the fast preset replaces paper-N

    def preset(self, n: int) -> str:
        """Preset name at key length n."""
        return f"paper-N{n}" if n < self.fast_from else f"fast@N{n}"


@dataclass(frozen=True)
class KeylengthConfig:
    """What to run: series, Monte Carlo size, live runs, samples, horizon."""

    series: tuple[Series, ...]
    runs: int
    live_runs: int
    samples: int  # side-by-side (fast + reference) steps per paper N
    ext_samples: dict[int, int] = field(default_factory=dict)  # reference steps per ext N
    horizon: float = 20.0
    seed: int = 0
    workers: int = 2
    values_preset: str = VALUES_PRESET
    fixed_time: float = FIXED_TIME
    quick: bool = False


def _series(paper_ns: Sequence[int], ext_ns: Sequence[int]) -> tuple[Series, ...]:
    """The three series over the given key lengths."""
    pn, en = tuple(paper_ns), tuple(ext_ns)
    return (
        Series("project-paper", "project", pn + en, "this project, paper-N (N ≥ 256: fast)"),
        Series("python-paper", "python", pn + en, "pure-Python ints, paper-N (N ≥ 256: fast)"),
        Series("project-fast", "project", pn, "this project, fast preset", fast_from=0),
    )


def full_config(runs: int | None = None, seed: int = 0, workers: int = 2) -> KeylengthConfig:
    """The paper's study: N = 30…120 and 256…1024, 50 runs each."""
    return KeylengthConfig(
        series=_series(PAPER_NS, EXT_NS),
        runs=runs or 50,
        live_runs=1,
        samples=8,
        ext_samples={256: 2, 512: 1, 1024: 0},
        seed=seed,
        workers=workers,
    )


def quick_config(runs: int | None = None, seed: int = 0, workers: int = 2) -> KeylengthConfig:
    """CI-sized: N = 30 and 120, a few runs, τ from sampled real steps, a 12 s horizon."""
    return KeylengthConfig(
        series=_series((30, 120), ()),
        runs=runs or 5,
        live_runs=0,
        samples=2,
        horizon=QUICK_HORIZON,
        seed=seed,
        workers=workers,
        quick=True,
    )


def keylength_scenario() -> Scenario:
    """Equilateral triangle of side 1.0 m, d* = 0.8 m, the paper's mismatch on agent 1."""
    h = INITIAL_SIDE * math.sqrt(3.0) / 2.0
    p0 = np.array([[0.0, 2.0 * h / 3.0], [-0.5, -h / 3.0], [0.5, -h / 3.0]]) * 1.0
    return build_scenario("triangle", PAPER_MISMATCHES, initial_positions=p0)


def stable_seed(*parts: object) -> int:
    """A stable 32-bit seed from labelled parts (hash() is salted per process)."""
    return zlib.crc32("/".join(str(p) for p in parts).encode())

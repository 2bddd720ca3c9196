"""The paper's robustness study (Fig. "effect of key length N"): Monte Carlo over N with delays.

Scenario: the triangle with all sides 1.0 m at t = 0, d* = 0.8 m, agent 1 carrying μ = 0.1 on
both of its edges (``build_scenario`` with the paper's mismatch spec); the trace is agent 1's
distance error to agent 2, ‖z_12‖ − 0.8 (head side). The loop is the delay model of
:mod:`heform.reproduce.asyncsim`: the step time τ of each agent step delays its velocity update.

Series (implementation × parameters):

* this project's cryptosystem (``Context``) with the paper's parameters ``paper-N`` for N ≤ 120
  and the ``fast`` preset for N ≥ 256; and with the ``fast`` preset at every N;
* the pure-Python integers (``Reference``, :mod:`heform.reproduce.reference_step`), same
  parameters as the first.

Where τ comes from. Live runs: every agent step is a real encrypted step at that N, and its
measured time is its τ. Replay runs: the values are real encrypted steps too, on the cheapest
exact preset (``fast@N10``: decryption is exact at every N, so the decrypted integers — hence
u — do not depend on N; the agents check every decryption against the exact product), and τ is
resampled (seeded) from the measured times of that implementation at that N: from the live runs
for this project (or, without live runs, from sampled real steps), from sampled whole pure-Python
steps for the reference (too slow to run on every step), extrapolated where even one sample would
not fit. Every run has fresh keys.
"""

from __future__ import annotations

import math
import os
import zlib
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Final, Literal

import numpy as np
import numpy.typing as npt

from heform.reproduce.asyncsim import (
    DIVERGED_ERROR,
    AsyncConfig,
    AsyncTrace,
    ConstantDelayStepper,
    EncryptedStepper,
    ReplayStepper,
    simulate,
)
from heform.reproduce.common import Progress, load_average, pyplot, quiet, write_csv, write_json
from heform.reproduce.stats import (
    SETTLE_ABS,
    SETTLE_REL,
    Band,
    band_gap,
    integrated_abs_error,
    mean_ci,
    peak_overshoot,
    settling_time,
)
from protocol.control.law import AgentMeasurement
from protocol.control.scenario import PAPER_MISMATCHES, Scenario, build_scenario

__all__ = [
    "KeylengthConfig",
    "Series",
    "full_config",
    "keylength_scenario",
    "quick_config",
    "run_keylength",
]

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


def _seed(*parts: object) -> int:
    """A stable 32-bit seed from labelled parts (hash() is salted per process)."""
    return zlib.crc32("/".join(str(p) for p in parts).encode())


# -- measurements ----------------------------------------------------------------------------


def _sample_measurements(scenario: Scenario, k: int) -> list[list[AgentMeasurement]]:
    """Agents' measurements along the first k steps of the plaintext loop (realistic inputs)."""
    from sim.kinematic import KinematicWorld
    from sim.runner import PlainController

    world = KinematicWorld(
        scenario.graph, scenario.positions0, scenario.initial_orientations, scenario.gains.ts
    )
    ctrl = PlainController(scenario)
    out = []
    for t in range(k):
        m = world.measure()
        out.append(m)
        world.apply(ctrl.step(t, m))
    return out


def _fast_agents(scenario: Scenario, preset: str, seed: int) -> list[Any]:
    """Fresh EncryptedAgents (new keys) for every agent."""
    from agent_client.encrypted import EncryptedAgent
    from protocol.crypto.params import get_preset
    from protocol.crypto.rng import CryptoRng

    params = get_preset(preset)
    return [
        EncryptedAgent(
            scenario.agent_law(i),
            params,
            rng=CryptoRng.from_seed(_seed(seed, preset, i)),
            estimator=scenario.estimator,
        )
        for i in range(scenario.graph.n_agents)
    ]


def _sample_fast(scenario: Scenario, preset: str, ms: list[list[AgentMeasurement]]) -> list[float]:
    """Measured times of real fast-path steps of agent 1 on the given measurements."""
    from agent_client.encrypted import EncryptedAgent
    from protocol.crypto.params import get_preset
    from protocol.crypto.rng import CryptoRng

    agent = EncryptedAgent(
        scenario.agent_law(0), get_preset(preset), rng=CryptoRng.from_seed(_seed("sample", preset))
    )
    stepper = EncryptedStepper(agent)
    # Warm-up: evaluation keys are packed on first use, and the first steps' buffers are new
    # pages (≈ 2× a steady step at paper-N120).
    for m in ms[:WARMUP_STEPS]:
        stepper.step(m[0])
    return [stepper.step(m[0])[1] for m in ms[WARMUP_STEPS:]]


@dataclass
class RunRecord:
    """One Monte Carlo run: the trace of e_12 and what it cost."""

    series: str
    n: int
    run: int
    kind: Literal["live", "replay"]
    error: F64
    diverged_at: float | None
    failure: str | None
    steps: int
    tau_median: float
    wall_seconds: float
    taus: list[float] = field(default_factory=list)


def _record(
    series: str, n: int, run: int, kind: Literal["live", "replay"], tr: AsyncTrace
) -> RunRecord:
    """Keep the traced edge and the run's costs."""
    taus = tr.taus
    return RunRecord(
        series,
        n,
        run,
        kind,
        tr.errors[:, TRACE_EDGE].copy(),
        tr.diverged_at,
        tr.failure,
        len(taus),
        float(np.median(taus)) if taus else math.nan,
        tr.wall_seconds,
        taus,
    )


def _live_run(series: Series, n: int, run: int, cfg: KeylengthConfig) -> RunRecord:
    """Every step a real encrypted step at N, τ its measured time."""
    scenario = keylength_scenario()
    agents = _fast_agents(scenario, series.preset(n), _seed(cfg.seed, series.key, n, run))
    tr = simulate(scenario, [EncryptedStepper(a) for a in agents], AsyncConfig(cfg.horizon))
    return _record(series.key, n, run, "live", tr)


@dataclass(frozen=True)
class ReplayTask:
    """A replay run as sent to a worker process."""

    series: str
    n: int
    run: int
    taus: tuple[float, ...]
    seed: int
    horizon: float
    values_preset: str


def _replay_run(task: ReplayTask) -> RunRecord:
    """Values from real encrypted steps on the values preset, τ resampled from measurements."""
    quiet()
    scenario = keylength_scenario()
    agents = _fast_agents(scenario, task.values_preset, task.seed)
    rng = np.random.default_rng([task.seed, 0x7A0])
    steppers = [ReplayStepper(EncryptedStepper(a), task.taus, rng) for a in agents]
    tr = simulate(scenario, steppers, AsyncConfig(task.horizon))
    rec = _record(task.series, task.n, task.run, "replay", tr)
    rec.taus = []  # replayed, not measured: the pool is reported once per point
    return rec


# -- the experiment ----------------------------------------------------------------------------


@dataclass
class Point:
    """Everything measured for one (series, N)."""

    series: Series
    n: int
    taus: list[float] = field(default_factory=list)
    tau_source: str = ""
    agree: tuple[int, int] | None = None  # (agreeing, checked) side-by-side steps
    runs: list[RunRecord] = field(default_factory=list)

    @property
    def preset(self) -> str:
        """Preset name at this N."""
        return self.series.preset(self.n)


def _extrapolate(points: list[Point], n: int) -> tuple[float, str]:
    """Pure-Python step time at n from a power law through the measured reference points."""
    xs = [(p.n, float(np.median(p.taus))) for p in points if p.taus and p.n != n]
    big = [x for x in xs if x[0] >= 256] or xs
    pts = big if len(big) >= 2 else xs
    ln = np.log([x[0] for x in pts])
    lt = np.log([x[1] for x in pts])
    slope, icpt = np.polyfit(ln, lt, 1)
    tau = float(math.exp(icpt + slope * math.log(n)))
    used = ", ".join(str(x[0]) for x in pts)
    return tau, f"extrapolated: τ ∝ N^{slope:.2f} through measured N = {used}"


def _measure_points(cfg: KeylengthConfig, bar: Progress) -> list[Point]:
    """Phase 1, sequential (timings must not compete with each other): samples and live runs."""
    scenario = keylength_scenario()
    points = [Point(s, n) for s in cfg.series for n in s.ns]
    k_max = max([cfg.samples, PROJECT_SAMPLES, *cfg.ext_samples.values()])
    ms = _sample_measurements(scenario, k_max + WARMUP_STEPS)
    law = scenario.agent_law(0)
    from heform.reproduce.reference_step import side_by_side
    from protocol.crypto.params import get_preset

    # Side by side on the paper-N (and fast ext) parameters: agreement + both implementations' τ.
    for p in points:
        if p.series.key != "python-paper":
            continue
        k = cfg.samples if p.n < p.series.fast_from else cfg.ext_samples.get(p.n, 0)
        if k > 0:
            agent1 = [m[0] for m in ms[: k + WARMUP_STEPS]]
            sbs = side_by_side(law, get_preset(p.preset), agent1, cfg.seed, WARMUP_STEPS)
            p.taus, p.agree = sbs.reference_seconds, (sbs.agree, sbs.checked)
            p.tau_source = f"{k} sampled whole pure-Python steps"
            # This project's τ is sampled on its own below: interleaved with the reference's
            # millions of Python ints, its steps measured up to 2× slower than they run alone.
        bar.advance(1, f"sampled {p.preset}")
    refs = [p for p in points if p.series.key == "python-paper"]
    for p in refs:
        if not p.taus:
            tau, how = _extrapolate(refs, p.n)
            p.taus, p.tau_source = [tau], how
    for p in points:
        if p.series.implementation != "project":
            continue
        if cfg.live_runs > 0:
            for r in range(cfg.live_runs):
                rec = _live_run(p.series, p.n, r, cfg)
                p.runs.append(rec)
                p.taus.extend(rec.taus)
                bar.advance(1, f"live {p.preset} run {r + 1}")
            p.tau_source = f"every step of {cfg.live_runs} live run(s) ({len(p.taus)} steps)"
        else:
            if not p.taus:
                k = max(cfg.samples, PROJECT_SAMPLES)
                p.taus = _sample_fast(scenario, p.preset, ms[: k + WARMUP_STEPS])
                p.tau_source = f"{k} sampled real steps"
            bar.advance(1, f"sampled {p.preset}")
    return points


def _replay_points(points: list[Point], cfg: KeylengthConfig, bar: Progress) -> None:
    """Phase 2, parallel (τ is replayed, so workers cannot disturb it): the remaining runs."""
    tasks = [
        ReplayTask(
            p.series.key,
            p.n,
            r,
            tuple(p.taus),
            _seed(cfg.seed, p.series.key, p.n, r),
            cfg.horizon,
            cfg.values_preset,
        )
        for p in points
        for r in range(len(p.runs), cfg.runs)
    ]
    by = {(p.series.key, p.n): p for p in points}
    run_task: Callable[[ReplayTask], RunRecord] = _replay_run
    if cfg.workers <= 1 or len(tasks) < 2:
        for t in tasks:
            rec = run_task(t)
            by[(rec.series, rec.n)].runs.append(rec)
            bar.advance(1, f"replay {rec.series} N={rec.n}")
        return
    # Forked workers: no re-import of the caller's main module (scripts need no __main__
    # guard), and the values preset's matrices are too small for BLAS threading to matter.
    ctx = get_context("fork" if os.name == "posix" else "spawn")
    with ProcessPoolExecutor(max_workers=cfg.workers, mp_context=ctx) as pool:
        for rec in pool.map(run_task, tasks, chunksize=1):
            by[(rec.series, rec.n)].runs.append(rec)
            bar.advance(1, f"replay {rec.series} N={rec.n}")


def _metrics(t: F64, rec: RunRecord, fixed_time: float) -> dict[str, float]:
    """Per-run transient metrics."""
    e = rec.error
    j = int(np.searchsorted(t, fixed_time))
    return {
        "settling_time": settling_time(t, e),
        "overshoot": peak_overshoot(e),
        "iae": integrated_abs_error(t, e, DIVERGED_ERROR),
        "abs_error_at_fixed_time": abs(float(e[j])) if np.isfinite(e[j]) else math.inf,
        "rise_time": rise_time(t, e),
    }


def rise_time(t: F64, e: F64) -> float:
    """First time |e| ≤ |e(0)|/2 (inf if never): when the first commands have acted.

    Unlike settling time or IAE it orders runs by delay even when they all end up diverging.
    """
    hit = np.flatnonzero(np.abs(e) <= 0.5 * abs(float(e[0])))
    return float(t[hit[0]]) if hit.size else math.inf


def _motionless(e: F64) -> bool:
    """The traced error never changed: no command took effect within the horizon."""
    finite = e[np.isfinite(e)]
    return finite.size == e.size and float(np.ptp(finite)) < 1e-12


def _ci(values: Sequence[float], seed: int) -> dict[str, float | None]:
    """{mean, lo, hi} of the finite values (None when there are none)."""
    r = mean_ci(values, seed)
    if r is None:
        return {"mean": None, "lo": None, "hi": None}
    return {"mean": r[0], "lo": r[1], "hi": r[2]}


def _summarize(p: Point, t: F64, cfg: KeylengthConfig) -> dict[str, Any]:
    """JSON summary of one (series, N)."""
    ms = [_metrics(t, r, cfg.fixed_time) for r in p.runs]
    st = [m["settling_time"] for m in ms]
    settled = [x for x in st if math.isfinite(x)]
    diverged = [r.diverged_at for r in p.runs if r.diverged_at is not None]
    taus = np.asarray(p.taus, dtype=float)
    live = [m for m, r in zip(ms, p.runs, strict=True) if r.kind == "live"]
    out: dict[str, Any] = {
        "implementation": p.series.implementation,
        "preset": p.preset,
        "N": p.n,
        "runs": len(p.runs),
        "live_runs": len(live),
        "tau_source": p.tau_source,
        "tau_median_s": float(np.median(taus)),
        "tau_p2_5_s": float(np.percentile(taus, 2.5)),
        "tau_p97_5_s": float(np.percentile(taus, 97.5)),
        "tau_samples": len(taus),
        "settled_fraction": len(settled) / len(st) if st else None,
        "diverged_fraction": len(diverged) / len(p.runs) if p.runs else None,
        "divergence_time_median_s": float(np.median(diverged)) if diverged else None,
        "settling_time_s": _ci(settled, cfg.seed),
        "peak_overshoot_m": _ci([m["overshoot"] for m in ms], cfg.seed),
        "peak_overshoot_max_m": max((m["overshoot"] for m in ms), default=None),
        "iae_m_s": _ci([m["iae"] for m in ms], cfg.seed),
        "abs_error_at_fixed_time_m": _ci([m["abs_error_at_fixed_time"] for m in ms], cfg.seed),
        "rise_time_s": _ci([m["rise_time"] for m in ms], cfg.seed),
        "rise_time_unreached_runs": sum(1 for m in ms if not math.isfinite(m["rise_time"])),
        "diverged_runs_at_fixed_time": sum(
            1 for m in ms if not math.isfinite(m["abs_error_at_fixed_time"])
        ),
        # τ longer than the horizon: no result ever arrived, the agents never moved.
        "runs_without_a_command": sum(1 for r in p.runs if _motionless(r.error)),
    }
    if p.agree is not None:
        out["integers_agree_with_fast_path"] = f"{p.agree[0]}/{p.agree[1]}"
    if live:
        out["live_settling_time_s"] = [m["settling_time"] for m in live]
        out["live_peak_overshoot_m"] = [m["overshoot"] for m in live]
    return out


def _sweep(cfg: KeylengthConfig) -> list[dict[str, float | None]]:
    """Plaintext law with constant τ: settling time, overshoot, divergence against τ."""
    scenario = keylength_scenario()
    out = []
    for tau in SWEEP_TAUS:
        steppers = [ConstantDelayStepper(scenario, i, tau) for i in range(scenario.graph.n_agents)]
        tr = simulate(scenario, steppers, AsyncConfig(cfg.horizon))
        e = tr.errors[:, TRACE_EDGE]
        out.append(
            {
                "tau_s": tau,
                "settling_time_s": settling_time(tr.times, e),
                "peak_overshoot_m": peak_overshoot(e),
                "diverged_at_s": tr.diverged_at,
            }
        )
    return out


def _tau_limit(sweep: list[dict[str, float | None]]) -> float:
    """Smallest swept τ at which the loop diverges or does not settle within the horizon."""
    for row in sweep:
        st = row["settling_time_s"]
        if row["diverged_at_s"] is not None or st is None or not math.isfinite(st):
            return float(row["tau_s"] or 0.0)
    return math.inf


def run_keylength(cfg: KeylengthConfig, out_dir: Path) -> dict[str, Any]:
    """Measure, replay, summarize, plot; write CSVs, keylength.json and keylength.png."""
    quiet()
    load_before = load_average()
    n_points = sum(len(s.ns) for s in cfg.series)
    live_units = sum(
        len(s.ns) * (cfg.live_runs or 1) for s in cfg.series if s.implementation == "project"
    )
    ref_units = sum(len(s.ns) for s in cfg.series if s.key == "python-paper")
    replay_units = n_points * cfg.runs - sum(
        len(s.ns) * cfg.live_runs for s in cfg.series if s.implementation == "project"
    )
    bar = Progress(live_units + ref_units + replay_units, "keylength")
    points = _measure_points(cfg, bar)
    load_measured = load_average()
    _replay_points(points, cfg, bar)
    bar.close(f"{n_points} points × {cfg.runs} runs")
    t = np.arange(0.0, cfg.horizon + 0.5 * AsyncConfig().dt, AsyncConfig().dt)
    sweep = _sweep(cfg)
    summary_points = {f"{p.series.key}/N{p.n}": _summarize(p, t, cfg) for p in points}
    bands = {(p.series.key, p.n): Band(np.stack([r.error for r in p.runs])) for p in points}
    comparisons = _comparisons(points, bands, summary_points, cfg.horizon)
    summary: dict[str, Any] = {
        "figure": "keylength",
        "quick": cfg.quick,
        "scenario": {
            "initial_side_m": INITIAL_SIDE,
            "d_star_m": 0.8,
            "mismatch": list(PAPER_MISMATCHES),
            "traced": "agent 1 to agent 2: ‖z_12‖ − d_12^head",
            "initial_error_m": float(points[0].runs[0].error[0]),
        },
        "horizon_s": cfg.horizon,
        "ts_s": TS,
        "runs_per_point": cfg.runs,
        "live_runs_per_project_point": cfg.live_runs,
        "values": f"real encrypted steps; replay runs on {cfg.values_preset} (exact decryption)",
        "settling_definition": (
            f"first time after which |e| stays below max({SETTLE_REL:.0%} of |e(0)|, "
            f"{SETTLE_ABS * 1000:.0f} mm) until the horizon; a run that diverges "
            f"(|e| > {DIVERGED_ERROR} m) or is still outside at the horizon has not settled"
        ),
        "intervals": "95 % percentile bootstrap of the mean over runs; bands are the 2.5–97.5 "
        "percentiles over runs at each time",
        "fixed_time_s": cfg.fixed_time,
        "lag_definition": (
            "lags: the rise time (first |e| ≤ |e(0)|/2) interval starts more than Ts after the "
            "other's ends, or the IAE interval lies above the other's by more than 5 mm × horizon"
        ),
        "overlap_definition": (
            "two bands overlap when, at every time, each lies within 5 mm of the other's "
            "envelope over ±Ts; band_gap_m is the same without the time slack"
        ),
        "delay_limit_tau_s": _tau_limit(sweep),
        "points": summary_points,
        "comparisons": comparisons,
        "load_average": {
            "start": load_before,
            "after_measurements": load_measured,
            "end": load_average(),
        },
    }
    _write_csvs(out_dir, points, t, sweep, summary_points)
    _plot(out_dir / "keylength.png", points, bands, t, sweep, summary, cfg)
    write_json(out_dir / "keylength.json", summary)
    return summary


def _comparisons(
    points: list[Point], bands: dict[tuple[str, int], Band], summ: dict[str, Any], horizon: float
) -> dict[str, Any]:
    """Each point against the smallest N of its series: band gap, and whether it lags.

    It lags when its first commands act more than one Ts later (rise-time intervals), or when
    its integrated |error| exceeds the other's by more than 5 mm held over the whole horizon
    (IAE intervals): differences below the loop's time and error resolution do not count.
    """
    out: dict[str, Any] = {}
    first: dict[str, Point] = {}
    for p in points:
        first.setdefault(p.series.key, p)
    for p in points:
        f = first[p.series.key]
        if p is f:
            continue
        a, b = summ[f"{f.series.key}/N{f.n}"], summ[f"{p.series.key}/N{p.n}"]
        ba, bb = bands[(f.series.key, f.n)], bands[(p.series.key, p.n)]
        gap = band_gap(ba, bb)
        gap_ts = band_gap(ba, bb, slack=TS_SAMPLES)
        out[f"{p.series.key}/N{p.n}_vs_N{f.n}"] = {
            "band_gap_m": gap,
            "band_gap_within_one_ts_m": gap_ts,
            "bands_overlap": gap_ts <= SETTLE_ABS,
            "iae_lag_m_s": (b["iae_m_s"]["mean"] or 0.0) - (a["iae_m_s"]["mean"] or 0.0),
            "rise_lag_s": _rise_lag(a, b),
            "lags": _rise_lag(a, b) > TS
            or (b["iae_m_s"]["lo"] or 0.0) - (a["iae_m_s"]["hi"] or 0.0) > SETTLE_ABS * horizon,
        }
    return out


def _rise_lag(a: dict[str, Any], b: dict[str, Any]) -> float:
    """How much later b's rise-time interval starts than a's ends (≤ 0: no clear lag)."""
    ra, rb = a["rise_time_s"], b["rise_time_s"]
    if a["rise_time_unreached_runs"] == a["runs"]:
        return -math.inf
    if b["rise_time_unreached_runs"] == b["runs"]:
        return math.inf
    return float(rb["lo"]) - float(ra["hi"])


def _write_csvs(
    out: Path, points: list[Point], t: F64, sweep: list[dict[str, Any]], summ: dict[str, Any]
) -> None:
    """keylength_runs.csv, keylength_bands.csv, keylength_taus.csv, keylength_sweep.csv."""
    rows = []
    for p in points:
        for r in p.runs:
            m = _metrics(t, r, FIXED_TIME)
            rows.append(
                [
                    p.series.key,
                    p.series.implementation,
                    p.preset,
                    p.n,
                    r.run,
                    r.kind,
                    m["settling_time"],
                    m["overshoot"],
                    m["iae"],
                    m["abs_error_at_fixed_time"],
                    m["rise_time"],
                    r.diverged_at,
                    r.steps,
                    r.tau_median,
                    round(r.wall_seconds, 3),
                ]
            )
    write_csv(
        out / "keylength_runs.csv",
        [
            "series",
            "implementation",
            "preset",
            "N",
            "run",
            "kind",
            "settling_time_s",
            "peak_overshoot_m",
            "iae_m_s",
            "abs_error_at_fixed_time_m",
            "rise_time_s",
            "diverged_at_s",
            "steps",
            "tau_median_s",
            "wall_s",
        ],
        rows,
    )
    stride = max(1, round(CSV_DT / (t[1] - t[0])))
    brow = []
    for p in points:
        b = Band(np.stack([r.error for r in p.runs]))
        for j in range(0, len(t), stride):
            brow.append(
                [
                    p.series.key,
                    p.n,
                    round(float(t[j]), 4),
                    b.mean[j],
                    b.lo[j],
                    b.hi[j],
                    int(b.alive[j]),
                ]
            )
    write_csv(
        out / "keylength_bands.csv",
        ["series", "N", "t_s", "mean_m", "p2_5_m", "p97_5_m", "runs_alive"],
        brow,
    )
    write_csv(
        out / "keylength_taus.csv",
        ["series", "preset", "N", "source", "tau_s"],
        [[p.series.key, p.preset, p.n, p.tau_source, x] for p in points for x in p.taus],
    )
    write_csv(
        out / "keylength_sweep.csv",
        ["tau_s", "settling_time_s", "peak_overshoot_m", "diverged_at_s"],
        [
            [r["tau_s"], r["settling_time_s"], r["peak_overshoot_m"], r["diverged_at_s"]]
            for r in sweep
        ],
    )


def _colour(n: int) -> Any:
    """One colour per key length across all panels."""
    plt = pyplot()
    order = (10, 30, 60, 90, 120, 256, 512, 1024)
    idx = order.index(n) if n in order else 0
    return plt.get_cmap("viridis")(idx / (len(order) - 1))


def _band_panel(
    ax: Any,
    pts: list[Point],
    bands: dict[tuple[str, int], Band],
    t: F64,
    summ: dict[str, Any],
    title: str,
) -> None:
    """Mean and 2.5–97.5 % band per N; the band ends where runs start to diverge."""
    for p in pts:
        b = bands[(p.series.key, p.n)]
        s = summ[f"{p.series.key}/N{p.n}"]
        full = b.alive == b.runs
        c = _colour(p.n)
        div = s["diverged_fraction"] or 0.0
        family = "fast" if p.preset.startswith("fast") else "paper"
        lab = f"N={p.n} ({family}), τ≈{_fmt_s(s['tau_median_s'])}"
        if div > 0:
            lab += f", {round(div * len(p.runs))}/{len(p.runs)} diverged"
        if s["runs_without_a_command"] == len(p.runs):
            lab += ": no command within the horizon"
        if "extrapolated" in p.tau_source:
            lab = lab.replace("τ≈", "τ≈(extrapolated) ")
        ax.plot(t[full], b.mean[full], color=c, lw=1.4, label=lab)
        ax.fill_between(t[full], b.lo[full], b.hi[full], color=c, alpha=0.25, lw=0)
        if not full.all():
            j = int(np.argmin(full))
            ax.plot(t[j], b.mean[j - 1] if j else 0.0, marker="x", color=c, ms=8)
    ax.axhline(0.0, color="k", lw=0.6)
    ax.axhspan(-SETTLE_ABS, SETTLE_ABS, color="0.85", lw=0, zorder=0)
    ax.set_ylim(-0.5, 0.5)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("‖z₁₂‖ − 0.8 [m]")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=6.5, loc="upper right")


def _fmt_s(x: float) -> str:
    """Seconds with a sensible unit."""
    return f"{x * 1000:.0f} ms" if x < 1 else f"{x:.1f} s"


def _plot(
    path: Path,
    points: list[Point],
    bands: dict[tuple[str, int], Band],
    t: F64,
    sweep: list[dict[str, Any]],
    summary: dict[str, Any],
    cfg: KeylengthConfig,
) -> None:
    """2×3 figure: three band panels, settling time and overshoot vs N, settling vs τ."""
    plt = pyplot()
    summ = summary["points"]
    fig, axes = plt.subplots(2, 3, figsize=(17, 10))
    groups = [
        (
            "project-paper",
            "(a) this project's cryptosystem — paper-N (N ≥ 256: fast preset)\n"
            "τ measured on every step of the live runs"
            if cfg.live_runs
            else "(a) this project's cryptosystem — paper-N\nτ replayed from sampled real steps",
        ),
        (
            "python-paper",
            "(b) pure-Python integers (the paper's style) — same parameters\n"
            "τ replayed from measured whole pure-Python steps; values from the fast path",
        ),
        ("project-fast", "(c) this project's cryptosystem — fast preset at the same N"),
    ]
    for ax, (key, title) in zip(axes[0], groups, strict=True):
        _band_panel(ax, [p for p in points if p.series.key == key], bands, t, summ, title)
    markers = {"project-paper": "o", "python-paper": "s", "project-fast": "^"}
    ax_st, ax_os, ax_tau = axes[1]
    for idx, s in enumerate(cfg.series):
        rows = [summ[f"{s.key}/N{n}"] for n in s.ns]
        # A small per-series shift along log N keeps coinciding markers apart.
        ns = np.array(s.ns, dtype=float) * 1.04 ** (idx - 1)
        st = [r["settling_time_s"] for r in rows]
        mean = np.array([x["mean"] if x["mean"] is not None else np.nan for x in st])
        lo = np.array([x["lo"] if x["lo"] is not None else np.nan for x in st])
        hi = np.array([x["hi"] if x["hi"] is not None else np.nan for x in st])
        frac = [r["settled_fraction"] for r in rows]
        line = ax_st.errorbar(
            ns, mean, yerr=[mean - lo, hi - mean], marker=markers[s.key], capsize=3, label=s.label
        )
        colour = line[0].get_color()
        for x, f, m in zip(ns, frac, mean, strict=True):
            if f is not None and f < 1:
                # No run (or only some) settled within the horizon: mark it above the horizon.
                y = m if np.isfinite(m) else cfg.horizon * 1.04
                if not np.isfinite(m):
                    ax_st.plot([x], [y], marker=markers[s.key], mfc="none", color=colour)
                ax_st.annotate(
                    f"{f:.0%}",
                    (x, y),
                    fontsize=6,
                    xytext=(3, 3),
                    textcoords="offset points",
                    color=colour,
                )
        # Points whose agents never received a command have no transient to overshoot.
        os_ = [
            r["peak_overshoot_m"]
            if r["runs_without_a_command"] < r["runs"]
            else {"mean": None, "lo": None, "hi": None}
            for r in rows
        ]
        om = np.array([x["mean"] for x in os_], dtype=float)
        olo = np.array([x["lo"] for x in os_], dtype=float)
        ohi = np.array([x["hi"] for x in os_], dtype=float)
        ax_os.errorbar(
            ns, om, yerr=[om - olo, ohi - om], marker=markers[s.key], capsize=3, label=s.label
        )
        taus = np.array([r["tau_median_s"] for r in rows])
        ax_tau.scatter(
            taus,
            np.where(np.isfinite(mean), mean, cfg.horizon * 1.05),
            marker=markers[s.key],
            label=s.label,
            zorder=3,
        )
    ax_st.axhline(cfg.horizon, color="0.5", ls=":", lw=0.8)
    all_ns = sorted({n for ser in cfg.series for n in ser.ns})
    for ax in (ax_st, ax_os):
        ax.set_xscale("log")
        ax.set_xticks(all_ns, [str(n) for n in all_ns])
        ax.minorticks_off()
    ax_st.set_xlabel("key length N")
    ax_st.set_ylabel("settling time [s] (mean of settled runs, 95 % CI)")
    ax_st.set_title(
        "(d) settling time vs N (dotted: horizon; open: none settled; % = settled runs)",
        fontsize=9,
    )
    ax_st.legend(fontsize=7)
    ax_os.set_xlabel("key length N")
    ax_os.set_ylabel("peak overshoot [m] (mean, 95 % CI)")
    ax_os.set_title(
        "(e) peak overshoot vs N (runs stopped at |e| > 1 m; none where no command arrived)",
        fontsize=9,
    )
    ax_os.legend(fontsize=7)
    sx = np.array([r["tau_s"] for r in sweep])
    sy = np.array(
        [r["settling_time_s"] if r["settling_time_s"] is not None else np.inf for r in sweep],
        dtype=float,
    )
    ok = np.isfinite(sy) & (sx > 0)
    ax_tau.plot(sx[ok], sy[ok], color="k", lw=1, label="plaintext law, constant τ")
    lim = summary["delay_limit_tau_s"]
    if math.isfinite(lim):
        ax_tau.axvline(lim, color="r", ls="--", lw=0.8, label=f"unsettled from τ ≈ {lim:.2f} s")
    ax_tau.axvline(0.1, color="0.5", ls=":", lw=0.8, label="Ts = 0.1 s")
    ax_tau.set_xscale("log")
    ax_tau.set_xlabel("median step time τ [s]")
    ax_tau.set_ylabel("settling time [s] (unsettled: above the horizon)")
    ax_tau.set_title("(f) the delay explains it: settling time vs τ", fontsize=9)
    ax_tau.legend(fontsize=7)
    fig.suptitle(
        f"Effect of key length N on agent 1's distance error to agent 2 — {cfg.runs} runs per N, "
        f"bands 2.5–97.5 % over runs; every run's values are real encrypted computation "
        f"(replay runs on {cfg.values_preset}, exact), τ = measured step time (see panels)",
        fontsize=10,
    )
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)

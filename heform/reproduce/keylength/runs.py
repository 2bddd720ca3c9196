"""The key-length study's measurements and Monte Carlo runs: sampled τ, live runs, replay runs.

Phase 1 (sequential, so timings do not compete) samples step times and does the live runs;
phase 2 (parallel: τ is replayed, so workers cannot disturb it) does the remaining runs.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from multiprocessing import get_context
from typing import Any, Literal

import numpy as np

from heform.reproduce.asyncsim import (
    AsyncConfig,
    AsyncTrace,
    EncryptedStepper,
    ReplayStepper,
    simulate,
)
from heform.reproduce.common import Progress, quiet
from heform.reproduce.keylength.config import (
    F64,
    PROJECT_SAMPLES,
    TRACE_EDGE,
    WARMUP_STEPS,
    KeylengthConfig,
    Series,
    keylength_scenario,
    stable_seed,
)
from protocol.control.law import AgentMeasurement
from protocol.control.scenario import Scenario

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
            rng=CryptoRng.from_seed(stable_seed(seed, preset, i)),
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
        scenario.agent_law(0),
        get_preset(preset),
        rng=CryptoRng.from_seed(stable_seed("sample", preset)),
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
    agents = _fast_agents(scenario, series.preset(n), stable_seed(cfg.seed, series.key, n, run))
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


def measure_points(cfg: KeylengthConfig, bar: Progress) -> list[Point]:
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


def replay_points(points: list[Point], cfg: KeylengthConfig, bar: Progress) -> None:
    """Phase 2, parallel (τ is replayed, so workers cannot disturb it): the remaining runs."""
    tasks = [
        ReplayTask(
            p.series.key,
            p.n,
            r,
            tuple(p.taus),
            stable_seed(cfg.seed, p.series.key, p.n, r),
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

"""The key-length study's figures of merit: per-run metrics, per-point summaries, comparisons."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from heform.reproduce.asyncsim import DIVERGED_ERROR, AsyncConfig, ConstantDelayStepper, simulate
from heform.reproduce.keylength.config import (
    F64,
    SWEEP_TAUS,
    TRACE_EDGE,
    TS,
    TS_SAMPLES,
    KeylengthConfig,
    keylength_scenario,
)
from heform.reproduce.keylength.runs import Point, RunRecord
from heform.reproduce.stats import (
    SETTLE_ABS,
    Band,
    band_gap,
    integrated_abs_error,
    mean_ci,
    peak_overshoot,
    settling_time,
)


def run_metrics(t: F64, rec: RunRecord, fixed_time: float) -> dict[str, float]:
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


def summarize_point(p: Point, t: F64, cfg: KeylengthConfig) -> dict[str, Any]:
    """JSON summary of one (series, N)."""
    ms = [run_metrics(t, r, cfg.fixed_time) for r in p.runs]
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


def plaintext_sweep(cfg: KeylengthConfig) -> list[dict[str, float | None]]:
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


def delay_limit(sweep: list[dict[str, float | None]]) -> float:
    """Smallest swept τ at which the loop diverges or does not settle within the horizon."""
    for row in sweep:
        st = row["settling_time_s"]
        if row["diverged_at_s"] is not None or st is None or not math.isfinite(st):
            return float(row["tau_s"] or 0.0)
    return math.inf


def compare_to_smallest_n(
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

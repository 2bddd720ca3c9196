"""The key-length study end to end: measure, replay, summarize, write keylength.json and plots."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from heform.reproduce.asyncsim import DIVERGED_ERROR, AsyncConfig
from heform.reproduce.common import Progress, load_average, quiet, write_json
from heform.reproduce.keylength.config import INITIAL_SIDE, TS, KeylengthConfig
from heform.reproduce.keylength.figure import plot_figure
from heform.reproduce.keylength.metrics import (
    compare_to_smallest_n,
    delay_limit,
    plaintext_sweep,
    summarize_point,
)
from heform.reproduce.keylength.runs import measure_points, replay_points
from heform.reproduce.keylength.tables import write_csvs
from heform.reproduce.stats import SETTLE_ABS, SETTLE_REL, Band
from protocol.control.scenario import PAPER_MISMATCHES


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
    points = measure_points(cfg, bar)
    load_measured = load_average()
    replay_points(points, cfg, bar)
    bar.close(f"{n_points} points × {cfg.runs} runs")
    t = np.arange(0.0, cfg.horizon + 0.5 * AsyncConfig().dt, AsyncConfig().dt)
    sweep = plaintext_sweep(cfg)
    summary_points = {f"{p.series.key}/N{p.n}": summarize_point(p, t, cfg) for p in points}
    bands = {(p.series.key, p.n): Band(np.stack([r.error for r in p.runs])) for p in points}
    comparisons = compare_to_smallest_n(points, bands, summary_points, cfg.horizon)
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
        "delay_limit_tau_s": delay_limit(sweep),
        "points": summary_points,
        "comparisons": comparisons,
        "load_average": {
            "start": load_before,
            "after_measurements": load_measured,
            "end": load_average(),
        },
    }
    write_csvs(out_dir, points, t, sweep, summary_points)
    plot_figure(out_dir / "keylength.png", points, bands, t, sweep, summary, cfg)
    write_json(out_dir / "keylength.json", summary)
    return summary

"""The key-length study's CSV files: runs, bands, step times and the plaintext delay sweep."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from heform.reproduce.common import write_csv
from heform.reproduce.keylength.config import CSV_DT, F64, FIXED_TIME
from heform.reproduce.keylength.metrics import run_metrics
from heform.reproduce.keylength.runs import Point
from heform.reproduce.stats import Band


def write_csvs(
    out: Path, points: list[Point], t: F64, sweep: list[dict[str, Any]], summ: dict[str, Any]
) -> None:
    """keylength_runs.csv, keylength_bands.csv, keylength_taus.csv, keylength_sweep.csv."""
    rows = []
    for p in points:
        for r in p.runs:
            m = run_metrics(t, r, FIXED_TIME)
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

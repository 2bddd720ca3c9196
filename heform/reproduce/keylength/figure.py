"""The key-length study's figure: error bands per series, settling and overshoot vs N and τ."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from heform.reproduce.common import pyplot
from heform.reproduce.keylength.config import F64, KeylengthConfig
from heform.reproduce.keylength.runs import Point
from heform.reproduce.stats import SETTLE_ABS, Band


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


def plot_figure(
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

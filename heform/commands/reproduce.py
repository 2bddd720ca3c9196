"""``heform reproduce``: regenerate the paper's figures (section IV) as PNG + CSV + JSON.

* ``convergence`` — μ̂ encrypted vs plaintext and the distance errors, paper scenario, 300 steps,
  kinematic and pymunk worlds, and the live system (``heform up --lockstep``) when available;
* ``keylength`` — the Monte Carlo over key length N with the step time of each implementation
  delaying the velocity updates;
* ``timing`` — run time of Enc, Enc2, Dec and ×_C on one integer against N;
* ``all`` — the three in turn.

``--quick`` is the CI-sized version of each (≤ 3 minutes for all three here).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Final

NAME: Final[str] = "reproduce"
HELP: Final[str] = "Reproduce the paper's figures: convergence, keylength, timing (or all)."

FIGURES: Final[tuple[str, ...]] = ("convergence", "keylength", "timing")
DEFAULT_OUT: Final[str] = "results"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the reproduce flags."""
    parser.add_argument("figure", choices=(*FIGURES, "all"), help="which figure to make")
    parser.add_argument(
        "--out",
        type=Path,
        default=Path(DEFAULT_OUT),
        metavar="DIR",
        help=f"where PNG, CSV and JSON files go (default {DEFAULT_OUT}/)",
    )
    parser.add_argument(
        "--runs",
        type=int,
        default=None,
        metavar="N",
        help="keylength: Monte Carlo runs per N (default 50, quick 5); timing: samples per "
        "point (default 50, quick 5)",
    )
    parser.add_argument("--quick", action="store_true", help="CI-sized run (minutes, not tens)")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="seed (default 0)")
    parser.add_argument(
        "--workers",
        type=int,
        default=min(2, os.cpu_count() or 1),
        metavar="W",
        help="keylength: processes for the replay runs (τ is replayed there, so they cannot "
        "disturb measured times; default min(2, cores))",
    )
    parser.add_argument(
        "--no-live", action="store_true", help="convergence: skip the live system (heform up)"
    )


def _convergence(args: argparse.Namespace) -> dict[str, Any]:
    """Run the convergence figure."""
    from heform.reproduce.convergence import ConvergenceConfig, run_convergence

    cfg = ConvergenceConfig(seed=args.seed, live=not args.no_live, quick=args.quick)
    return run_convergence(cfg, args.out)


def _keylength(args: argparse.Namespace) -> dict[str, Any]:
    """Run the key-length Monte Carlo."""
    from heform.reproduce.keylength import full_config, quick_config, run_keylength

    make = quick_config if args.quick else full_config
    return run_keylength(make(runs=args.runs, seed=args.seed, workers=args.workers), args.out)


def _timing(args: argparse.Namespace) -> dict[str, Any]:
    """Run the operation timings."""
    from heform.reproduce.timing import TimingConfig, quick_timing, run_timing

    cfg = (
        quick_timing(args.runs, args.seed)
        if args.quick
        else TimingConfig(samples=args.runs or 50, seed=args.seed)
    )
    return run_timing(cfg, args.out)


def _print_convergence(s: dict[str, Any]) -> None:
    """Human summary of the convergence figure."""
    for world, w in s["worlds"].items():
        enc, plain = w["mu_hat_final_encrypted"], w["mu_hat_final_plain"]
        mus = ", ".join(f"{k}: {enc[k]:.5f} (plain {plain[k]:.5f})" for k in enc)
        print(f"  {world}: μ̂ final {mus}")
        print(
            f"    max|μ̂_enc − μ̂| = {w['mu_hat_max_abs_diff_enc_vs_plain']:.2e}, "
            f"decrypt errors {w['decrypt_errors']}, step {w['encrypted_step_ms']:.1f} ms"
        )
    live = s["live"]
    if live.get("ok"):
        mu = live.get("mu_hat_final") or {}
        print(
            f"  live (heform up, {live.get('world')}): μ̂ final "
            + ", ".join(f"{k}: {v:.5f}" for k, v in mu.items())
            + f"; {live.get('trace_note')}"
        )
    else:
        print(f"  live: {live.get('note')}")


def _fmt_ci(d: dict[str, Any], unit: str = "") -> str:
    """mean [lo, hi] or '—'."""
    if d.get("mean") is None:
        return "—"
    return f"{d['mean']:.3f}{unit} [{d['lo']:.3f}, {d['hi']:.3f}]"


def _print_keylength(s: dict[str, Any]) -> None:
    """Human summary of the key-length study."""
    print(f"  settling: {s['settling_definition']}")
    print(f"  plaintext delay sweep: unsettled from τ ≈ {s['delay_limit_tau_s']} s")
    print(
        f"  {'series/N':22} {'τ median':>9} {'settled':>8} {'diverged':>9}  "
        f"{'settling time s [95% CI]':26} peak overshoot m [95% CI]"
    )
    for key, p in s["points"].items():
        print(
            f"  {key:22} {p['tau_median_s']:9.3f} {p['settled_fraction']:8.0%} "
            f"{p['diverged_fraction']:9.0%}  {_fmt_ci(p['settling_time_s']):26} "
            f"{_fmt_ci(p['peak_overshoot_m'])}"
        )
    for key, c in s["comparisons"].items():
        print(f"  {key}: bands overlap {c['bands_overlap']}, lags {c['lags']}")


def _print_timing(s: dict[str, Any]) -> None:
    """Human summary of the operation timings (medians in ms)."""
    ns = s["ns"]
    print(
        "  median ms per call; "
        + ("eclib " + s["eclib"]["version"] if s["eclib"]["included"] else "eclib not installed")
    )
    for op in ("Enc", "Enc2", "Dec", "Mult"):
        for impl, ops in s["results"].items():
            row = ops[op]
            cells = []
            for n in ns:
                m = row[f"N{n}"].get("median_s")
                cells.append("skip" if m is None else f"{1000 * m:.3g}")
            print(
                f"  {op:5} {impl:8} "
                + " ".join(f"N{n}={c}" for n, c in zip(ns, cells, strict=True))
            )


def run(args: argparse.Namespace) -> int:
    """Make the requested figure(s); print a summary (or JSON); 0 on success."""
    figures = FIGURES if args.figure == "all" else (args.figure,)
    if args.runs is not None and args.runs < 1:
        print("heform reproduce: --runs must be >= 1", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    makers = {"convergence": _convergence, "keylength": _keylength, "timing": _timing}
    printers = {
        "convergence": _print_convergence,
        "keylength": _print_keylength,
        "timing": _print_timing,
    }
    out: dict[str, Any] = {}
    for fig in figures:
        started = time.monotonic()
        summary = makers[fig](args)
        summary["duration_s"] = round(time.monotonic() - started, 1)
        out[fig] = summary
        if not args.json:
            print(f"{fig}: {args.out / (fig + '.png')} ({summary['duration_s']} s)")
            printers[fig](summary)
    if args.json:
        from heform.reproduce.common import json_safe

        obj = out[figures[0]] if len(figures) == 1 else out
        print(json.dumps(json_safe(obj), sort_keys=True))
    return 0

"""The paper's Fig. "closed loop with and without encryption": μ̂_enc against μ̂, and e(t).

The paper's triangle (agent 1 0.9 m from both neighbours, d* = 0.8 m, agent 1 carrying μ = 0.1
on both of its edges), 300 steps of Ts = 0.1 s, ``paper`` preset (N = 10, p = 10^13, e ≤ 100),
estimator state evolving in ciphertext. In process in the kinematic and the pymunk world, and —
when ``heform up`` exists — from the live system in lockstep (its ``--json`` gives final values,
drawn as markers at the end of the run unless a per-step trace is offered).
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from heform.reproduce.common import Progress, pyplot, quiet, write_csv, write_json
from heform.reproduce.stats import SETTLE_ABS, settling_time

__all__ = ["ConvergenceConfig", "find_trace", "run_convergence"]

F64 = npt.NDArray[np.float64]

WORLDS: Final[tuple[str, ...]] = ("kinematic", "pymunk")
LIVE_MODULE: Final[str] = "heform.commands.up"
LIVE_WORLD: Final[str] = "pymunk"  # heform up's default world; its markers go on that column
LIVE_TIMEOUT_S: Final[float] = 900.0
HELP_TIMEOUT_S: Final[float] = 120.0


@dataclass(frozen=True)
class ConvergenceConfig:
    """Run length, preset, seed and whether to try the live system."""

    steps: int = 300
    preset: str = "paper"
    seed: int = 0
    live: bool = True
    live_duration: float = 30.0
    quick: bool = False


@dataclass(frozen=True)
class WorldRun:
    """Encrypted and plaintext traces in one world."""

    world: str
    t: F64
    mu: F64  # true μ per edge
    mu_enc: F64
    mu_plain: F64
    err_enc: F64
    err_plain: F64
    summary: dict[str, Any]


def _run_world(world: str, cfg: ConvergenceConfig) -> WorldRun:
    """The paper's scenario in one world, encrypted and plaintext, same seed."""
    from heform.inprocess import EncryptedController
    from protocol.control.scenario import paper_scenario
    from sim.runner import run

    scenario = paper_scenario(seed=cfg.seed, steps=cfg.steps)
    plain = run(scenario, "plain", world, cfg.seed)  # type: ignore[arg-type]
    ctrl = EncryptedController(scenario, preset=cfg.preset)  # keys: the OS; results: exact
    enc = run(scenario, ctrl, world, cfg.seed, compare_with_plain=False)  # type: ignore[arg-type]
    t = np.arange(cfg.steps + 1) * scenario.gains.ts
    labels = scenario.graph.edge_labels
    mu = np.asarray(scenario.mu, dtype=float)
    diff = np.abs(enc.mu_hat - plain.mu_hat)
    s = enc.summary
    summary = {
        "world": world,
        "preset": cfg.preset,
        "steps": cfg.steps,
        "mu": {labels[k]: float(mu[k]) for k in range(len(labels))},
        "mu_hat_final_encrypted": s["mu_hat_final"],
        "mu_hat_final_plain": plain.summary["mu_hat_final"],
        "mu_hat_max_abs_diff_enc_vs_plain": float(diff.max()),
        "mu_hat_settling_time_s": {
            labels[k]: settling_time(t, enc.mu_hat[:, k] - mu[k]) for k in range(len(labels))
        },
        "mu_hat_settling_time_plain_s": {
            labels[k]: settling_time(t, plain.mu_hat[:, k] - mu[k]) for k in range(len(labels))
        },
        "distance_error_final_encrypted": {
            labels[k]: float(enc.distance_errors[-1, k]) for k in range(len(labels))
        },
        "distance_error_final_plain": {
            labels[k]: float(plain.distance_errors[-1, k]) for k in range(len(labels))
        },
        "distance_error_max_abs_diff_enc_vs_plain": float(
            np.max(np.abs(enc.distance_errors - plain.distance_errors))
        ),
        "final_distances_encrypted": s["final_distances"],
        "decrypt_errors": s["decrypt_errors"],
        "noise_bits_used_max": s["noise_bits_used_max"],
        "noise_bits_budget": (s.get("controller_metrics") or {}).get("noise_bits_budget"),
        "encrypted_step_ms": s["step_time_ms"],
    }
    ctrl.close()
    return WorldRun(
        world, t, mu, enc.mu_hat, plain.mu_hat, enc.distance_errors, plain.distance_errors, summary
    )


# -- the live system --------------------------------------------------------------------------


def _series_from(records: Any) -> dict[str, list[float]] | None:
    """A list of per-step dicts (or a dict of lists) as {key: series}; None if neither."""
    if isinstance(records, dict) and records and all(isinstance(v, list) for v in records.values()):
        return {str(k): v for k, v in records.items()}
    if isinstance(records, list) and records and all(isinstance(r, dict) for r in records):
        out: dict[str, list[float]] = {}
        for r in records:
            for k, v in _flatten(r).items():
                out.setdefault(k, []).append(v)
        return out
    return None


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, float]:
    """{"mu_hat": {"1-2": x}} → {"mu_hat/1-2": x}; numbers only."""
    out: dict[str, float] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "/"))
        elif isinstance(v, int | float) and not isinstance(v, bool):
            out[key] = float(v)
    return out


def find_trace(paths: list[Path]) -> dict[str, list[float]] | None:
    """The first ``"trace"`` entry found (recursively) in the given JSON files, as series."""

    def walk(x: Any) -> Any:
        """Depth-first search for a usable "trace" value."""
        if isinstance(x, dict):
            if "trace" in x:
                s = _series_from(x["trace"])
                if s is not None:
                    return s
            for v in x.values():
                r = walk(v)
                if r is not None:
                    return r
        elif isinstance(x, list):
            for v in x:
                r = walk(v)
                if r is not None:
                    return r
        return None

    for p in paths:
        try:
            data = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
        found = walk(data)
        if found is not None:
            return found
    return None


def _live(cfg: ConvergenceConfig) -> dict[str, Any]:
    """``heform up --lockstep`` as a subprocess: final metrics, and a trace if one is offered."""
    if importlib.util.find_spec(LIVE_MODULE) is None:
        return {"available": False, "note": "heform up is not available; live part skipped"}
    base = [sys.executable, "-m", "heform", "up"]
    helped = subprocess.run(
        [*base, "--help"], capture_output=True, text=True, timeout=HELP_TIMEOUT_S, check=False
    )
    if helped.returncode != 0:
        return {"available": False, "note": f"heform up --help failed: {helped.stderr[-300:]}"}
    opts = helped.stdout
    with tempfile.TemporaryDirectory(prefix="heform-reproduce-") as tmp:
        run_dir = Path(tmp) / "run"
        argv = [
            *base,
            "--lockstep",
            "--duration",
            f"{cfg.live_duration:g}",
            "--json",
            "--rerun",
            "off",
            "--seed",
            str(cfg.seed),
        ]
        # Other runs may be using the default port and fleet on this machine.
        if "--listen" in opts:
            argv += ["--listen", "tcp/127.0.0.1:0"]
        if "--fleet" in opts:
            argv += ["--fleet", f"reproduce-{os.getpid()}"]
        if "--world" in opts:
            argv += ["--world", LIVE_WORLD]
        if "--preset" in opts:
            argv += ["--preset", cfg.preset]
        if "--run-dir" in opts:
            argv += ["--run-dir", str(run_dir)]
        trace_file: Path | None = None
        if "--trace-out" in opts:
            trace_file = Path(tmp) / "trace.json"
            argv += ["--trace-out", str(trace_file)]
        started = time.monotonic()
        try:
            proc = subprocess.run(
                argv, capture_output=True, text=True, timeout=LIVE_TIMEOUT_S, check=False
            )
        except subprocess.TimeoutExpired:
            return {"available": True, "ok": False, "note": f"timed out after {LIVE_TIMEOUT_S} s"}
        wall = time.monotonic() - started
        result = _last_json(proc.stdout)
        if proc.returncode != 0 or result is None:
            return {
                "available": True,
                "ok": False,
                "exit_code": proc.returncode,
                "note": f"heform up failed: {proc.stderr[-500:]}",
            }
        files = [p for p in (trace_file,) if p is not None]
        if run_dir.is_dir():
            files += sorted(run_dir.glob("*.json"))
        trace = find_trace(files)
    return {
        "available": True,
        "ok": True,
        "argv": [Path(argv[0]).name, *argv[1:]],
        "wall_time_s": wall,
        "world": result.get("world", LIVE_WORLD),
        "steps": result.get("steps"),
        "ts": result.get("ts", 0.1),
        "mu_hat_final": result.get("mu_hat_final"),
        "distance_errors_final": result.get("distance_errors"),
        "mu_hat_max_abs_diff_vs_plain": result.get("mu_hat_max_abs_diff_vs_plain"),
        "decrypt_errors": result.get("decrypt_errors"),
        "latency_p50_ms": result.get("latency_p50_ms"),
        "latency_p99_ms": result.get("latency_p99_ms"),
        "missed_deadlines": result.get("missed_deadlines"),
        "trace": trace,
        "trace_note": "per-step trace plotted"
        if trace
        else 'no per-step trace offered (no --trace-out, no "trace" in the metrics files): '
        "final values drawn as markers",
    }


def _last_json(text: str) -> dict[str, Any] | None:
    """The last stdout line that parses as a JSON object."""
    for line in reversed(text.strip().splitlines()):
        try:
            obj = json.loads(line)
        except ValueError:
            continue
        if isinstance(obj, dict):
            return obj
    return None


# -- output ----------------------------------------------------------------------------------


def _trace_series(trace: dict[str, list[float]], what: str, label: str) -> list[float] | None:
    """A live trace's series for one edge (keys like ``mu_hat/1-2`` or ``mu_hat_1-2``)."""
    for k, v in trace.items():
        if what in k and label in k:
            return v
    return None


def _plot(path: Path, runs: list[WorldRun], live: dict[str, Any], labels: tuple[str, ...]) -> None:
    """2×2: μ̂ (top) and head-side distance errors (bottom), kinematic | pymunk."""
    plt = pyplot()
    fig, axes = plt.subplots(2, len(runs), figsize=(6.5 * len(runs), 8.5), squeeze=False)
    colours = ("C0", "C1", "C2", "C3", "C4", "C5")
    for col, wr in enumerate(runs):
        ax_mu, ax_e = axes[0][col], axes[1][col]
        for k, lab in enumerate(labels):
            c = colours[k % len(colours)]
            ax_mu.plot(wr.t, wr.mu_enc[:, k], color=c, lw=1.6, label=f"μ̂_enc {lab}")
            ax_mu.plot(
                wr.t,
                wr.mu_plain[:, k],
                color="k",
                lw=0.9,
                ls="--",
                label="μ̂ (plaintext)" if k == 0 else None,
            )
            ax_mu.axhline(wr.mu[k], color=c, lw=0.5, ls=":")
            ax_e.plot(wr.t, wr.err_enc[:, k], color=c, lw=1.6, label=f"e {lab} (encrypted)")
            ax_e.plot(
                wr.t,
                wr.err_plain[:, k],
                color="k",
                lw=0.9,
                ls="--",
                label="plaintext" if k == 0 else None,
            )
        if live.get("ok") and wr.world == live.get("world"):
            _live_overlay(ax_mu, ax_e, live, labels, colours)
        d = wr.summary["mu_hat_max_abs_diff_enc_vs_plain"]
        ax_mu.set_title(f"{wr.world}: μ̂ encrypted vs plaintext (max |Δ| = {d:.1e})", fontsize=9)
        ax_mu.set_xlabel("t [s]")
        ax_mu.set_ylabel("μ̂ [m]")
        ax_mu.legend(fontsize=7)
        ax_e.axhspan(-SETTLE_ABS, SETTLE_ABS, color="0.9", lw=0, zorder=0)
        ax_e.set_title(f"{wr.world}: distance errors ‖z_k‖ − d_k^head", fontsize=9)
        ax_e.set_xlabel("t [s]")
        ax_e.set_ylabel("e [m]")
        ax_e.legend(fontsize=7)
    note = (live.get("note") or live.get("trace_note") or "") if live else ""
    fig.suptitle(
        "Closed loop with and without encryption (paper preset N = 10, p = 10^13, e ≤ 100; "
        "estimator state evolving in ciphertext)\n" + (f"live system: {note}" if note else ""),
        fontsize=10,
    )
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _live_overlay(
    ax_mu: Any, ax_e: Any, live: dict[str, Any], labels: tuple[str, ...], colours: tuple[str, ...]
) -> None:
    """The live run: its trace if any, else its final values as markers at the run's end."""
    trace = live.get("trace")
    t_end = (live.get("steps") or 0) * (live.get("ts") or 0.1)
    for k, lab in enumerate(labels):
        c = colours[k % len(colours)]
        if trace:
            mu = _trace_series(trace, "mu_hat", lab)
            er = _trace_series(trace, "error", lab)
            ts = np.arange(len(mu or er or [])) * (live.get("ts") or 0.1)
            if mu:
                ax_mu.plot(ts, mu, color=c, lw=0.8, ls="-.", label="live" if k == 0 else None)
            if er:
                ax_e.plot(ts, er, color=c, lw=0.8, ls="-.", label="live" if k == 0 else None)
            continue
        mu_f = (live.get("mu_hat_final") or {}).get(lab)
        er_f = (live.get("distance_errors_final") or {}).get(lab)
        if mu_f is not None:
            ax_mu.plot(
                [t_end],
                [mu_f],
                marker="D",
                color=c,
                ms=7,
                mec="k",
                ls="none",
                label="live (heform up, final)" if k == 0 else None,
            )
        if er_f is not None:
            ax_e.plot(
                [t_end],
                [er_f],
                marker="D",
                color=c,
                ms=7,
                mec="k",
                ls="none",
                label="live (heform up, final)" if k == 0 else None,
            )


def _live_vs_in_process(
    live: dict[str, Any], runs: list[WorldRun], labels: tuple[str, ...]
) -> dict[str, float | None]:
    """max |live − in process| of μ̂ and of the distance errors, same world, common steps."""
    trace = live.get("trace")
    wr = next((w for w in runs if w.world == live.get("world")), None)
    out: dict[str, float | None] = {"mu_hat_max_abs_diff_live_vs_in_process": None}
    out["distance_error_max_abs_diff_live_vs_in_process"] = None
    if not trace or wr is None:
        return out
    for what, arr, key in (
        ("mu_hat", wr.mu_enc, "mu_hat_max_abs_diff_live_vs_in_process"),
        ("error", wr.err_enc, "distance_error_max_abs_diff_live_vs_in_process"),
    ):
        diffs = []
        for k, lab in enumerate(labels):
            series = _trace_series(trace, what, lab)
            if series:
                n = min(len(series), arr.shape[0])
                diffs.append(float(np.max(np.abs(np.asarray(series[:n]) - arr[:n, k]))))
        out[key] = max(diffs) if diffs else None
    return out


def run_convergence(cfg: ConvergenceConfig, out_dir: Path) -> dict[str, Any]:
    """Run both worlds (and the live system), write convergence.{png,csv,json}."""
    quiet()
    bar = Progress(len(WORLDS) + (1 if cfg.live else 0), "convergence")
    runs = []
    for w in WORLDS:
        runs.append(_run_world(w, cfg))
        bar.advance(1, f"{w} done")
    live: dict[str, Any] = {"available": None, "note": "live part not requested"}
    if cfg.live:
        live = _live(cfg)
        bar.advance(1, "live done" if live.get("ok") else "live skipped")
    bar.close()
    from protocol.control.scenario import paper_scenario

    labels = paper_scenario(seed=cfg.seed).graph.edge_labels
    rows = []
    for wr in runs:
        for i, t in enumerate(wr.t):
            rows.append(
                [
                    wr.world,
                    round(float(t), 4),
                    *[wr.mu_enc[i, k] for k in range(len(labels))],
                    *[wr.mu_plain[i, k] for k in range(len(labels))],
                    *[wr.err_enc[i, k] for k in range(len(labels))],
                    *[wr.err_plain[i, k] for k in range(len(labels))],
                ]
            )
    header = [
        "world",
        "t_s",
        *[f"mu_hat_enc_{x}" for x in labels],
        *[f"mu_hat_plain_{x}" for x in labels],
        *[f"err_enc_{x}" for x in labels],
        *[f"err_plain_{x}" for x in labels],
    ]
    write_csv(out_dir / "convergence.csv", header, rows)
    _plot(out_dir / "convergence.png", runs, live, labels)
    live_out = {k: v for k, v in live.items() if k != "trace"}
    live_out["trace_points"] = len(next(iter(live["trace"].values()))) if live.get("trace") else 0
    live_out.update(_live_vs_in_process(live, runs, labels))
    summary = {
        "figure": "convergence",
        "quick": cfg.quick,
        "settling_definition": "μ̂: first time after which |μ̂ − μ| stays below 5 mm",
        "worlds": {wr.world: wr.summary for wr in runs},
        "live": live_out,
    }
    write_json(out_dir / "convergence.json", summary)
    return summary

"""The report of one ``heform up`` run: metrics aggregated from the children, trace, summary.

Every child writes its own metrics file (the world its state); the report merges them into
``heform simulate --json``'s keys plus latency, deadlines and CPU time per role.
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING, Any, Final

from heform.supervisor import read_json
from runtime.stats import fmt, percentile

if TYPE_CHECKING:
    from heform.commands._up_files import RunFiles
    from protocol.control.scenario import Scenario

# The world's state fields copied into the run's JSON besides the summary keys.
SIM_STATE_KEYS: Final[tuple[str, ...]] = (
    "completed", "held_steps", "overruns", "wall_time_s", "cpu_s",
)  # fmt: skip
INSECURE_KEYS_WARNING: Final[str] = (
    "WARNING: INSECURE KEYS: every agent's keys come from the public seed"
    " --insecure-key-seed {seed}; anyone who knows it decrypts the whole run"
)


def aggregate(
    state: dict[str, Any] | None,
    agents: list[dict[str, Any] | None],
    edge_labels: tuple[str, ...],
) -> dict[str, Any]:
    """The run's metrics: ``heform simulate --json``'s keys plus latency and deadlines."""
    present = [a for a in agents if a is not None]
    mu: dict[str, float] = {}
    for a in present:
        mu.update(a.get("mu_hat_final", {}))
    samples = [x for a in present for x in a.get("latency_samples_ms", [])]
    return {
        "steps": None if state is None else state.get("steps"),
        "mu_hat_final": {k: mu[k] for k in edge_labels if k in mu},
        "mu_hat_max_abs_diff_vs_plain": max(
            (a["mu_hat_max_abs_diff_vs_plain"] for a in present), default=None
        ),
        "distance_error_final_max": None if state is None else state["distance_error_final_max"],
        "centroid_speed_final": None if state is None else state["centroid_speed_final"],
        "noise_bits_used_max": max((a["noise_bits_used_max"] for a in present), default=None),
        "decrypt_errors": sum(a["decrypt_errors"] for a in present),
        "latency_p50_ms": percentile(samples, 50),
        "latency_p99_ms": percentile(samples, 99),
        "missed_deadlines": sum(a["missed_deadlines"] for a in present),
        "final_distances": None if state is None else state.get("final_distances"),
        "distance_errors": None if state is None else state.get("distance_errors"),
        "agents_reporting": len(present),
    }


def merge_trace(
    state: dict[str, Any] | None,
    agents: list[dict[str, Any] | None],
    edge_labels: tuple[str, ...],
    ts: float,
) -> dict[str, Any]:
    """One per-step trace of the run: series over t = 0…steps, keyed ``what/EDGE``.

    Head-side distance errors come from the world's true positions; μ̂ from the tail agent of
    each estimating edge (μ̂(0) = 0, then its value after step t − 1; a step without a fresh
    result keeps the previous value).
    """
    rows = [] if state is None else state.get("distance_error_trace") or []
    n = len(rows)
    series: dict[str, list[float]] = {"t": [round(k * ts, 9) for k in range(n)]}
    for k, lab in enumerate(edge_labels):
        series[f"distance_error/{lab}"] = [float(r[k]) for r in rows]
    for a in agents:
        tr = None if a is None else a.get("mu_hat_trace")
        if not tr:
            continue
        after = dict(zip(tr["t"], tr["mu_hat"], strict=True))
        for j, lab in enumerate(tr["edges"]):
            vals, cur = [], 0.0
            for step in range(n):
                if step - 1 in after:
                    cur = float(after[step - 1][j])
                vals.append(cur)
            series[f"mu_hat/{lab}"] = vals
    return {"ts": ts, "steps": max(0, n - 1), "trace": series}


def cpu_by_role(
    edge: dict[str, Any] | None, agents: list[dict[str, Any] | None], state: dict[str, Any] | None
) -> dict[str, float | None]:
    """CPU seconds each kind of process used over the run, start-up included (None: no report).

    A steadier figure than missed deadlines on a host whose speed swings: the work is the
    same from run to run, the waiting is not. The router reports nothing.
    """
    reported = [a["cpu_s"] for a in agents if a is not None and a.get("cpu_s") is not None]
    return {
        "edge": None if edge is None else edge.get("cpu_s"),
        "world": None if state is None else state.get("cpu_s"),
        "agents": round(sum(reported), 3) if reported else None,
    }


def agent_brief(a: dict[str, Any]) -> dict[str, Any]:
    """One agent's metrics without the raw per-step samples (latencies, μ̂ trace)."""
    return {k: v for k, v in a.items() if k not in ("latency_samples_ms", "mu_hat_trace")}


def print_table(out: dict[str, Any]) -> None:
    """Short human summary."""
    print(
        f"heform up: {out['steps']} steps, graph {out['graph']}, preset {out['preset']},"
        f" {'lockstep' if out['lockstep'] else 'real time'}, {out['world']} world,"
        f" wall {out['wall_time_s']:.1f} s"
    )
    for label, d in (out.get("final_distances") or {}).items():
        mu = out["mu_hat_final"].get(label)
        print(
            f"  edge {label}: mu_hat {'-' if mu is None else f'{mu:.6f}'}, distance {d:.6f} m,"
            f" error {out['distance_errors'][label]:+.2e} m"
        )
    print(
        f"  latency p50/p99 {fmt(out['latency_p50_ms'])}/{fmt(out['latency_p99_ms'])} ms,"
        f" missed deadlines {out['missed_deadlines']}, decrypt errors {out['decrypt_errors']},"
        f" |mu_hat - shadow| max {fmt(out['mu_hat_max_abs_diff_vs_plain'], '.2e')}"
    )
    print(f"  security: preset {out['preset']}: {out['security_note']}")
    if out.get("insecure_key_seed") is not None:
        print("  " + INSECURE_KEYS_WARNING.format(seed=out["insecure_key_seed"]))


def run_report(
    args: argparse.Namespace,
    scenario: Scenario,
    files: RunFiles,
    codes: dict[str, int],
    wall: float,
) -> tuple[dict[str, Any], dict[str, Any] | None, list[dict[str, Any] | None]]:
    """The run's metrics and settings as ``--json`` prints them; also the state and agents read."""
    from protocol.crypto.params import get_preset

    state = read_json(files.state_path)
    agents = [read_json(p) for p in files.agent_metrics]
    out = aggregate(state, agents, scenario.graph.edge_labels)
    params = get_preset(args.preset)
    out.update(
        {
            "graph": scenario.graph.name,
            "preset": args.preset,
            "security_bits": round(params.security.bits, 1),
            "security_bits_he_standard_model": round(params.security.bits_he_standard, 1),
            "demonstration": params.demonstration or params.security.bits < 64,
            "security_note": params.security_note,
            "insecure_key_seed": args.insecure_key_seed,
            "mode": args.mode,
            "world": args.world,
            "lockstep": args.lockstep,
            "ts": args.ts,
            "duration_s": args.duration,
            "wall_time_s": wall,
            "endpoint": files.endpoint,
            "exit_codes": codes,
            "edge": read_json(files.edge_metrics),
            "agents": [None if a is None else agent_brief(a) for a in agents],
            "sim": None if state is None else {k: state.get(k) for k in SIM_STATE_KEYS},
            "cpu_s": cpu_by_role(read_json(files.edge_metrics), agents, state),
        }
    )
    return out, state, agents

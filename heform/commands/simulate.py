"""``heform simulate``: run the formation in-process (kinematic or pymunk world).

With no scenario flags it runs the paper's scenario (triangle, d* = 0.8 m, Ts = 0.1 s, 300 steps,
agent 1 carrying μ = 0.1 on both of its edges).
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any, Final

NAME: Final[str] = "simulate"
HELP: Final[str] = "Run the formation control loop in-process (plain or encrypted controller)."

# Exit code for a configuration refused before the run (argparse uses the same for bad flags).
EXIT_CONFIG: Final[int] = 2


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the simulate flags."""
    parser.add_argument(
        "--graph", default="triangle", metavar="NAME",
        help="formation graph: triangle, square-diagonal, hexagon or rigid:N (default triangle)",
    )  # fmt: skip
    parser.add_argument(
        "--controller", choices=("plain", "encrypted"), default="encrypted",
        help="controller implementation (default encrypted)",
    )  # fmt: skip
    parser.add_argument(
        "--preset", default="paper", metavar="NAME",
        help="encryption parameter preset for the encrypted controller (default paper)",
    )  # fmt: skip
    parser.add_argument(
        "--mode", choices=("evolve", "refresh"), default="evolve",
        help="encrypted estimator state: evolve in ciphertext forever, or refresh each step",
    )  # fmt: skip
    parser.add_argument(
        "--mu", action="append", default=None, metavar="TAIL-HEAD=VALUE[@AGENT]",
        help="distance mismatch mu on edge TAIL->HEAD (1-based, repeatable); carried by the tail"
        " unless @AGENT names the head. Default: the paper's 1-2=0.1@1, 3-1=0.1@1 on the"
        " triangle, none on other graphs (use e.g. --mu 1-2=0 for none on the triangle)",
    )  # fmt: skip
    parser.add_argument(
        "--no-estimator", action="store_true", help="switch the mismatch estimators off"
    )
    parser.add_argument(
        "--steps", type=int, default=None, metavar="N", help="sampling periods (default 300)"
    )
    parser.add_argument(
        "--world", choices=("kinematic", "pymunk"), default="kinematic",
        help="kinematic single integrators or pymunk discs with LIDAR (default kinematic)",
    )  # fmt: skip
    parser.add_argument(
        "--seed", type=int, default=0, metavar="S",
        help="world seed: headings, noise, the rigid:N graph (default 0; never the keys)",
    )  # fmt: skip
    parser.add_argument(
        "--insecure-key-seed", type=int, default=None, metavar="S",
        help="INSECURE: keys from this public seed instead of the OS (tests only)",
    )  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _encrypted_controller(scenario: Any, args: argparse.Namespace) -> Any:
    """The in-process encrypted formation (heform/inprocess.py), keys from the OS by default."""
    from heform.inprocess import EncryptedController

    return EncryptedController(
        scenario, preset=args.preset, mode=args.mode, key_seed=args.insecure_key_seed
    )


def _json_summary(summary: dict[str, Any], args: argparse.Namespace) -> dict[str, Any]:
    """The summary plus the encrypted-run settings; JSON-safe."""
    out = dict(summary)
    if args.controller == "encrypted":
        out["preset"] = args.preset
        out["mode"] = args.mode
        out["insecure_key_seed"] = args.insecure_key_seed
    return out


def _print_table(summary: dict[str, Any]) -> None:
    """Short human summary."""
    print(
        f"{summary['controller']} controller, {summary['world']} world, graph"
        f" {summary['graph']}, {summary['steps']} steps (Ts = {summary['ts']:g} s),"
        f" estimator {'on' if summary['estimator'] else 'off'}"
    )
    print(f"{'edge':>6} {'mu':>9} {'mu_hat':>11} {'distance':>10}")
    for label, mu_hat in summary["mu_hat_final"].items():
        print(
            f"{label:>6} {summary['mismatch'][label]:9.4f} {mu_hat:11.6f}"
            f" {summary['final_distances'][label]:10.6f}"
        )
    print(f"max |distance error| (head view): {summary['distance_error_final_max']:.3e} m")
    print(f"final centroid speed:             {summary['centroid_speed_final']:.3e} m/s")
    diff = summary["mu_hat_max_abs_diff_vs_plain"]
    if diff is not None:
        print(f"max |mu_hat - mu_hat_plain|:      {diff:.3e}")
    print(
        f"noise bits used (max): {summary['noise_bits_used_max']:g}, decrypt errors:"
        f" {summary['decrypt_errors']}, wall time {summary['wall_time_s']:.2f} s"
    )


def run(args: argparse.Namespace) -> int:
    """Build the scenario, refuse bad configurations, run and report."""
    from protocol.control.graphs import GraphError
    from protocol.control.law import GainsError
    from protocol.control.quantizers import PlaintextOverflowError, QuantizerError
    from protocol.control.scenario import PAPER_STEPS, ScenarioError, build_scenario
    from protocol.control.stability import UnstableGainsError
    from sim import runner

    refused = (
        GraphError,
        GainsError,
        ScenarioError,
        UnstableGainsError,
        QuantizerError,
        PlaintextOverflowError,
        NotImplementedError,
    )
    try:
        scenario = build_scenario(
            args.graph,
            args.mu,
            steps=PAPER_STEPS if args.steps is None else args.steps,
            estimator=not args.no_estimator,
            seed=args.seed,
        )
        if args.graph == "triangle" and args.mu is None:
            scenario = scenario.with_changes(name="paper")
        controller = (
            "plain" if args.controller == "plain" else _encrypted_controller(scenario, args)
        )
        try:
            result = runner.run(scenario, controller, args.world, args.seed)
        finally:
            close = getattr(controller, "close", None)
            if callable(close):
                close()
    except refused as exc:
        print(f"heform simulate: error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    summary = _json_summary(result.summary, args)
    if args.json:
        print(json.dumps(summary, sort_keys=True))
    else:
        _print_table(summary)
    return 0

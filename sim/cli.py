"""``heform sim``: the simulated robots as their own process, talking to agents over zenoh.

The world (pymunk discs with LIDAR, or kinematic single integrators) publishes each robot's
body-frame neighbour measurements on ``heform-sim/FLEET/robot/I/measurement`` and applies the
velocities agents send on ``heform-sim/FLEET/robot/I/command`` (see ``protocol.sim_messages``).
Exit codes: 0 after a complete run, 2 for a refused configuration, 128 + signal number after
SIGINT/SIGTERM (the state file is still written, with ``completed: false``), 1 if the web
viewer cannot start.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from pathlib import Path
from typing import Any, Final

NAME: Final[str] = "sim"
HELP: Final[str] = "Run the simulated robots (pymunk or kinematic world) as a zenoh process."

EXIT_CONFIG: Final[int] = 2
EXIT_FAILURE: Final[int] = 1
STOP_SIGNALS: Final[tuple[signal.Signals, ...]] = (signal.SIGINT, signal.SIGTERM)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the sim flags (plus the shared zenoh and rerun flags)."""
    from runtime.cli_args import add_fleet_argument
    from runtime.rerun_sink import add_rerun_arguments
    from runtime.zenoh_config import add_zenoh_arguments

    add_fleet_argument(parser, what="fleet name: keys heform-sim/F/**")
    parser.add_argument(
        "--graph", default="triangle", metavar="NAME",
        help="formation graph: triangle, square-diagonal, hexagon or rigid:N (default triangle)",
    )  # fmt: skip
    parser.add_argument(
        "--mu", action="append", default=None, metavar="TAIL-HEAD=VALUE[@AGENT]",
        help="distance mismatch (as for heform simulate); only the head-side distances used for"
        " the reported errors depend on it. Default: the paper's on the triangle",
    )  # fmt: skip
    parser.add_argument(
        "--world", choices=("pymunk", "kinematic"), default="pymunk",
        help="pymunk discs with LIDAR (default) or kinematic single integrators",
    )  # fmt: skip
    parser.add_argument(
        "--lockstep", action="store_true",
        help="advance only when every robot has sent its command for the current step"
        " (deterministic); default: real time, every Ts of wall clock",
    )  # fmt: skip
    parser.add_argument(
        "--duration", type=float, default=30.0, metavar="S",
        help="simulated seconds to run (default 30 = 300 steps of 0.1 s)",
    )  # fmt: skip
    parser.add_argument(
        "--ts", type=float, default=0.1, metavar="S", help="sampling period Ts (default 0.1)"
    )
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="seed (default 0)")
    parser.add_argument(
        "--state-out", default=None, metavar="FILE",
        help="write the final state (positions, edge distances and errors, steps) as JSON",
    )  # fmt: skip
    add_rerun_arguments(parser)
    add_zenoh_arguments(parser)


def _print_state(state: dict[str, Any]) -> None:
    """Short human summary of the final state."""
    print(
        f"heform sim: {state['steps']} steps ({state['time_s']:g} s), {state['world']} world,"
        f" {'lockstep' if state['lockstep'] else 'real time'},"
        f" {'completed' if state['completed'] else 'interrupted'}"
    )
    for label, d in state["final_distances"].items():
        print(f"  edge {label}: distance {d:.4f} m, error {state['distance_errors'][label]:+.4f} m")
    print(f"  final centroid speed {state['centroid_speed_final']:.3e} m/s", flush=True)


def run(args: argparse.Namespace) -> int:
    """Build the world, serve it on zenoh until the run ends, write the state file."""
    from runtime.rerun_sink import APP_ID, RerunViewerError, mode_from_args, open_recording
    from runtime.zenoh_config import ZenohConfigError, ZenohOptions
    from sim.process import SimConfig, SimProcess, write_state

    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s", stream=sys.stderr)
    try:
        config = SimConfig(
            fleet=args.fleet,
            graph=args.graph,
            mu=None if args.mu is None else tuple(args.mu),
            world=args.world,
            lockstep=args.lockstep,
            duration_s=args.duration,
            ts=args.ts,
            seed=args.seed,
        )
        mode = mode_from_args(args)
        process = SimProcess(config, ZenohOptions.from_args(args))
    except ValueError as exc:  # GraphError, ScenarioError, FleetNameError, RerunModeError, ...
        print(f"heform sim: error: {exc}", file=sys.stderr)
        return EXIT_CONFIG

    received: list[int] = []

    def on_signal(signum: int, _frame: object) -> None:
        """First signal: stop the loop cleanly (the run still publishes done and writes state)."""
        received.append(signum)
        process.request_stop()

    previous = {s: signal.signal(s, on_signal) for s in STOP_SIGNALS}
    try:
        with open_recording(APP_ID, args.rerun_recording_id, mode) as sink:
            process.attach_rerun(sink)
            result = process.run()
    except ZenohConfigError as exc:
        print(f"heform sim: error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except RerunViewerError as exc:
        print(f"heform sim: error: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    if args.state_out:
        write_state(Path(args.state_out), result.state)
    _print_state(result.state)
    if received and not result.completed:
        return 128 + received[0]
    return 0


def main(argv: list[str] | None = None) -> int:
    """Parse the sim flags and run (``python -m sim``, ``heform sim``)."""
    parser = argparse.ArgumentParser(prog="python -m sim", description=HELP)
    add_arguments(parser)
    return run(parser.parse_args(argv))

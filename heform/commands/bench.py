"""`heform bench KIND`: benchmarks, one sub-command per kind of :mod:`heform.bench`."""

from __future__ import annotations

import argparse
from typing import Final

NAME: Final = "bench"
HELP: Final = "benchmarks: crypto (the scheme's operations), and the kinds other modules add"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register one sub-command per bench kind (each kind adds its own options)."""
    from heform.bench import kinds

    sub = parser.add_subparsers(dest="bench_kind", metavar="KIND", required=True)
    for name, module in kinds().items():
        kind = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(kind)
        kind.set_defaults(_bench_run=module.run)


def run(args: argparse.Namespace) -> int:
    """Run the chosen kind."""
    return int(args._bench_run(args))

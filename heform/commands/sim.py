"""``heform sim``: the sim daemon's own command line (sim/cli.py)."""

from __future__ import annotations

from sim.cli import HELP, NAME, add_arguments, run

__all__ = ["HELP", "NAME", "add_arguments", "run"]

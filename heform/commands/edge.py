"""``heform edge``: the edge_server daemon's own command line (edge_server/cli.py)."""

from __future__ import annotations

from edge_server.cli import HELP, NAME, add_arguments, run

__all__ = ["HELP", "NAME", "add_arguments", "run"]

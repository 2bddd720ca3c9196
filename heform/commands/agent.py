"""``heform agent``: the agent_client daemon's own command line (agent_client/cli.py)."""

from __future__ import annotations

from agent_client.cli import HELP, NAME, add_arguments, run

__all__ = ["HELP", "NAME", "add_arguments", "run"]

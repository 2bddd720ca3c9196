"""The `heform` command: one front door, one sub-command module per job.

Each module in ``heform.commands`` exposes ``NAME``, ``HELP``, ``add_arguments(parser)`` and
``run(args) -> int``; modules are imported lazily so that ``heform params`` does not pay for
zenoh or rerun.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Final

# Sub-command name -> module implementing it.
COMMANDS: Final[dict[str, str]] = {
    "params": "heform.commands.params",
    "vectors": "heform.commands.vectors",
    "bench": "heform.commands.bench",
    "simulate": "heform.commands.simulate",
    "router": "heform.commands.router",
    "edge": "heform.commands.edge",
    "agent": "heform.commands.agent",
    "sim": "heform.commands.sim",
    "up": "heform.commands.up",
    "conformance": "heform.commands.conformance",
    "reproduce": "heform.commands.reproduce",
    "schema": "heform.commands.schema",
}
#: commands that encrypt step after step in this process: they keep freed buffers (malloc.py)
#: (``agent`` does so itself: agent_client/cli.py, also as ``python -m agent_client``)
ENCRYPTING: Final[frozenset[str]] = frozenset({"simulate", "reproduce", "bench"})


def build_parser() -> argparse.ArgumentParser:
    """Build the top-level parser with every sub-command registered."""
    parser = argparse.ArgumentParser(
        prog="heform",
        description="Homomorphically encrypted formation control at the edge.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(module_name)
        sub_parser = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(sub_parser)
        sub_parser.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` and dispatch to the chosen sub-command."""
    from runtime.process import limit_blas_threads

    limit_blas_threads()  # before any command imports numpy
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command in ENCRYPTING:
        from runtime.malloc import retain_freed_buffers

        retain_freed_buffers()
    try:
        return int(args._run(args))
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())

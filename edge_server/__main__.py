"""``python -m edge_server``: the same program as ``heform edge``."""

from __future__ import annotations

import argparse
import sys

from heform.commands import edge


def main(argv: list[str] | None = None) -> int:
    """Parse the edge flags and run the edge daemon."""
    parser = argparse.ArgumentParser(prog="python -m edge_server", description=edge.HELP)
    edge.add_arguments(parser)
    return edge.run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())

"""``python -m agent_client``: the same program as ``heform agent``."""

from __future__ import annotations

import argparse
import sys

from heform.commands import agent


def main(argv: list[str] | None = None) -> int:
    """Parse the agent flags and run the agent daemon."""
    parser = argparse.ArgumentParser(prog="python -m agent_client", description=agent.HELP)
    agent.add_arguments(parser)
    return agent.run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())

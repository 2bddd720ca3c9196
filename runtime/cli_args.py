"""The flags every heform program shares, declared once (as zenoh-python's examples do).

``add_zenoh_arguments`` (runtime.zenoh_config) gives ``--connect``, ``--listen`` and
``--zenoh-config``; this module gives ``--fleet``, ``--log-level`` and ``--metrics-out``.

>>> import argparse
>>> p = argparse.ArgumentParser()
>>> add_common_arguments(p, metrics_of="the edge")
>>> a = p.parse_args(["--fleet", "f1"])
>>> a.fleet, a.log_level, a.metrics_out
('f1', 'INFO', None)
"""

from __future__ import annotations

import argparse
from pathlib import Path

from protocol.keys import DEFAULT_FLEET


def add_fleet_argument(
    parser: argparse.ArgumentParser, default: str = DEFAULT_FLEET, what: str = "fleet name"
) -> None:
    """``--fleet F``: the fleet the program serves or joins."""
    parser.add_argument("--fleet", default=default, metavar="F", help=f"{what} (default {default})")


def add_log_level_argument(parser: argparse.ArgumentParser, default: str = "INFO") -> None:
    """``--log-level LEVEL``: a logging level name."""
    parser.add_argument(
        "--log-level", default=default, metavar="LEVEL", help=f"logging level (default {default})"
    )


def add_metrics_out_argument(parser: argparse.ArgumentParser, of: str) -> None:
    """``--metrics-out FILE``: where the program writes its metrics JSON on exit."""
    parser.add_argument(
        "--metrics-out", type=Path, default=None, metavar="FILE",
        help=f"write {of}'s metrics JSON here on exit",
    )  # fmt: skip


def add_common_arguments(
    parser: argparse.ArgumentParser,
    *,
    fleet: str | None = DEFAULT_FLEET,
    log_level: str = "INFO",
    metrics_of: str | None = None,
) -> None:
    """``--fleet`` (unless None), ``--log-level`` and, given ``metrics_of``, ``--metrics-out``."""
    if fleet is not None:
        add_fleet_argument(parser, fleet)
    add_log_level_argument(parser, log_level)
    if metrics_of is not None:
        add_metrics_out_argument(parser, metrics_of)

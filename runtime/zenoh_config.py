"""One Zenoh configuration helper for every heform process (router, edge, agent, sim, up, bench).

Every program takes the same three flags: ``--connect ENDPOINT`` and ``--listen ENDPOINT``
(repeatable) and ``--zenoh-config FILE`` (a JSON5 Zenoh configuration). Precedence: built-in
defaults < the file < the flags. Built-in defaults:

* mode ``client`` (``router`` for ``heform router``) unless the file sets ``mode``;
* multicast AND gossip scouting OFF unless the file sets them: the live system is a hub around
  one router with explicit endpoints, so nothing should ever discover or join a stranger;
* a client connects to ``tcp/127.0.0.1:7447`` and a router listens there unless the file or a
  flag gives endpoints.

Every session keeps zenoh's stock shared-memory pool (16 MiB). zenoh moves a message between
processes of one host through the *sender's* pool and copies one that does not fit through the
socket instead (3× slower on loopback for a 26 MB step request), so an agent puts its large
messages from a pool of its own (``agent_client/shm.py``) rather than enlarging zenoh's: one
pool per agent in /dev/shm, not two. ``open_session(defaults=…)`` sets other keys a file
leaves unset (the edge's receive limit, ``edge_server/limits.py``).

    >>> cfg = build_config(ZenohOptions(connect=("tcp/127.0.0.1:9000",)))
    >>> [cfg.get_json(k) for k in ("mode", "connect/endpoints", "scouting/multicast/enabled")]
    ['"client"', '["tcp/127.0.0.1:9000"]', 'false']
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, Literal

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger("heform.zenoh")

Mode = Literal["client", "peer", "router"]

DEFAULT_ENDPOINT: Final[str] = "tcp/127.0.0.1:7447"
# Keys the helper turns off when the file leaves them unset (null in zenoh's Config).
SCOUTING_KEYS: Final[tuple[str, ...]] = ("scouting/multicast/enabled", "scouting/gossip/enabled")
# A client started a moment before its router retries this often (seconds).
OPEN_RETRY_PERIOD: Final[float] = 0.1


class ZenohConfigError(ValueError):
    """A configuration file or endpoint that zenoh refuses."""


@dataclass(frozen=True)
class ZenohOptions:
    """What the shared flags carry: endpoints and an optional config file."""

    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: Path | None = None

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> ZenohOptions:
        """Read the shared flags from a parsed namespace."""
        file = getattr(args, "zenoh_config", None)
        return cls(
            connect=tuple(getattr(args, "connect", None) or ()),
            listen=tuple(getattr(args, "listen", None) or ()),
            config_file=Path(file) if file else None,
        )

    def to_argv(self) -> list[str]:
        """The same options as command-line flags (for child processes)."""
        argv: list[str] = []
        for e in self.connect:
            argv += ["--connect", e]
        for e in self.listen:
            argv += ["--listen", e]
        if self.config_file is not None:
            argv += ["--zenoh-config", str(self.config_file)]
        return argv


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """Register --connect, --listen and --zenoh-config (the same on every program)."""
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--connect", action="append", default=None, metavar="ENDPOINT",
        help=f"endpoint to connect to, repeatable (client default {DEFAULT_ENDPOINT})",
    )  # fmt: skip
    group.add_argument(
        "--listen", action="append", default=None, metavar="ENDPOINT",
        help=f"endpoint to listen on, repeatable (router default {DEFAULT_ENDPOINT})",
    )  # fmt: skip
    group.add_argument(
        "--zenoh-config", default=None, metavar="FILE",
        help="zenoh JSON5 configuration file; flags override it",
    )  # fmt: skip


def _is_unset(config: zenoh.Config, key: str) -> bool:
    """True when ``key`` holds zenoh's built-in default (null or the stock value)."""
    import zenoh

    value = json.loads(config.get_json(key))
    return value is None or value == json.loads(zenoh.Config().get_json(key))


def _insert(config: zenoh.Config, key: str, value: Any) -> None:
    """config[key] = value, with a readable error."""
    try:
        config.insert_json5(key, json.dumps(value))
    except Exception as exc:  # zenoh raises ZError; keep the key in the message
        raise ZenohConfigError(f"zenoh config {key} = {value!r}: {exc}") from None


def build_config(
    options: ZenohOptions, mode: Mode = "client", defaults: Mapping[str, Any] | None = None
) -> zenoh.Config:
    """zenoh.Config from defaults, the file and the flags (in that order of precedence).

    ``defaults`` are a program's own settings (key → value) for keys the file leaves unset.
    """
    import zenoh

    if options.config_file is not None:
        if not options.config_file.is_file():
            raise ZenohConfigError(f"zenoh config file {options.config_file} does not exist")
        try:
            config = zenoh.Config.from_file(str(options.config_file))
        except Exception as exc:
            raise ZenohConfigError(f"zenoh config {options.config_file}: {exc}") from None
    else:
        config = zenoh.Config()
    if _is_unset(config, "mode"):
        _insert(config, "mode", mode)
    effective: str = json.loads(config.get_json("mode"))
    for key in SCOUTING_KEYS:
        if json.loads(config.get_json(key)) is None:
            _insert(config, key, False)
    if options.listen:
        _insert(config, "listen/endpoints", list(options.listen))
    elif effective == "router" and _is_unset(config, "listen/endpoints"):
        _insert(config, "listen/endpoints", [DEFAULT_ENDPOINT])
    if options.connect:
        _insert(config, "connect/endpoints", list(options.connect))
    elif effective == "client" and _is_unset(config, "connect/endpoints"):
        _insert(config, "connect/endpoints", [DEFAULT_ENDPOINT])
    for key, value in (defaults or {}).items():
        if _is_unset(config, key):
            _insert(config, key, value)
    return config


def describe(config: zenoh.Config) -> str:
    """One log line: mode, endpoints and scouting."""
    keys = ("mode", "connect/endpoints", "listen/endpoints", *SCOUTING_KEYS)
    return ", ".join(f"{k}={config.get_json(k)}" for k in keys)


def open_session(
    options: ZenohOptions,
    mode: Mode = "client",
    *,
    timeout_s: float = 10.0,
    stop: threading.Event | None = None,
    defaults: Mapping[str, Any] | None = None,
) -> zenoh.Session:
    """Open a session, retrying for up to ``timeout_s`` while the router is not yet up."""
    import zenoh

    deadline = time.monotonic() + max(0.0, timeout_s)
    waiter = stop or threading.Event()
    while True:
        config = build_config(options, mode, defaults)  # a Config is consumed by zenoh.open
        try:
            session = zenoh.open(config)
        except zenoh.ZError as exc:
            if time.monotonic() >= deadline or waiter.is_set():
                raise ZenohConfigError(f"cannot open zenoh session: {exc}") from None
            waiter.wait(OPEN_RETRY_PERIOD)
            continue
        log.debug("zenoh session %s open: %s", session.zid(), describe(build_config(options, mode)))
        return session


def endpoints_argv(connect: Sequence[str]) -> list[str]:
    """``--connect E`` for each endpoint: how a parent points its children at the router."""
    return [arg for e in connect for arg in ("--connect", e)]

"""The ``--rerun MODE`` flag every heform process takes, and the recording id they share.

Modes: ``auto`` (spawn with a display, else web), ``spawn``, ``web[:PORT]``, ``save:PATH``,
``connect[:URL]``, ``off``; what each does is :mod:`runtime.rerun_sink`'s docstring. The
recording id comes from ``--rerun-recording-id``, else ``$HEFORM_RERUN_RECORDING_ID``, else a
fresh UUID, so that every process of one run logs into one recording.
"""

from __future__ import annotations

import argparse
import os
import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Final, Literal

APP_ID: Final[str] = "heform"
RECORDING_ID_ENV: Final[str] = "HEFORM_RERUN_RECORDING_ID"
RERUN_MODE_ENV: Final[str] = "HEFORM_RERUN"
MODE_KINDS: Final[tuple[str, ...]] = ("auto", "spawn", "web", "save", "connect", "off")
DEFAULT_MODE: Final[str] = "auto"

ModeKind = Literal["auto", "spawn", "web", "save", "connect", "off"]


class RerunModeError(ValueError):
    """A ``--rerun`` value that is not one of the documented modes."""


@dataclass(frozen=True, slots=True)
class RerunMode:
    """A parsed ``--rerun`` value: kind plus its argument (path, url or web port)."""

    kind: ModeKind
    path: Path | None = None
    url: str | None = None
    web_port: int | None = None

    def __str__(self) -> str:
        """The flag text that parses back to this mode."""
        if self.kind == "save":
            return f"save:{self.path}"
        if self.kind == "connect" and self.url is not None:
            return f"connect:{self.url}"
        if self.kind == "web" and self.web_port is not None:
            return f"web:{self.web_port}"
        return self.kind

    def resolved(self, env: Mapping[str, str] | None = None) -> RerunMode:
        """``auto`` made concrete: spawn with a display, web without."""
        if self.kind != "auto":
            return self
        return RerunMode("spawn") if has_display(env) else RerunMode("web")


def parse_rerun_mode(text: str) -> RerunMode:
    """Parse ``spawn|web[:PORT]|save:PATH|connect[:URL]|off|auto`` (RerunModeError otherwise)."""
    if not isinstance(text, str):
        raise RerunModeError(f"rerun mode must be a string, got {text!r}")
    raw = text.strip()
    kind, sep, arg = raw.partition(":")
    kind = kind.lower()
    if kind not in MODE_KINDS:
        raise RerunModeError(
            f"unknown rerun mode {text!r}: use spawn, web[:PORT], save:PATH, connect[:URL],"
            " off or auto"
        )
    if kind in ("auto", "spawn", "off"):
        if sep:
            raise RerunModeError(f"rerun mode {kind!r} takes no argument, got {text!r}")
        return RerunMode(kind)  # type: ignore[arg-type]
    if kind == "save":
        if not arg.strip():
            raise RerunModeError(f"rerun mode save needs a path: save:PATH, got {text!r}")
        return RerunMode("save", path=Path(arg.strip()))
    if kind == "connect":
        if not sep:
            return RerunMode("connect")
        url = arg.strip()
        if not url.startswith(("rerun://", "rerun+http://", "rerun+https://")):
            raise RerunModeError(
                f"rerun connect URL must start with rerun+http://, rerun+https:// or rerun://,"
                f" got {url!r}"
            )
        return RerunMode("connect", url=url)
    # web
    if not sep:
        return RerunMode("web")
    try:
        port = int(arg.strip())
    except ValueError:
        raise RerunModeError(f"rerun web port must be an integer, got {arg!r}") from None
    if not 0 <= port <= 65535:
        raise RerunModeError(f"rerun web port must be in 0..65535, got {port}")
    return RerunMode("web", web_port=port)


def has_display(env: Mapping[str, str] | None = None) -> bool:
    """Whether a native viewer window can open ($DISPLAY or $WAYLAND_DISPLAY set)."""
    e = os.environ if env is None else env
    return bool(e.get("DISPLAY") or e.get("WAYLAND_DISPLAY"))


def resolve_recording_id(value: str | None = None, env: Mapping[str, str] | None = None) -> str:
    """The shared recording id: the flag, else $HEFORM_RERUN_RECORDING_ID, else a new UUID."""
    e = os.environ if env is None else env
    for candidate in (value, e.get(RECORDING_ID_ENV)):
        if candidate and candidate.strip():
            return candidate.strip()
    return str(uuid.uuid4())


def save_path_for(path: str | Path, process: str | None = None) -> Path:
    """The .rrd file process ``process`` writes for ``save:PATH`` (None: PATH itself)."""
    p = Path(path)
    if not process:
        return p
    suffix = p.suffix or ".rrd"
    return p.with_name(f"{p.stem if p.suffix else p.name}.{process}{suffix}")


def agent_process(agent: int) -> str:
    """Process name of agent ``agent`` (0-based) for save paths: ``agent1``, ``agent2``…"""
    return f"agent{agent + 1}"


def add_rerun_arguments(parser: argparse.ArgumentParser) -> None:
    """Register ``--rerun MODE`` and ``--rerun-recording-id ID`` (the same on every program)."""
    group = parser.add_argument_group("rerun")
    group.add_argument(
        "--rerun", default=None, metavar="MODE", type=_mode_arg,
        help="rerun output: auto (default: spawn with a display, else web), spawn, web[:PORT],"
        " save:PATH, connect[:URL] or off; default from $HEFORM_RERUN",
    )  # fmt: skip
    group.add_argument(
        "--rerun-recording-id", default=None, metavar="ID",
        help=f"recording id shared by all processes of a run (default ${RECORDING_ID_ENV}, else"
        " a new UUID)",
    )  # fmt: skip


def _mode_arg(text: str) -> RerunMode:
    """argparse type: RerunModeError becomes a usage error."""
    try:
        return parse_rerun_mode(text)
    except RerunModeError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def mode_from_args(args: argparse.Namespace, env: Mapping[str, str] | None = None) -> RerunMode:
    """The mode given by ``--rerun``, else $HEFORM_RERUN, else auto."""
    mode = getattr(args, "rerun", None)
    if isinstance(mode, RerunMode):
        return mode
    if isinstance(mode, str):
        return parse_rerun_mode(mode)
    e = os.environ if env is None else env
    return parse_rerun_mode(e.get(RERUN_MODE_ENV) or DEFAULT_MODE)

"""The agent's trust list: the edge public keys whose signed replies it acts on.

A trust file holds one ``ed25519:<64 hex digits>`` line per trusted edge key (``#`` comments
and blank lines allowed): one line per replica, or one line for a key all replicas share.
``heform edge --signing-key PATH`` writes ``PATH.pub`` in this format; ``heform up`` makes one
key per edge and a trust file for its agents. The file is public, but it decides whom the agent
obeys: it must not be writable by group or others.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Iterable
from pathlib import Path
from typing import Final

from protocol.auth import AuthError, TrustedEdges, parse_trust_text

_MAX_TRUST_FILE: Final = 64 * 1024


class TrustFileError(AuthError):
    """The trust file is missing, unsafe or names no valid edge key."""


def load_trust_file(path: Path) -> TrustedEdges:
    """The keys of ``path`` (regular file, not a symlink, not group/other-writable)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
    except FileNotFoundError:
        raise TrustFileError(f"{path}: no such trust file") from None
    except OSError as exc:
        raise TrustFileError(f"cannot open trust file {path}: {exc.strerror}") from None
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        if not stat.S_ISREG(st.st_mode):
            raise TrustFileError(f"{path} is not a regular file")
        if st.st_mode & 0o022:
            raise TrustFileError(
                f"{path} is writable by group/others (mode {stat.S_IMODE(st.st_mode):o}):"
                f" anyone who can edit it picks whom the agent obeys; chmod go-w {path}"
            )
        data = f.read(_MAX_TRUST_FILE + 1)
    if len(data) > _MAX_TRUST_FILE:
        raise TrustFileError(f"{path} is larger than {_MAX_TRUST_FILE} bytes")
    try:
        return parse_trust_text(data.decode("utf-8"))
    except (UnicodeDecodeError, AuthError) as exc:
        raise TrustFileError(f"{path}: {exc}") from None


def write_trust_file(path: Path, keys: Iterable[str]) -> None:
    """Write ``ed25519:<hex>`` keys to ``path`` (0644), one per line."""
    lines = ["# edge public keys this fleet's agents trust (heform up)", *keys]
    path.write_text("\n".join(lines) + "\n")
    path.chmod(0o644)

"""The agent's trust list: the edge public keys whose signed replies it acts on.

A trust file holds one ``ed25519:<64 hex digits>`` line per trusted edge key (``#`` comments
and blank lines allowed): one line per replica, or one line for a key all replicas share.
``heform edge --signing-key PATH`` writes ``PATH.pub`` in this format; ``heform up`` makes one
key per edge and a trust file for its agents. The file is public, but it decides whom the agent
obeys: it must not be writable by group or others.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Final

from protocol.auth import AuthError, TrustedEdges, parse_trust_text
from runtime.private_files import WRITE_BITS, FilePolicy, read_private

_MAX_TRUST_FILE: Final = 64 * 1024


class TrustFileError(AuthError):
    """The trust file is missing, unsafe or names no valid edge key."""


#: public, but it decides whom the agent obeys: nobody else may write it or its directory
POLICY: Final = FilePolicy(
    what="trust file",
    error=TrustFileError,
    forbidden_bits=WRITE_BITS,
    max_bytes=_MAX_TRUST_FILE,
    mode=0o644,
    root_may_own=True,
    fix_mode="chmod go-w",
)


def load_trust_file(path: Path) -> TrustedEdges:
    """The keys of ``path`` (checked as runtime/private_files.py says; 0644 is fine)."""
    data = read_private(Path(path), POLICY)
    try:
        return parse_trust_text(data.decode("utf-8"))
    except (UnicodeDecodeError, AuthError) as exc:
        raise TrustFileError(f"{path}: {exc}") from None


def write_trust_file(path: Path, keys: Iterable[str]) -> None:
    """Write ``ed25519:<hex>`` keys to ``path`` (0644), one per line."""
    lines = ["# edge public keys this fleet's agents trust (heform up)", *keys]
    path.write_text("\n".join(lines) + "\n")
    path.chmod(0o644)

"""The agent's optional local key file: 32 secret bytes from which its LWE key is derived.

Key material never leaves the agent's process except into this file, which is created with
mode 0600 (owner read/write only) and refused on read if anyone else may read or write it —
the ssh rule. With the same file an agent restarts with the same secret key and evaluation
keys (hence the same key_set_id), so the edge's cached registration stays valid.

The file is opened, checked and created as :mod:`runtime.private_files` says (directory and
file checked with ``fstat`` on the descriptors actually read, ``O_NOFOLLOW``, exclusive 0600
creation; keep key files in a private directory, ``chmod 700 DIR``). Every refusal is a
:class:`KeyFileError` whose message says what to fix.

Only the key derivation is deterministic: after the key and evaluation keys are made, the
agent's random stream is re-keyed from the OS (see :class:`KeyThenFreshRng`), so encryption
randomness never repeats across restarts (repeating it would leak plaintext differences).

    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "agent0.key"
    >>> seed = load_or_create(p, agent_id=0, param_set="paper")
    >>> oct(p.stat().st_mode & 0o777), load_or_create(p, agent_id=0, param_set="paper") == seed
    ('0o600', True)
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Final

from protocol.crypto.rng import CryptoRng
from runtime.private_files import (
    FilePolicy,
    create_private,
    open_directory,
    open_error,
    read_at,
    read_or_create,
    read_private,
)

KEY_FILE_VERSION: Final[int] = 1
KEY_FILE_TYPE: Final[str] = "heform-agent-key"
SEED_BYTES: Final[int] = 32
FILE_MODE: Final[int] = 0o600
# A key file is ~150 bytes; anything much larger is not one (and is not read whole).
MAX_FILE_BYTES: Final[int] = 4096


class KeyFileError(ValueError):
    """A key file that is unsafe (permissions, owner, type, directory), malformed or for
    another agent/parameter set."""


POLICY: Final = FilePolicy(
    what="key file", error=KeyFileError, max_bytes=MAX_FILE_BYTES, mode=FILE_MODE
)


class KeyThenFreshRng(CryptoRng):
    """A stream that is deterministic (from the key file's seed) until :meth:`refresh`."""

    __slots__ = ()

    def refresh(self) -> None:
        """Re-key from os.urandom: every draw from now on is fresh randomness."""
        CryptoRng.__init__(self)


def check_permissions(path: Path) -> None:
    """Refuse a key file, or its directory, that someone else may access or swap.

    Opens both without following links and checks them with ``fstat``; :func:`read_seed` makes
    the same checks on the descriptor it reads from; this is for callers that only check.
    """
    path = Path(path)
    with open_directory(path, POLICY) as dfd:
        try:
            read_at(path, dfd, POLICY)
        except OSError as exc:
            raise open_error(path, exc, POLICY) from None


def _parse(path: Path, data: bytes, *, agent_id: int, param_set: str) -> bytes:
    try:
        doc = json.loads(data.decode())
        seed = bytes.fromhex(doc["seed"])
        ok = (
            doc.get("v") == KEY_FILE_VERSION
            and doc.get("type") == KEY_FILE_TYPE
            and len(seed) == SEED_BYTES
        )
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise KeyFileError(f"key file {path} is not a heform key file: {exc}") from None
    if not ok:
        raise KeyFileError(f"key file {path} is not a version {KEY_FILE_VERSION} heform key file")
    if doc.get("agent_id") != agent_id or doc.get("param_set") != param_set:
        raise KeyFileError(
            f"key file {path} belongs to agent {doc.get('agent_id')} with parameter set"
            f" {doc.get('param_set')!r}, not agent {agent_id} with {param_set!r}"
        )
    return seed


def read_seed(path: Path, *, agent_id: int, param_set: str) -> bytes:
    """The seed in an existing key file, after the directory, permission and identity checks."""
    path = Path(path)
    return _parse(path, read_private(path, POLICY), agent_id=agent_id, param_set=param_set)


def _document(seed: bytes, *, agent_id: int, param_set: str) -> bytes:
    doc = {
        "v": KEY_FILE_VERSION,
        "type": KEY_FILE_TYPE,
        "agent_id": agent_id,
        "param_set": param_set,
        "seed": seed.hex(),
    }
    return json.dumps(doc).encode()


def write_seed(path: Path, seed: bytes, *, agent_id: int, param_set: str) -> None:
    """Create a new key file with mode 0600 from the first byte on; never overwrites one."""
    create_private(Path(path), _document(seed, agent_id=agent_id, param_set=param_set), POLICY)


def load_or_create(path: Path, *, agent_id: int, param_set: str) -> bytes:
    """The key file's seed; a new file with a fresh seed if none exists (no check-then-open)."""
    path = Path(path)
    seed = os.urandom(SEED_BYTES)
    data, created = read_or_create(
        path, lambda: _document(seed, agent_id=agent_id, param_set=param_set), POLICY
    )
    return seed if created else _parse(path, data, agent_id=agent_id, param_set=param_set)

"""The agent's optional local key file: 32 secret bytes from which its LWE key is derived.

Key material never leaves the agent's process except into this file, which is created with
mode 0600 (owner read/write only) and refused on read if anyone else may read or write it —
the ssh rule. With the same file an agent restarts with the same secret key and evaluation
keys (hence the same key_set_id), so the edge's cached registration stays valid.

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
import stat
from pathlib import Path
from typing import Final

from protocol.crypto.rng import CryptoRng

KEY_FILE_VERSION: Final[int] = 1
KEY_FILE_TYPE: Final[str] = "heform-agent-key"
SEED_BYTES: Final[int] = 32
# Permission bits that must be clear: nobody but the owner may read or write the file.
FORBIDDEN_MODE_BITS: Final[int] = stat.S_IRWXG | stat.S_IRWXO
FILE_MODE: Final[int] = 0o600


class KeyFileError(ValueError):
    """A key file that is unsafe (permissions), malformed or for another agent/parameter set."""


class KeyThenFreshRng(CryptoRng):
    """A stream that is deterministic (from the key file's seed) until :meth:`refresh`."""

    __slots__ = ()

    def refresh(self) -> None:
        """Re-key from os.urandom: every draw from now on is fresh randomness."""
        CryptoRng.__init__(self)


def check_permissions(path: Path) -> None:
    """Refuse a key file that group or others may access, or that is not a regular file."""
    st = path.lstat()
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"key file {path} is not a regular file")
    if st.st_mode & FORBIDDEN_MODE_BITS:
        raise KeyFileError(
            f"key file {path} has permissions {oct(st.st_mode & 0o777)}; it must not be"
            f" accessible by group or others (chmod 600 {path})"
        )
    if hasattr(os, "getuid") and st.st_uid != os.getuid():
        raise KeyFileError(f"key file {path} is owned by uid {st.st_uid}, not by this user")


def read_seed(path: Path, *, agent_id: int, param_set: str) -> bytes:
    """The seed in an existing key file, after the permission and identity checks."""
    check_permissions(path)
    try:
        doc = json.loads(path.read_text())
        seed = bytes.fromhex(doc["seed"])
        ok = (
            doc.get("v") == KEY_FILE_VERSION
            and doc.get("type") == KEY_FILE_TYPE
            and len(seed) == SEED_BYTES
        )
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise KeyFileError(f"key file {path} is not a heform key file: {exc}") from None
    if not ok:
        raise KeyFileError(f"key file {path} is not a version {KEY_FILE_VERSION} heform key file")
    if doc.get("agent_id") != agent_id or doc.get("param_set") != param_set:
        raise KeyFileError(
            f"key file {path} belongs to agent {doc.get('agent_id')} with parameter set"
            f" {doc.get('param_set')!r}, not agent {agent_id} with {param_set!r}"
        )
    return seed


def write_seed(path: Path, seed: bytes, *, agent_id: int, param_set: str) -> None:
    """Create the key file with mode 0600 from the first byte on (never world-readable)."""
    doc = {
        "v": KEY_FILE_VERSION,
        "type": KEY_FILE_TYPE,
        "agent_id": agent_id,
        "param_set": param_set,
        "seed": seed.hex(),
    }
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    # O_EXCL + mode: the file is created 0600 (umask can only remove bits), never chmod-ed later.
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, FILE_MODE)
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(doc, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def load_or_create(path: Path, *, agent_id: int, param_set: str) -> bytes:
    """The key file's seed; a new file with a fresh seed if none exists."""
    path = Path(path)
    if path.exists() or path.is_symlink():
        return read_seed(path, agent_id=agent_id, param_set=param_set)
    seed = os.urandom(SEED_BYTES)
    write_seed(path, seed, agent_id=agent_id, param_set=param_set)
    return seed

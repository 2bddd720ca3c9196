"""The edge's reply-signing key on disk, and the request fields its signatures name.

The key is the only secret an edge holds: whoever has it can answer for this edge (see
docs/reliability.md, "Authenticated replies"). It is a PKCS#8 PEM Ed25519 private key, kept
0600; its public half is written beside it as ``PATH.pub`` (one ``ed25519:<hex>`` line, the
format of an agent's ``--trust`` file).
"""

from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import Final

from protocol.auth import AuthError, EdgeSigner, format_public_key, peek_key_set_id

__all__ = [
    "SigningKeyError",
    "create_signing_key",
    "load_or_create_signing_key",
    "load_signing_key",
    "peek_key_set_id",
    "public_key_path",
]

_MAX_KEY_FILE: Final = 4096


class SigningKeyError(AuthError):
    """The signing key file is missing, unsafe or not an Ed25519 PEM key."""


def public_key_path(path: Path) -> Path:
    """Where the public half of ``path`` is written: ``PATH.pub``."""
    return path.with_name(path.name + ".pub")


def create_signing_key(path: Path) -> EdgeSigner:
    """Make a fresh key at ``path`` (0600, must not exist) and ``PATH.pub``; return it."""
    signer = EdgeSigner.generate()
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC
    try:
        fd = os.open(path, flags, 0o600)
    except FileExistsError:
        raise SigningKeyError(f"{path} exists already") from None
    except OSError as exc:
        raise SigningKeyError(f"cannot create {path}: {exc.strerror}") from None
    with os.fdopen(fd, "wb") as f:
        f.write(signer.to_pem())
    public_key_path(path).write_text(format_public_key(signer.public_key) + "\n")
    return signer


def load_signing_key(path: Path) -> EdgeSigner:
    """Read the key at ``path``: a regular file of ours, no group/other access, not a link."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
    except FileNotFoundError:
        raise SigningKeyError(f"{path}: no such signing key file") from None
    except OSError as exc:
        raise SigningKeyError(f"cannot open {path}: {exc.strerror} (a symlink?)") from None
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        if not stat.S_ISREG(st.st_mode):
            raise SigningKeyError(f"{path} is not a regular file")
        if st.st_uid != os.getuid():
            raise SigningKeyError(f"{path} belongs to another user")
        if st.st_mode & 0o077:
            raise SigningKeyError(
                f"{path} is accessible to group/others (mode {stat.S_IMODE(st.st_mode):o}):"
                f" chmod 600 {path}"
            )
        data = f.read(_MAX_KEY_FILE + 1)
    if len(data) > _MAX_KEY_FILE:
        raise SigningKeyError(f"{path} is too large for a signing key")
    try:
        return EdgeSigner.from_pem(data)
    except AuthError as exc:
        raise SigningKeyError(f"{path}: {exc}") from None


def load_or_create_signing_key(path: Path) -> EdgeSigner:
    """The key at ``path``, made (with ``PATH.pub``) if the file does not exist yet."""
    if not os.path.lexists(path):
        try:
            return create_signing_key(path)
        except SigningKeyError:
            if not os.path.lexists(path):
                raise
            # another process made it between the check and the create: read theirs
    return load_signing_key(path)

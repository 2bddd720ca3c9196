"""The edge's reply-signing key on disk, and the request fields its signatures name.

The key is the only secret an edge holds: whoever has it can answer for this edge (see
docs/reliability.md, "Authenticated replies"). It is a PKCS#8 PEM Ed25519 private key, kept
0600; its public half is written beside it as ``PATH.pub`` (one ``ed25519:<hex>`` line, the
format of an agent's ``--trust`` file).
"""

from __future__ import annotations

from pathlib import Path
from typing import Final

from protocol.auth import AuthError, EdgeSigner, format_public_key, peek_key_set_id
from runtime.private_files import FilePolicy, create_private, read_or_create, read_private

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


#: the signing key is a secret: as an agent's key file (runtime/private_files.py)
POLICY: Final = FilePolicy(what="signing key", error=SigningKeyError, max_bytes=_MAX_KEY_FILE)


def _write_public(signer: EdgeSigner, path: Path) -> None:
    """The key's public half beside it, as a trust-file line (``PATH.pub``)."""
    public_key_path(path).write_text(format_public_key(signer.public_key) + "\n")


def _parse(path: Path, data: bytes) -> EdgeSigner:
    try:
        return EdgeSigner.from_pem(data)
    except AuthError as exc:
        raise SigningKeyError(f"{path}: {exc}") from None


def create_signing_key(path: Path) -> EdgeSigner:
    """Make a fresh key at ``path`` (0600, must not exist) and ``PATH.pub``; return it."""
    signer = EdgeSigner.generate()
    create_private(Path(path), signer.to_pem(), POLICY)
    _write_public(signer, Path(path))
    return signer


def load_signing_key(path: Path) -> EdgeSigner:
    """Read the key at ``path``: a regular file of ours, no group/other access, not a link."""
    return _parse(Path(path), read_private(Path(path), POLICY))


def load_or_create_signing_key(path: Path) -> EdgeSigner:
    """The key at ``path``, made (with ``PATH.pub``) if the file does not exist yet."""
    path = Path(path)
    fresh = EdgeSigner.generate()
    data, created = read_or_create(path, fresh.to_pem, POLICY)
    if created:
        _write_public(fresh, path)
        return fresh
    return _parse(path, data)

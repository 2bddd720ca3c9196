"""edge_server/signing.py and agent_client/trust.py: the key and trust files on disk."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from agent_client.trust import TrustFileError, load_trust_file, write_trust_file
from edge_server.signing import (
    SigningKeyError,
    create_signing_key,
    load_or_create_signing_key,
    load_signing_key,
    public_key_path,
)
from protocol.auth import format_public_key


def test_a_new_key_is_private_and_its_public_half_is_a_trust_file(tmp_path: Path) -> None:
    path = tmp_path / "edge.key"
    signer = create_signing_key(path)
    assert path.stat().st_mode & 0o777 == 0o600
    assert load_signing_key(path).public_key == signer.public_key
    assert load_or_create_signing_key(path).public_key == signer.public_key
    trust = load_trust_file(public_key_path(path))
    assert list(trust.keys) == [signer.public_key]
    with pytest.raises(SigningKeyError, match="exists"):
        create_signing_key(path)


def test_unsafe_signing_keys_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "edge.key"
    create_signing_key(path)
    os.chmod(path, 0o640)
    with pytest.raises(SigningKeyError, match="chmod 600"):
        load_signing_key(path)
    os.chmod(path, 0o600)
    link = tmp_path / "link.key"
    link.symlink_to(path)
    with pytest.raises(SigningKeyError, match="symbolic link"):
        load_signing_key(link)
    with pytest.raises(SigningKeyError, match="no such"):
        load_signing_key(tmp_path / "missing.key")
    junk = tmp_path / "junk.key"
    junk.write_bytes(b"not a key")
    junk.chmod(0o600)
    with pytest.raises(SigningKeyError, match="PEM"):
        load_signing_key(junk)


def test_trust_files_writable_by_others_or_empty_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "trust.txt"
    write_trust_file(path, [format_public_key(bytes(range(32)))])
    assert len(load_trust_file(path)) == 1
    os.chmod(path, 0o666)
    with pytest.raises(TrustFileError, match=r"writable by group or others .*chmod go-w"):
        load_trust_file(path)
    path.write_text("# nothing\n")
    path.chmod(0o644)
    with pytest.raises(TrustFileError, match="names no edge key"):
        load_trust_file(path)
    with pytest.raises(TrustFileError, match="no such"):
        load_trust_file(tmp_path / "none.txt")


def test_key_and_trust_files_refuse_a_directory_others_can_write(tmp_path: Path) -> None:
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    with pytest.raises(SigningKeyError, match="chmod go-w"):
        create_signing_key(shared / "edge.key")
    assert not (shared / "edge.key").exists()
    (shared / "trust.txt").write_text(format_public_key(bytes(32)) + "\n")
    with pytest.raises(TrustFileError, match=r"directory .* group or others"):
        load_trust_file(shared / "trust.txt")


def test_a_signing_key_swapped_for_a_link_is_not_followed(tmp_path: Path) -> None:
    real = tmp_path / "real.key"
    create_signing_key(real)
    path = tmp_path / "edge.key"
    path.symlink_to(real)
    with pytest.raises(SigningKeyError, match="symbolic link"):
        load_or_create_signing_key(path)

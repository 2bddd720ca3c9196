"""The agent's optional local key file: 32 secret bytes from which its LWE key is derived.

Key material never leaves the agent's process except into this file, which is created with
mode 0600 (owner read/write only) and refused on read if anyone else may read or write it —
the ssh rule. With the same file an agent restarts with the same secret key and evaluation
keys (hence the same key_set_id), so the edge's cached registration stays valid.

Checks are made on what is actually opened, never on a path that is opened afterwards:

* the containing directory is opened with ``O_NOFOLLOW | O_DIRECTORY`` and ``fstat``-ed: it must
  not be a symbolic link, must be owned by this user or root and must not be group- or
  world-writable (whoever may write the directory may swap the file: no exception for sticky
  directories such as /tmp — keep key files in a private directory, ``chmod 700 DIR``);
* the key file is opened relative to that directory descriptor with ``O_NOFOLLOW`` and
  ``fstat``-ed: a regular file (not a symbolic link), owned by this user, without any group or
  other permission bit; the bytes are read from that same descriptor;
* a new file is created with ``O_CREAT | O_EXCL | O_NOFOLLOW`` and mode 0600, so it is never
  accessible to others, never written through a link and never overwrites an existing key.

Only the immediate directory is checked, not its ancestors. Every refusal is a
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

import errno
import json
import os
import stat
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Final

from protocol.crypto.rng import CryptoRng

KEY_FILE_VERSION: Final[int] = 1
KEY_FILE_TYPE: Final[str] = "heform-agent-key"
SEED_BYTES: Final[int] = 32
# Permission bits that must be clear: nobody but the owner may read or write the file.
FORBIDDEN_MODE_BITS: Final[int] = stat.S_IRWXG | stat.S_IRWXO
# Permission bits that must be clear on the containing directory: nobody else may add,
# remove or rename its entries (the sticky bit does not lift this rule).
FORBIDDEN_DIR_BITS: Final[int] = stat.S_IWGRP | stat.S_IWOTH
FILE_MODE: Final[int] = 0o600
# A key file is ~150 bytes; anything much larger is not one (and is not read whole).
MAX_FILE_BYTES: Final[int] = 4096
# O_NONBLOCK: opening a FIFO planted under the key's name must not hang (fstat refuses it).
_READ_FLAGS: Final[int] = os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK
_CREATE_FLAGS: Final[int] = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC
_DIR_FLAGS: Final[int] = os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC


class KeyFileError(ValueError):
    """A key file that is unsafe (permissions, owner, type, directory), malformed or for
    another agent/parameter set."""


class KeyThenFreshRng(CryptoRng):
    """A stream that is deterministic (from the key file's seed) until :meth:`refresh`."""

    __slots__ = ()

    def refresh(self) -> None:
        """Re-key from os.urandom: every draw from now on is fresh randomness."""
        CryptoRng.__init__(self)


def _uid() -> int | None:
    return os.getuid() if hasattr(os, "getuid") else None


def check_directory_stat(directory: Path, st: os.stat_result) -> None:
    """Refuse a containing directory that someone else could write to (``fstat`` result)."""
    if not stat.S_ISDIR(st.st_mode):
        raise KeyFileError(f"key file directory {directory} is not a directory")
    uid = _uid()
    if uid is not None and st.st_uid not in (uid, 0):
        raise KeyFileError(
            f"key file directory {directory} is owned by uid {st.st_uid}, not by this user or"
            " root; keep the key file in a directory of your own"
        )
    if st.st_mode & FORBIDDEN_DIR_BITS:
        raise KeyFileError(
            f"key file directory {directory} has permissions {oct(st.st_mode & 0o7777)}: group"
            " or others may replace the key file in it; use a private directory"
            f" (chmod go-w {directory}, or move the key file to a directory with mode 700)"
        )


def check_file_stat(path: Path, st: os.stat_result) -> None:
    """Refuse a key file (``fstat`` of the open descriptor) that others may access."""
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"key file {path} is not a regular file; remove it or pick another path")
    uid = _uid()
    if uid is not None and st.st_uid != uid:
        raise KeyFileError(
            f"key file {path} is owned by uid {st.st_uid}, not by this user (uid {uid});"
            " an agent only uses a key file of its own"
        )
    if st.st_mode & FORBIDDEN_MODE_BITS:
        raise KeyFileError(
            f"key file {path} has permissions {oct(st.st_mode & 0o777)}; it must not be"
            f" accessible by group or others (chmod 600 {path})"
        )


@contextmanager
def _open_directory(path: Path) -> Iterator[int]:
    """A descriptor of ``path``'s directory, after :func:`check_directory_stat`."""
    directory = path.parent
    try:
        fd = os.open(directory, _DIR_FLAGS)
    except OSError as exc:
        if exc.errno in (errno.ELOOP, errno.ENOTDIR) and directory.is_symlink():
            raise KeyFileError(
                f"key file directory {directory} is a symbolic link; give the real directory"
                f" ({directory.resolve()}) in the key file path"
            ) from None
        raise KeyFileError(f"key file directory {directory}: {exc.strerror}") from None
    try:
        check_directory_stat(directory, os.fstat(fd))
        yield fd
    finally:
        os.close(fd)


def _refuse_open_error(path: Path, exc: OSError) -> KeyFileError:
    if exc.errno == errno.ELOOP:
        return KeyFileError(
            f"key file {path} is a symbolic link; key files are never followed through links"
            " (replace the link by the file itself)"
        )
    return KeyFileError(f"key file {path}: {exc.strerror}")


def check_permissions(path: Path) -> None:
    """Refuse a key file, or its directory, that someone else may access or swap.

    Opens both without following links and checks them with ``fstat``. :func:`read_seed` makes
    the same checks on the descriptor it reads from; this is for callers that only check.
    """
    path = Path(path)
    with _open_directory(path) as dfd:
        try:
            fd = os.open(path.name, _READ_FLAGS, dir_fd=dfd)
        except OSError as exc:
            raise _refuse_open_error(path, exc) from None
        try:
            check_file_stat(path, os.fstat(fd))
        finally:
            os.close(fd)


def _read_checked(path: Path, dfd: int) -> bytes:
    """The bytes of the key file, read from the descriptor that passed the checks."""
    fd = os.open(path.name, _READ_FLAGS, dir_fd=dfd)  # FileNotFoundError: the caller's
    try:
        check_file_stat(path, os.fstat(fd))
        os.set_blocking(fd, True)
        chunks: list[bytes] = []
        size = 0
        while chunk := os.read(fd, MAX_FILE_BYTES + 1 - size):
            chunks.append(chunk)
            size += len(chunk)
            if size > MAX_FILE_BYTES:
                raise KeyFileError(f"key file {path} is larger than {MAX_FILE_BYTES} bytes")
        return b"".join(chunks)
    finally:
        os.close(fd)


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
    with _open_directory(path) as dfd:
        try:
            data = _read_checked(path, dfd)
        except OSError as exc:
            raise _refuse_open_error(path, exc) from None
    return _parse(path, data, agent_id=agent_id, param_set=param_set)


def _document(seed: bytes, *, agent_id: int, param_set: str) -> bytes:
    doc = {
        "v": KEY_FILE_VERSION,
        "type": KEY_FILE_TYPE,
        "agent_id": agent_id,
        "param_set": param_set,
        "seed": seed.hex(),
    }
    return json.dumps(doc).encode()


def _create(path: Path, dfd: int, data: bytes) -> None:
    """Create the key file (FileExistsError if anything, even a dangling link, has the name)."""
    # O_EXCL + mode: the file is created 0600 (umask can only remove bits), never chmod-ed;
    # O_EXCL also refuses to create through a symbolic link, O_NOFOLLOW says so twice.
    fd = os.open(path.name, _CREATE_FLAGS, FILE_MODE, dir_fd=dfd)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view) :]
        os.fsync(fd)
    except BaseException:
        os.close(fd)
        os.unlink(path.name, dir_fd=dfd)
        raise
    os.close(fd)
    os.fsync(dfd)  # the directory entry is durable too


def write_seed(path: Path, seed: bytes, *, agent_id: int, param_set: str) -> None:
    """Create a new key file with mode 0600 from the first byte on; never overwrites one."""
    path = Path(path)
    with _open_directory(path) as dfd:
        try:
            _create(path, dfd, _document(seed, agent_id=agent_id, param_set=param_set))
        except FileExistsError:
            raise KeyFileError(f"key file {path} already exists; it is never overwritten") from None
        except OSError as exc:
            raise KeyFileError(f"key file {path}: cannot create it: {exc.strerror}") from None


def load_or_create(path: Path, *, agent_id: int, param_set: str) -> bytes:
    """The key file's seed; a new file with a fresh seed if none exists.

    No exists-then-open window: the read is tried first, and the creation is exclusive (if
    another process created the file in between, that file is read).
    """
    path = Path(path)
    with _open_directory(path) as dfd:
        for _ in range(2):
            try:
                data = _read_checked(path, dfd)
            except FileNotFoundError:
                seed = os.urandom(SEED_BYTES)
                try:
                    _create(path, dfd, _document(seed, agent_id=agent_id, param_set=param_set))
                except FileExistsError:
                    continue  # created (or linked) meanwhile: read and check that instead
                except OSError as exc:
                    raise KeyFileError(
                        f"key file {path}: cannot create it: {exc.strerror}"
                    ) from None
                return seed
            except OSError as exc:
                raise _refuse_open_error(path, exc) from None
            return _parse(path, data, agent_id=agent_id, param_set=param_set)
    raise KeyFileError(f"key file {path} kept appearing and vanishing while being created; retry")

"""Files that decide who the process is or whom it trusts: opened so they cannot be swapped.

The agent's key file, the edge's signing key and the agent's trust file all go through here.
Checks are made on what is actually opened, never on a path that is opened afterwards:

* the containing directory is opened with ``O_NOFOLLOW | O_DIRECTORY`` and ``fstat``-ed: not a
  symbolic link, owned by this user or root, not group- or world-writable (whoever may write
  the directory may swap the file; no exception for sticky directories such as /tmp);
* the file is opened relative to that directory descriptor with ``O_NOFOLLOW`` (and
  ``O_NONBLOCK``, so a planted FIFO cannot hang the open) and ``fstat``-ed: a regular file of
  an allowed owner without the policy's forbidden permission bits; the bytes are read from
  that same descriptor, at most ``max_bytes``;
* a new file is created with ``O_CREAT | O_EXCL | O_NOFOLLOW`` and its final mode, so it is
  never accessible to others, never written through a link and never overwrites a file.

Only the immediate directory is checked, not its ancestors. Every refusal raises the policy's
error type with a message that says what to fix.
"""

from __future__ import annotations

import errno
import os
import stat
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Final

#: a secret (key file, signing key): nobody but the owner may read or write it
SECRET_BITS: Final[int] = stat.S_IRWXG | stat.S_IRWXO
#: a public file that decides trust (trust file): nobody but the owner may write it
WRITE_BITS: Final[int] = stat.S_IWGRP | stat.S_IWOTH
#: the containing directory: nobody else may add, remove or rename its entries
FORBIDDEN_DIR_BITS: Final[int] = stat.S_IWGRP | stat.S_IWOTH

_READ_FLAGS: Final[int] = os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK
_CREATE_FLAGS: Final[int] = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC
_DIR_FLAGS: Final[int] = os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC


@dataclass(frozen=True)
class FilePolicy:
    """What a kind of file must satisfy, and how its refusals are worded and typed."""

    what: str  # "key file": the messages' subject
    error: type[Exception]
    forbidden_bits: int = SECRET_BITS
    max_bytes: int = 4096
    mode: int = 0o600  # of a file this module creates
    root_may_own: bool = False  # a file root wrote (a trust file in /etc) is acceptable
    fix_mode: str = "chmod 600"


def _uid() -> int | None:
    return os.getuid() if hasattr(os, "getuid") else None


def check_directory_stat(directory: Path, st: os.stat_result, policy: FilePolicy) -> None:
    """Refuse a containing directory that someone else could write to (``fstat`` result)."""
    what = policy.what
    if not stat.S_ISDIR(st.st_mode):
        raise policy.error(f"{what} directory {directory} is not a directory")
    uid = _uid()
    if uid is not None and st.st_uid not in (uid, 0):
        raise policy.error(
            f"{what} directory {directory} is owned by uid {st.st_uid}, not by this user or"
            f" root; keep the {what} in a directory of your own"
        )
    if st.st_mode & FORBIDDEN_DIR_BITS:
        raise policy.error(
            f"{what} directory {directory} has permissions {oct(st.st_mode & 0o7777)}: group"
            f" or others may replace the {what} in it; use a private directory"
            f" (chmod go-w {directory}, or move the {what} to a directory with mode 700)"
        )


def check_file_stat(path: Path, st: os.stat_result, policy: FilePolicy) -> None:
    """Refuse a file (``fstat`` of the open descriptor) of the wrong kind, owner or mode."""
    what = policy.what
    if not stat.S_ISREG(st.st_mode):
        raise policy.error(f"{what} {path} is not a regular file; remove it or pick another path")
    uid = _uid()
    owners = (uid, 0) if policy.root_may_own else (uid,)
    if uid is not None and st.st_uid not in owners:
        raise policy.error(
            f"{what} {path} is owned by uid {st.st_uid}, not by this user (uid {uid});"
            f" only a {what} of your own is used"
        )
    if st.st_mode & policy.forbidden_bits:
        who = "accessible" if policy.forbidden_bits & stat.S_IRGRP else "writable"
        raise policy.error(
            f"{what} {path} has permissions {oct(st.st_mode & 0o777)}; it must not be"
            f" {who} by group or others ({policy.fix_mode} {path})"
        )


@contextmanager
def open_directory(path: Path, policy: FilePolicy) -> Iterator[int]:
    """A descriptor of ``path``'s directory, after :func:`check_directory_stat`."""
    directory = path.parent
    try:
        fd = os.open(directory, _DIR_FLAGS)
    except OSError as exc:
        if exc.errno in (errno.ELOOP, errno.ENOTDIR) and directory.is_symlink():
            raise policy.error(
                f"{policy.what} directory {directory} is a symbolic link; give the real"
                f" directory ({directory.resolve()}) in the {policy.what} path"
            ) from None
        raise policy.error(f"{policy.what} directory {directory}: {exc.strerror}") from None
    try:
        check_directory_stat(directory, os.fstat(fd), policy)
        yield fd
    finally:
        os.close(fd)


def open_error(path: Path, exc: OSError, policy: FilePolicy) -> Exception:
    """The policy's error for a failed open (a symbolic link gets its own explanation)."""
    if exc.errno == errno.ELOOP:
        return policy.error(
            f"{policy.what} {path} is a symbolic link; {policy.what}s are never followed"
            " through links (replace the link by the file itself)"
        )
    if exc.errno == errno.ENOENT:
        return policy.error(f"{policy.what} {path}: no such file")
    return policy.error(f"{policy.what} {path}: {exc.strerror}")


def read_at(path: Path, dfd: int, policy: FilePolicy) -> bytes:
    """The file's bytes, read from the descriptor that passed the checks (OSError passes)."""
    fd = os.open(path.name, _READ_FLAGS, dir_fd=dfd)  # FileNotFoundError: the caller's
    try:
        check_file_stat(path, os.fstat(fd), policy)
        os.set_blocking(fd, True)
        chunks: list[bytes] = []
        size = 0
        while chunk := os.read(fd, policy.max_bytes + 1 - size):
            chunks.append(chunk)
            size += len(chunk)
            if size > policy.max_bytes:
                raise policy.error(f"{policy.what} {path} is larger than {policy.max_bytes} bytes")
        return b"".join(chunks)
    finally:
        os.close(fd)


def create_at(path: Path, dfd: int, data: bytes, policy: FilePolicy) -> None:
    """Create the file (FileExistsError if anything, even a dangling link, has the name)."""
    # O_EXCL + mode: the file is created with its mode (umask can only remove bits), never
    # chmod-ed; O_EXCL also refuses to create through a symbolic link, O_NOFOLLOW says so twice.
    fd = os.open(path.name, _CREATE_FLAGS, policy.mode, dir_fd=dfd)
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


def read_private(path: Path, policy: FilePolicy) -> bytes:
    """An existing file's bytes after every check (the policy's error otherwise)."""
    path = Path(path)
    with open_directory(path, policy) as dfd:
        try:
            return read_at(path, dfd, policy)
        except OSError as exc:
            raise open_error(path, exc, policy) from None


def create_private(path: Path, data: bytes, policy: FilePolicy) -> None:
    """A new file with the policy's mode from the first byte on; never overwrites one."""
    path = Path(path)
    with open_directory(path, policy) as dfd:
        try:
            create_at(path, dfd, data, policy)
        except FileExistsError:
            raise policy.error(
                f"{policy.what} {path} already exists; it is never overwritten"
            ) from None
        except OSError as exc:
            raise policy.error(f"{policy.what} {path}: cannot create it: {exc.strerror}") from None


def read_or_create(path: Path, make: Callable[[], bytes], policy: FilePolicy) -> tuple[bytes, bool]:
    """(bytes, created): the existing file's, or a new file of ``make()`` if there is none.

    No exists-then-open window: the read is tried first and the creation is exclusive (if
    another process created the file in between, that file is read).
    """
    path = Path(path)
    with open_directory(path, policy) as dfd:
        for _ in range(2):
            try:
                return read_at(path, dfd, policy), False
            except FileNotFoundError:
                data = make()
                try:
                    create_at(path, dfd, data, policy)
                except FileExistsError:
                    continue  # created (or linked) meanwhile: read and check that instead
                except OSError as exc:
                    raise policy.error(
                        f"{policy.what} {path}: cannot create it: {exc.strerror}"
                    ) from None
                return data, True
            except OSError as exc:
                raise open_error(path, exc, policy) from None
    raise policy.error(
        f"{policy.what} {path} kept appearing and vanishing while being created; retry"
    )

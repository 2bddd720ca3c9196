"""agent_client.keyfile: what is checked is what is read (fstat on the open descriptor, no
symbolic link followed), and a key file in a directory others may write to is refused."""

from __future__ import annotations

import json
import os
import stat
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from agent_client import keyfile
from agent_client.keyfile import (
    FILE_MODE,
    KeyFileError,
    check_permissions,
    load_or_create,
    read_seed,
    write_seed,
)

PARAMS = "paper"
is_root = pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0, reason="chown")


@pytest.fixture
def keydir(tmp_path: Path) -> Path:
    """A private directory (mode 0700) for key files."""
    d = tmp_path / "keys"
    d.mkdir(mode=0o700)
    os.chmod(d, 0o700)  # whatever the umask
    return d


def _other_key(tmp_path: Path) -> tuple[Path, bytes]:
    """A valid key file for agent 0 elsewhere (what a swapped-in link would point at)."""
    d = tmp_path / "elsewhere"
    d.mkdir(mode=0o700)
    os.chmod(d, 0o700)
    seed = bytes(range(32))
    write_seed(d / "agent0.key", seed, agent_id=0, param_set=PARAMS)
    return d / "agent0.key", seed


# -- the good path --------------------------------------------------------------------------------


def test_created_0600_and_round_trips(keydir: Path) -> None:
    path = keydir / "agent0.key"
    seed = load_or_create(path, agent_id=0, param_set=PARAMS)
    st = path.lstat()
    assert stat.S_ISREG(st.st_mode) and st.st_mode & 0o777 == FILE_MODE
    assert len(seed) == 32
    assert load_or_create(path, agent_id=0, param_set=PARAMS) == seed
    assert read_seed(path, agent_id=0, param_set=PARAMS) == seed
    check_permissions(path)
    doc = json.loads(path.read_text())
    assert (
        doc["agent_id"] == 0 and doc["param_set"] == PARAMS and bytes.fromhex(doc["seed"]) == seed
    )


def test_relative_path_in_the_working_directory(
    keydir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(keydir)
    seed = load_or_create(Path("agent0.key"), agent_id=0, param_set=PARAMS)
    assert read_seed(keydir / "agent0.key", agent_id=0, param_set=PARAMS) == seed


def test_an_existing_key_file_is_never_overwritten(keydir: Path) -> None:
    path = keydir / "agent0.key"
    seed = load_or_create(path, agent_id=0, param_set=PARAMS)
    with pytest.raises(KeyFileError, match="never overwritten"):
        write_seed(path, bytes(32), agent_id=0, param_set=PARAMS)
    assert read_seed(path, agent_id=0, param_set=PARAMS) == seed


# -- symbolic links -------------------------------------------------------------------------------


def test_a_symlinked_key_file_is_refused(keydir: Path, tmp_path: Path) -> None:
    target, _ = _other_key(tmp_path)  # a perfectly valid 0600 key file: only the link is wrong
    link = keydir / "agent0.key"
    link.symlink_to(target)
    for call in (load_or_create, read_seed):
        with pytest.raises(KeyFileError, match="symbolic link"):
            call(link, agent_id=0, param_set=PARAMS)
    with pytest.raises(KeyFileError, match="symbolic link"):
        check_permissions(link)


def test_a_dangling_symlink_is_refused_and_its_target_not_created(
    keydir: Path, tmp_path: Path
) -> None:
    target = tmp_path / "planted.key"
    (keydir / "agent0.key").symlink_to(target)
    with pytest.raises(KeyFileError, match="symbolic link"):
        load_or_create(keydir / "agent0.key", agent_id=0, param_set=PARAMS)
    assert not target.exists()  # the new key was not written through the link


def _swap_to_link(path: Path, target: Path) -> None:
    path.rename(path.with_name("original.key"))
    path.symlink_to(target)


def test_a_file_swapped_for_a_link_before_the_open_is_not_read_through_it(
    keydir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The swap lands between the directory check and the file's open: O_NOFOLLOW refuses."""
    path = keydir / "agent0.key"
    load_or_create(path, agent_id=0, param_set=PARAMS)
    target, _ = _other_key(tmp_path)
    real_open = os.open
    swapped = []

    def racing_open(p: Any, flags: int, *args: Any, **kwargs: Any) -> int:
        if os.fspath(p) in (path.name, os.fspath(path)) and not swapped:
            _swap_to_link(path, target)
            swapped.append(flags)
        return real_open(p, flags, *args, **kwargs)

    monkeypatch.setattr(os, "open", racing_open)
    with pytest.raises(KeyFileError, match="symbolic link"):
        read_seed(path, agent_id=0, param_set=PARAMS)
    assert swapped and swapped[0] & os.O_NOFOLLOW


def test_a_file_swapped_for_a_link_after_the_check_is_not_read_through_it(
    keydir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The swap lands right after the file's metadata is inspected (the old lstat → read
    window): what is read is still the file that was checked, never the link's target."""
    path = keydir / "agent0.key"
    seed = load_or_create(path, agent_id=0, param_set=PARAMS)
    target, other_seed = _other_key(tmp_path)
    swapped: list[str] = []

    def after(real: Callable[..., os.stat_result], name: str) -> Callable[..., os.stat_result]:
        def inspect(p: Any, *args: Any, **kwargs: Any) -> os.stat_result:
            st = real(p, *args, **kwargs)
            is_key = isinstance(p, int) or os.fspath(p) in (path.name, os.fspath(path))
            if is_key and stat.S_ISREG(st.st_mode) and not swapped:
                _swap_to_link(path, target)
                swapped.append(name)
            return st

        return inspect

    for name in ("lstat", "stat", "fstat"):
        monkeypatch.setattr(os, name, after(getattr(os, name), name))
    got = read_seed(path, agent_id=0, param_set=PARAMS)
    monkeypatch.undo()
    assert swapped, "the key file's metadata was never inspected"
    assert path.is_symlink()  # the swap happened during the read
    assert got == seed and got != other_seed


def test_a_symlinked_directory_is_refused(keydir: Path, tmp_path: Path) -> None:
    seed = load_or_create(keydir / "agent0.key", agent_id=0, param_set=PARAMS)
    via = tmp_path / "via"
    via.symlink_to(keydir, target_is_directory=True)
    for call in (load_or_create, read_seed):
        with pytest.raises(KeyFileError, match=r"directory .* is a symbolic link"):
            call(via / "agent0.key", agent_id=0, param_set=PARAMS)
    assert read_seed(keydir / "agent0.key", agent_id=0, param_set=PARAMS) == seed


# -- permissions, owner, type ---------------------------------------------------------------------


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o620, 0o602, 0o610, 0o601, 0o644, 0o666], ids=oct)
def test_a_group_or_world_accessible_file_is_refused(keydir: Path, mode: int) -> None:
    path = keydir / "agent0.key"
    load_or_create(path, agent_id=0, param_set=PARAMS)
    os.chmod(path, mode)
    for call in (load_or_create, read_seed):
        with pytest.raises(KeyFileError, match=r"permissions .*chmod 600"):
            call(path, agent_id=0, param_set=PARAMS)


@pytest.mark.parametrize("mode", [0o770, 0o730, 0o707, 0o703, 0o777, 0o1777, 0o1770], ids=oct)
def test_a_group_or_world_writable_directory_is_refused(tmp_path: Path, mode: int) -> None:
    """Also with the sticky bit (as /tmp): the rule is strict, a private directory or none."""
    d = tmp_path / "shared"
    d.mkdir()
    os.chmod(d, 0o700)
    path = d / "agent0.key"
    load_or_create(path, agent_id=0, param_set=PARAMS)
    os.chmod(d, mode)
    for call in (load_or_create, read_seed):
        with pytest.raises(KeyFileError, match=r"directory .* group or others .*chmod go-w"):
            call(path, agent_id=0, param_set=PARAMS)
    new = d / "agent1.key"
    with pytest.raises(KeyFileError, match="chmod go-w"):
        load_or_create(new, agent_id=1, param_set=PARAMS)
    assert not new.exists()  # nothing is created there either


@pytest.mark.parametrize("mode", [0o750, 0o705, 0o755, 0o500], ids=oct)
def test_a_directory_others_may_only_read_is_accepted(tmp_path: Path, mode: int) -> None:
    d = tmp_path / "readable"
    d.mkdir()
    os.chmod(d, 0o700)
    seed = load_or_create(d / "agent0.key", agent_id=0, param_set=PARAMS)
    os.chmod(d, mode)
    try:
        assert read_seed(d / "agent0.key", agent_id=0, param_set=PARAMS) == seed
    finally:
        os.chmod(d, 0o700)


def test_a_fifo_under_the_key_name_is_refused_without_blocking(keydir: Path) -> None:
    path = keydir / "agent0.key"
    os.mkfifo(path, 0o600)
    for call in (load_or_create, read_seed):
        with pytest.raises(KeyFileError, match="not a regular file"):
            call(path, agent_id=0, param_set=PARAMS)


def test_a_directory_under_the_key_name_is_refused(keydir: Path) -> None:
    (keydir / "agent0.key").mkdir(mode=0o700)
    with pytest.raises(KeyFileError):
        load_or_create(keydir / "agent0.key", agent_id=0, param_set=PARAMS)


def test_a_missing_directory_is_a_key_file_error(tmp_path: Path) -> None:
    with pytest.raises(KeyFileError, match="directory"):
        load_or_create(tmp_path / "missing" / "agent0.key", agent_id=0, param_set=PARAMS)


def test_an_oversized_file_is_refused(keydir: Path) -> None:
    path = keydir / "agent0.key"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    os.write(fd, b" " * (keyfile.MAX_FILE_BYTES + 1))
    os.close(fd)
    with pytest.raises(KeyFileError, match="larger"):
        read_seed(path, agent_id=0, param_set=PARAMS)


@is_root
def test_a_file_owned_by_another_user_is_refused(keydir: Path) -> None:
    path = keydir / "agent0.key"
    load_or_create(path, agent_id=0, param_set=PARAMS)
    os.chown(path, 54321, -1)
    with pytest.raises(KeyFileError, match="owned by uid 54321"):
        read_seed(path, agent_id=0, param_set=PARAMS)


@is_root
def test_a_directory_owned_by_another_user_is_refused(keydir: Path) -> None:
    path = keydir / "agent0.key"
    load_or_create(path, agent_id=0, param_set=PARAMS)
    os.chown(keydir, 54321, -1)
    with pytest.raises(KeyFileError, match="owned by uid 54321"):
        read_seed(path, agent_id=0, param_set=PARAMS)

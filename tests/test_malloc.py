"""Tests of runtime.malloc: encrypting processes keep freed large buffers."""

from __future__ import annotations

import subprocess
import sys

import pytest


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt is Linux-only")
def test_thresholds_are_set_in_a_fresh_process() -> None:
    # In a child process: mallopt changes the whole process, and tests must not leak it.
    code = (
        "from runtime.malloc import retain_freed_buffers as r; "
        "import sys; sys.exit(0 if r() and r(1 << 20, 1 << 22) else 3)"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=60)
    assert proc.returncode == 0, proc.stderr.decode()


def test_only_encrypting_commands_tune_malloc() -> None:
    from heform.cli import COMMANDS, ENCRYPTING

    assert ENCRYPTING.issubset(COMMANDS)
    # The edge holds hostile input and caps its arenas instead (edge_server/limits.py).
    assert "edge" not in ENCRYPTING and "router" not in ENCRYPTING

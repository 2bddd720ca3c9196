"""Tests of `heform params list` and `heform params show NAME [--json]`."""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys

import pytest

from heform.commands import params as params_cmd
from protocol.crypto.params import PRESETS, get_preset


def cli(*argv: str) -> int:
    """Run `heform params ARGV` through the command module."""
    parser = argparse.ArgumentParser(prog="heform params")
    params_cmd.add_arguments(parser)
    return params_cmd.run(parser.parse_args(list(argv)))


def test_module_layout() -> None:
    assert params_cmd.NAME == "params"
    assert params_cmd.HELP


def test_list_shows_every_preset(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli("list") == 0
    lines = capsys.readouterr().out.splitlines()
    header = lines[0].split()
    assert header[:4] == ["NAME", "N", "log2", "q"] and "FLAGS" in header
    rows = {line.split()[0]: line for line in lines[1 : 1 + len(PRESETS)]}
    assert list(rows) == list(PRESETS)
    paper = rows["paper"].split()
    assert paper[1:3] == ["10", "79.7"] and "U[-100,100]" in paper
    assert rows["paper"].endswith("DEMONSTRATION")
    fast = rows["fast"].split()
    assert fast[1:4] == ["1024", "96.0", "65536"] and "σ=3.2" in rows["fast"]
    assert all("DEMONSTRATION" in row for row in rows.values())  # none reaches 64 bits


def test_show_prints_every_field(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli("show", "paper") == 0
    out = capsys.readouterr().out
    for text in ("1000000000000000000000000", "gadget length l", "264", "DEMONSTRATION", "β = 2"):
        assert text in out


def test_show_json_is_the_summary(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli("show", "fast@N16", "--json") == 0
    data = json.loads(capsys.readouterr().out)
    assert data == json.loads(json.dumps(get_preset("fast@N16").summary()))
    assert data["N"] == "16" and data["q"] == str(2**96) and data["sigma"] == 3.2


@pytest.mark.parametrize(
    ("name", "message"),
    [("nope", "unknown parameter set 'nope'; known: paper"), ("paper@N0", "invalid parameter")],
)
def test_unknown_name_exits_2(name: str, message: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli("show", name) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert message in captured.err and "Traceback" not in captured.err


def _cli_complete() -> bool:
    from heform.cli import COMMANDS

    return all(importlib.util.find_spec(m) is not None for m in COMMANDS.values())


@pytest.mark.skipif(not _cli_complete(), reason="another sub-command module is not written yet")
def test_through_the_heform_command() -> None:
    ok = subprocess.run(
        [sys.executable, "-m", "heform", "params", "show", "paper", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert ok.returncode == 0 and json.loads(ok.stdout)["L"] == str(10**11)
    bad = subprocess.run(
        [sys.executable, "-m", "heform", "params", "show", "nope"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert bad.returncode == 2
    assert "unknown parameter set" in bad.stderr and "Traceback" not in bad.stderr

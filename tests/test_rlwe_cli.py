"""`heform params list/show` with the Ring-LWE/RGSW family (both cost models, the HE row)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import pytest

from heform.commands import params as params_cmd
from protocol.crypto.params import PRESETS
from protocol.crypto.rlwe.params import RING_PRESETS, get_ring_preset


def cli(*argv: str) -> int:
    parser = argparse.ArgumentParser(prog="heform params")
    params_cmd.add_arguments(parser)
    return params_cmd.run(parser.parse_args(list(argv)))


def test_list_shows_the_family_after_the_lwe_presets(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli("list") == 0
    lines = capsys.readouterr().out.splitlines()
    # the LWE table is untouched: header and one row per preset first
    assert [line.split()[0] for line in lines[1 : 1 + len(PRESETS)]] == list(PRESETS)
    start = next(i for i, line in enumerate(lines) if line.startswith("Ring-LWE/RGSW family"))
    header = lines[start + 1].split()
    assert header[:3] == ["NAME", "n", "log2"] and "HE-std" in header
    rows = {line.split()[0]: line for line in lines[start + 2 : start + 2 + len(RING_PRESETS)]}
    assert list(rows) == list(RING_PRESETS)
    std = rows["rlwe-4096"].split()
    assert std[1:3] == ["4096", "109.0"] and "<=" in std and "109" in std
    ps = get_ring_preset("rlwe-4096")
    assert f"{ps.security.bits:.1f}" in std and f"{ps.security.bits_he_standard:.1f}" in std
    assert not any("DEMONSTRATION" in row for row in rows.values())


@pytest.mark.parametrize("name", ["rlwe-4096", "rlwe-8192", "rlwe-4096@N16"])
def test_show(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli("show", name) == 0
    out = capsys.readouterr().out
    ps = get_ring_preset(name)
    for text in ("security (core-SVP)", "security (HE-standard model)", str(ps.Q), "RGSW bytes"):
        assert text in out
    assert ("DEMONSTRATION" in out) == ps.demonstration
    assert cli("show", name, "--json") == 0
    assert json.loads(capsys.readouterr().out) == json.loads(json.dumps(ps.summary()))


def test_unknown_ring_name(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli("show", "rlwe-123") == 2
    assert "unknown ring parameter set" in capsys.readouterr().err


def test_params_does_not_load_numba() -> None:
    code = (
        "import sys; from heform.commands import params; "
        "params._show_ring('rlwe-4096', False); params._list_ring(); "
        "sys.exit(1 if 'numba' in sys.modules else 0)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr

"""RLWE/RGSW test vectors: export from the fast path, verify with Python ints, catch tampering;
and `heform vectors export/verify` for the family."""

from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path

import pytest

from heform.commands import vectors as vectors_cmd
from protocol.crypto.rlwe.params import get_ring_preset
from protocol.crypto.rlwe.vectors import FORMAT, export_vectors, verify_vectors
from protocol.crypto.vectors import VectorFormatError


def cli(*argv: str) -> int:
    parser = argparse.ArgumentParser(prog="heform vectors")
    vectors_cmd.add_arguments(parser)
    return vectors_cmd.run(parser.parse_args(list(argv)))


@pytest.fixture(scope="module")
def doc() -> dict:
    return export_vectors(get_ring_preset("rlwe-4096@N16"), seed=11)


def test_roundtrip_and_contents(doc: dict) -> None:
    rep = verify_vectors(json.loads(json.dumps(doc)))
    assert rep.ok, [c.name for c in rep.failures]
    assert doc["format"] == FORMAT and len(rep.checks) > 30
    cases = doc["cases"]
    assert [len(cases[k]) for k in ("enc", "rgsw", "add", "extprod")] == [3, 2, 1, 2]
    assert cases["enc"][0]["seed"] and cases["enc"][1]["seed"] is None
    names = {c.name for c in rep.checks}
    assert any("expand_a(seed, 0)" in nm for nm in names)
    assert any("rows 0…d−1" in nm for nm in names)


@pytest.mark.parametrize(
    ("path", "check"),
    [
        (("enc", 0, "ciphertext", "b", 3), "b = -a·s"),
        (("enc", 0, "ciphertext", "a", 0), "expand_a"),
        (("rgsw", 1, "rows", 5, "b", 2), "decrypt to 0"),
        (("rgsw", 0, "rows", 0, "a", 2), "expand_a"),
        (("extprod", 0, "ciphertext", "a", 1), "Σ digits·rows"),
        (("extprod", 1, "digits", 2, 0), "digits = D(c)"),
        (("add", 0, "expected", 0), "expected = m_a + m_b"),
    ],
)
def test_tampering_is_caught(doc: dict, path: tuple, check: str) -> None:
    bad = copy.deepcopy(doc)
    node = bad["cases"]
    for key in path[:-1]:
        node = node[key]
    # a Δ-sized change moves a message; +1 is enough everywhere else
    step = get_ring_preset("rlwe-4096").delta if check == "decrypt to 0" else 1
    node[path[-1]] = str((int(node[path[-1]]) + step) % get_ring_preset("rlwe-4096").Q)
    rep = verify_vectors(bad)
    assert not rep.ok
    assert any(check in c.name for c in rep.failures), [c.name for c in rep.failures]


def test_malformed_documents(doc: dict) -> None:
    bad = copy.deepcopy(doc)
    bad["cases"]["enc"][0]["ciphertext"]["b"] = bad["cases"]["enc"][0]["ciphertext"]["b"][:-1]
    with pytest.raises(VectorFormatError):
        verify_vectors(bad)
    bad = copy.deepcopy(doc)
    bad["cases"]["add"][0]["a"] = "enc-99"
    with pytest.raises(VectorFormatError, match="unknown case"):
        verify_vectors(bad)
    with pytest.raises(VectorFormatError):
        verify_vectors({"format": "other"})


def test_full_size_leaves_rgsw_out_above_the_budget() -> None:
    ps = get_ring_preset("rlwe-4096")
    small = export_vectors(ps, seed=1, enc=2, rgsw=1, add=1, extprod=1, max_entries=1000)
    assert "omitted" in small and small["cases"]["rgsw"] == []
    assert verify_vectors(small).ok


def test_cli_export_verify(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli("export", str(tmp_path), "--preset", "rlwe-8192@N16", "--seed", "4") == 0
    out = capsys.readouterr().out
    assert "2 rgsw" in out and "DEMONSTRATION" in out
    assert cli("verify", str(tmp_path)) == 0
    assert "PASS" in capsys.readouterr().out
    data = json.loads((tmp_path / "vectors.json").read_text())
    data["cases"]["extprod"][0]["expected"][0] = "1"
    (tmp_path / "vectors.json").write_text(json.dumps(data))
    assert cli("verify", str(tmp_path)) == 1
    assert "FAIL" in capsys.readouterr().out
    assert cli("export", str(tmp_path), "--preset", "rlwe-9") == 2

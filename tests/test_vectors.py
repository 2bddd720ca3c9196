"""Tests of protocol.crypto.vectors and `heform vectors`: export, verify, tampering, bad files."""

from __future__ import annotations

import argparse
import copy
import json
from functools import lru_cache
from pathlib import Path
from typing import Any

import pytest

from heform.commands import vectors as vectors_cmd
from protocol.crypto.params import get_preset
from protocol.crypto.reference import cmod
from protocol.crypto.vectors import (
    FORMAT,
    CaseCounts,
    VectorFormatError,
    export_vectors,
    load_vectors,
    verify_vectors,
    write_vectors,
)


@lru_cache(maxsize=8)
def _doc(name: str, seed: int) -> str:
    return json.dumps(export_vectors(get_preset(name), seed=seed))


def doc_for(name: str = "paper", seed: int = 1) -> dict[str, Any]:
    """A fresh (mutable) copy of an exported document."""
    return json.loads(_doc(name, seed))


def cli(*argv: str) -> int:
    """Run `heform vectors ARGV` through the command module."""
    parser = argparse.ArgumentParser(prog="heform vectors")
    vectors_cmd.add_arguments(parser)
    return vectors_cmd.run(parser.parse_args(list(argv)))


@pytest.mark.parametrize("name", ["paper", "paper-N30@N10", "fast@N16", "u64@N16", "u64"])
def test_export_verifies(name: str) -> None:
    doc = doc_for(name)
    report = verify_vectors(doc)
    assert report.ok, report.failures
    assert len(report.checks) == 45
    assert report.summary() == "PASS: 45 checks"


def test_document_layout() -> None:
    doc = doc_for("paper")
    ps = get_preset("paper")
    assert doc["format"] == FORMAT
    assert doc["params"]["q"] == str(10**24) and doc["params"]["n_digits"] == "24"
    assert doc["summary"] == ps.summary()
    assert "[0, q)" in doc["conventions"]["ciphertext_entries"]
    assert len(doc["secret_key"]) == 10
    cases = doc["cases"]
    assert [len(cases[k]) for k in ("enc", "enc2", "add", "mult")] == [4, 2, 2, 2]
    enc = cases["enc"][0]
    assert len(enc["ciphertext"]) == 11 and all(isinstance(v, str) for v in enc["ciphertext"])
    assert cases["enc"][2]["m"] == str(-(10**13 // 2)) and cases["enc"][3]["m"] == str(
        10**13 // 2 - 1
    )
    enc2 = cases["enc2"][0]["ciphertext"]
    assert len(enc2) == 264 and len(enc2[0]) == 11
    mult = cases["mult"][0]
    assert len(mult["digits"]) == 264
    assert all(0 <= int(v) < 10**24 for v in mult["ciphertext"])


def test_b_recomputes_by_hand() -> None:
    # The statement a reader checks: b = (−A·sk + L·m + e) mod q, canonical in [0, q).
    doc = doc_for("paper")
    q, L = int(doc["params"]["q"]), int(doc["params"]["L"])
    sk = [int(v) for v in doc["secret_key"]]
    for case in doc["cases"]["enc"]:
        b, *a = (int(v) for v in case["ciphertext"])
        m, e = int(case["m"]), int(case["e"])
        assert b == (-sum(x * s for x, s in zip(a, sk, strict=True)) + L * m + e) % q
        # the phase is L·m + e mod q; at m = −p/2 with e < 0 its centred value wraps to +q/2
        phase = cmod(b + sum(x * s for x, s in zip(a, sk, strict=True)), q)
        assert (phase - (L * m + e)) % q == 0


def test_export_is_reproducible() -> None:
    a = export_vectors(get_preset("u64@N16"), seed=5)
    b = export_vectors(get_preset("u64@N16"), seed=5)
    c = export_vectors(get_preset("u64@N16"), seed=6)
    assert a == b
    assert a["secret_key"] != c["secret_key"]


def test_big_presets_limit_the_cases() -> None:
    doc = export_vectors(get_preset("fast"), seed=1)  # one Enc2 has 6150 × 1025 entries
    assert doc["cases"]["enc2"] == [] and doc["cases"]["mult"] == []
    assert "6303750" in doc["omitted"]
    assert verify_vectors(doc).ok
    few = export_vectors(get_preset("paper"), seed=1, max_entries=264 * 11)
    assert len(few["cases"]["enc2"]) == 1 and len(few["cases"]["mult"]) == 2
    assert verify_vectors(few).ok
    counts = export_vectors(get_preset("paper"), seed=1, counts=CaseCounts(2, 1, 1, 1))
    assert [len(counts["cases"][k]) for k in ("enc", "enc2", "add", "mult")] == [2, 1, 1, 1]


@pytest.mark.parametrize(
    ("kind", "field", "expected_failure"),
    [
        ("enc", "b", "enc-0: b = (-A·sk + L·m + e) mod q"),
        ("enc", "e", "enc-0: noise = e"),
        ("add", "ciphertext", "add-0: c = (c_a + c_b) mod q"),
        ("mult", "ciphertext", "mult-0: c = D(c)·M mod q"),
        ("mult", "digits", "mult-0: digits = D(c)"),
        ("mult", "expected", "mult-0: expected = m1·m2"),
        ("enc2", "ciphertext", "enc2-0: O noise <= error_max"),
    ],
)
def test_tampering_is_detected(kind: str, field: str, expected_failure: str) -> None:
    doc = doc_for("paper")
    q = int(doc["params"]["q"])
    case = doc["cases"][kind][0]
    if field == "b":
        case["ciphertext"][0] = str((int(case["ciphertext"][0]) + 1) % q)
    elif field == "e":
        case["e"] = str(int(case["e"]) + 1)
    elif field == "digits":
        case["digits"][0] = str(int(case["digits"][0]) ^ 1)
    elif field == "expected":
        case["expected"] = str(int(case["expected"]) + 1)
    elif kind == "enc2":
        row = case["ciphertext"][5]
        row[0] = str((int(row[0]) + 10**6) % q)  # breaks the zero encryption of one row
    else:
        case["ciphertext"][1] = str((int(case["ciphertext"][1]) + 1) % q)
    report = verify_vectors(doc)
    assert not report.ok
    assert expected_failure in [c.name for c in report.failures]


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d.pop("format"), "missing field 'format'"),
        (lambda d: d.update(format="other/1"), "format must be"),
        (lambda d: d["params"].update(N=10), r"params.N: expected a decimal string, got 10"),
        (lambda d: d["params"].update(L="100"), "not a valid parameter set"),
        (lambda d: d["secret_key"].pop(), "secret_key: expected a list of 10 entries, got 9"),
        (
            lambda d: d["cases"]["enc"][0]["ciphertext"].__setitem__(1, str(10**24)),
            r"cases.enc\[0\].ciphertext\[1\] = 10{24} is not a representative in \[0, q",
        ),
        (lambda d: d["cases"]["enc"][0].update(m="1.5"), "expected a decimal string"),
        (lambda d: d["cases"]["mult"][0].update(enc="enc-99"), "unknown case reference 'enc-99'"),
        (lambda d: d["cases"]["enc2"][0]["ciphertext"].pop(), "expected 264 rows"),
        (lambda d: d["cases"].pop("add"), "missing field 'add'"),
    ],
)
def test_malformed_files_raise_typed_errors(mutate: Any, message: str) -> None:
    doc = doc_for("paper")
    mutate(doc)
    with pytest.raises(VectorFormatError, match=message):
        verify_vectors(doc)


def test_write_and_load(tmp_path: Path) -> None:
    doc = doc_for("u64@N16")
    path = write_vectors(tmp_path / "out", doc)
    assert path == tmp_path / "out" / "vectors.json"
    assert load_vectors(tmp_path / "out") == doc
    assert load_vectors(path) == doc
    with pytest.raises(VectorFormatError, match="cannot read"):
        load_vectors(tmp_path / "missing")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(VectorFormatError, match="is not JSON"):
        load_vectors(tmp_path / "bad.json")


# -- the command -----------------------------------------------------------------------------
def test_cli_export_then_verify(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli("export", str(tmp_path), "--preset", "fast@N16", "--seed", "3") == 0
    out = capsys.readouterr().out
    assert "wrote" in out and "fast@N16" in out and "DEMONSTRATION" in out
    assert cli("verify", str(tmp_path)) == 0
    assert "PASS: 45 checks [fast@N16]" in capsys.readouterr().out
    assert json.loads((tmp_path / "vectors.json").read_text())["seed"] == "3"


def test_cli_verify_reports_failures(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    doc = doc_for("paper")
    doc["cases"]["add"][1]["expected"] = "0"
    write_vectors(tmp_path, doc)
    assert cli("verify", str(tmp_path)) == 1
    out = capsys.readouterr().out
    assert "FAIL add-1: expected = m_a + m_b" in out
    assert "FAIL: 2 of 45 checks failed [paper]" in out


def test_cli_malformed_and_unknown(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "vectors.json").write_text(json.dumps({"format": FORMAT}))
    assert cli("verify", str(tmp_path)) == 2
    err = capsys.readouterr().err
    assert "VectorFormatError" in err and "missing field 'params'" in err
    assert "Traceback" not in err
    assert cli("export", str(tmp_path / "x"), "--preset", "nope") == 2
    assert "unknown parameter set 'nope'" in capsys.readouterr().err
    assert cli("verify", str(tmp_path / "absent")) == 2


def test_cli_exported_file_is_untouched_by_copy(tmp_path: Path) -> None:
    # verify reads what export wrote, byte for byte, through JSON only
    assert cli("export", str(tmp_path), "--preset", "u64@N16", "--seed", "text-seed") == 0
    doc = load_vectors(tmp_path)
    assert doc == copy.deepcopy(doc) and doc["seed"] == "text-seed"
    assert verify_vectors(doc).ok

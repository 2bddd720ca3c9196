"""Tests of `heform bench crypto`: structure of the rows and agreement of the decryptions.

Timings are machine-dependent and never asserted; only their presence and consistency are.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any, Final

import pytest

from heform.bench import _timing, crypto, kinds
from heform.commands import bench

KEYS: Final = {
    "op",
    "N",
    "preset",
    "ring",
    "seconds_median",
    "samples",
    "reference_seconds_median",
    "reference_samples",
    "ratio",
    "eclib_seconds_median",
    "agrees",
    "note",
}


def parse(argv: list[str]) -> argparse.Namespace:
    """`heform bench ARGV` as the CLI would parse it."""
    parser = argparse.ArgumentParser(prog="heform bench")
    bench.add_arguments(parser)
    return parser.parse_args(argv)


@pytest.fixture(scope="module")
def quick_rows() -> list[dict[str, Any]]:
    """One `--quick --json` run, shared by the tests below."""
    import contextlib
    import io

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = bench.run(parse(["crypto", "--quick", "--json", "--samples", "2"]))
    assert code == 0
    rows = json.loads(out.getvalue())
    assert isinstance(rows, list)
    return rows


def test_crypto_is_a_registered_kind() -> None:
    found = kinds()
    assert "crypto" in found and found["crypto"] is crypto
    assert next(iter(found)) == "crypto"
    args = parse(["crypto", "--quick"])
    assert args.bench_kind == "crypto" and args._bench_run is crypto.run


def test_rows_cover_every_op_family_and_n(quick_rows: list[dict[str, Any]]) -> None:
    seen = {(r["op"], r["N"], r["preset"]) for r in quick_rows}
    want = {
        (op, n, crypto.preset_name(family, n))
        for op in crypto.OPS
        for n in crypto.QUICK_N
        for family in crypto.FAMILIES
    }
    assert seen == want
    assert len(quick_rows) == len(want)


def test_row_fields_and_types(quick_rows: list[dict[str, Any]]) -> None:
    for r in quick_rows:
        assert set(r) == KEYS
        assert r["ring"] == "LimbRing"  # neither family's q fits the uint64 path
        ours = r["seconds_median"]
        assert isinstance(ours, float) and ours > 0 and r["samples"] >= 1
        ref = r["reference_seconds_median"]
        assert ref is None or (isinstance(ref, float) and ref > 0)
        assert (ref is None) == (r["reference_samples"] == 0)
        if ref is None:
            assert r["ratio"] is None
        else:
            assert r["ratio"] == pytest.approx(ref / ours)
        ec = r["eclib_seconds_median"]
        assert ec is None or (isinstance(ec, float) and ec > 0)
        assert isinstance(r["note"], str)


def test_fast_path_decryptions_agree(quick_rows: list[dict[str, Any]]) -> None:
    # Each op's output decrypts to the plaintext here and under the reference, and the
    # reference's ciphertexts decrypt here.
    assert all(r["agrees"] is True for r in quick_rows), [
        (r["preset"], r["op"]) for r in quick_rows if r["agrees"] is not True
    ]


def test_reference_is_measured_at_small_n(quick_rows: list[dict[str, Any]]) -> None:
    # at N = 10 every reference call is far below the quick deadline
    small = [r for r in quick_rows if r["N"] == 10]
    assert all(r["reference_seconds_median"] is not None for r in small)


def test_table_output_without_eclib(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(crypto, "_load_eclib", lambda: None)  # as where eclib is absent
    code = bench.run(parse(["crypto", "--n", "10", "--family", "fast", "--samples", "1"]))
    out = capsys.readouterr()
    assert code == 0
    assert "eclib is not installed" in out.err
    lines = out.out.splitlines()
    assert lines[0].split()[:4] == ["preset", "N", "op", "ours"]
    assert sum(1 for line in lines if line.startswith("fast@N10")) == len(crypto.OPS)
    assert "[" in out.err  # progress on stderr


def test_preset_names() -> None:
    assert crypto.preset_name("paper", 10) == "paper"
    assert crypto.preset_name("paper", 120) == "paper-N120"
    assert crypto.preset_name("paper", 512) == "paper-N120@N512"
    assert crypto.preset_name("fast", 256) == "fast@N256"


def test_slow_calls_are_predicted_and_cut() -> None:
    pred = _timing.Predictor({"op": 2})
    assert pred.skip("op", 10, 60.0) == ""
    pred.record("op", 10, 1.0)
    assert pred.predict("op", 100) == pytest.approx(100.0)
    assert "100 s" in pred.skip("op", 100, 60.0)

    def busy() -> None:
        end = time.perf_counter() + 5.0
        while time.perf_counter() < end:
            pass

    slow, out = _timing.slow_time("op", 10, busy, _timing.Predictor({"op": 1}), 0.1, 3)
    assert slow.seconds is None and out is None and "deadline" in slow.note

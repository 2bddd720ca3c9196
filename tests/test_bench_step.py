"""Tests of heform.bench.step: structure and correctness of the rows (no timing assertions)."""

from __future__ import annotations

import json

import pytest

from heform.cli import main


def test_quick_json_rows(capsys: pytest.CaptureFixture[str]) -> None:
    # One sample per row: the median of the step totals is then that step's agent + edge
    # time exactly (with more samples, medians of noisy timings need not add up).
    assert main(["bench", "step", "--quick", "--json", "--samples", "1"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert {(r["preset"], r["variant"]) for r in rows} == {
        ("paper", "pooled"),
        ("paper", "fresh"),
        ("fast@N10", "pooled"),
        ("fast@N10", "fresh"),
    }
    for r in rows:
        assert r["decrypt_errors"] == 0
        assert r["total_ms_median"] == pytest.approx(
            r["agent_ms_median"] + r["edge_ms_median"], rel=1e-9
        )
        assert r["total_ms_median"] > 0
    paper = [r for r in rows if r["preset"] == "paper"]
    assert all(r["reference_ms_median"] is not None and r["ratio"] > 0 for r in paper)
    assert {r["target_ms"] for r in paper} == {5.0, None}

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


def test_ring_rows(capsys: pytest.CaptureFixture[str]) -> None:
    """--ring adds pooled and fresh rows of the ring family with its wire and key sizes."""
    from heform.bench.step import ring_wire_bytes
    from protocol.control.scenario import paper_scenario
    from protocol.crypto.rlwe.params import get_ring_preset
    from protocol.crypto.rlwe.wire import rgsw_bytes

    argv = ["bench", "step", "--quick", "--json", "--samples", "1", "--ring", "rlwe-4096@N64"]
    assert main(argv) == 0
    rows = [r for r in json.loads(capsys.readouterr().out) if r["preset"] == "rlwe-4096@N64"]
    assert {r["variant"] for r in rows} == {"pooled", "fresh"}
    law = paper_scenario().agent_law(0)
    sizes = ring_wire_bytes(get_ring_preset("rlwe-4096@N64"), law)
    for r in rows:
        assert r["decrypt_errors"] == 0 and r["total_ms_median"] > 0
        assert r["wire_bytes_per_step"] == sizes["step"]
        assert r["eval_key_bytes"] == sizes["keys"]
        assert r["sign_us_median"] is None
    full = get_ring_preset("rlwe-4096")
    assert ring_wire_bytes(full, law)["keys"] == 4 * rgsw_bytes(full, seeded=True) == 3_145_856


def test_ring_step_wire_bytes_meet_the_target() -> None:
    """The packed step (docs/crypto.md §7.9): 4 RGSW + 1 RLWE + ξ̄̄ up, 3 RLWE down ≤ 4 MB."""
    from heform.bench.step import RING_TARGET_WIRE_BYTES, ring_wire_bytes
    from protocol.control.scenario import paper_scenario
    from protocol.crypto.rlwe.params import get_ring_preset
    from protocol.crypto.rlwe.wire import rgsw_bytes, rlwe_bytes

    ps = get_ring_preset("rlwe-4096")
    sizes = ring_wire_bytes(ps, paper_scenario().agent_law(0))
    up = 4 * rgsw_bytes(ps, seeded=True) + rlwe_bytes(ps, seeded=True) + rlwe_bytes(ps)
    assert (sizes["up"], sizes["down"]) == (up, 3 * rlwe_bytes(ps))
    assert sizes["step"] == 3_735_712 <= RING_TARGET_WIRE_BYTES

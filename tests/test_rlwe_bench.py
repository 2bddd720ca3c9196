"""`heform bench crypto --family rlwe`: the ring family's rows, figures and agreement."""

from __future__ import annotations

import argparse

import pytest

from heform.bench import _ring, crypto
from heform.commands import bench


class _Quiet:
    def row(self, r: object) -> None:
        pass

    def say(self, text: str) -> None:
        pass


def test_ring_rows_and_figures_at_small_n() -> None:
    rows, figures = _ring.bench_ring(("rlwe-4096@N64",), 2, 1.0, crypto.Row, _Quiet())
    assert [r.op for r in rows] == list(_ring.OPS)
    assert all(r.agrees is True for r in rows), [(r.op, r.agrees) for r in rows]
    assert all(r.seconds_median and r.seconds_median > 0 for r in rows)
    assert all(r.note.startswith("cpu ") for r in rows)
    ext = next(r for r in rows if r.op == "extprod")
    assert ext.reference_seconds_median is not None and ext.ratio is not None
    (fig,) = figures
    assert set(fig["cpu_ms"]) == set(_ring.OPS)
    assert fig["wire_bytes"]["rgsw"] == 4 * 4 * 2 * 8 * 64
    assert 0 < fig["rgsw_zero_core_fraction_per_edge_10hz"] < 1
    assert "Ring-LWE/RGSW family" in _ring.figures_table(figures)


def test_family_option_accepts_rlwe() -> None:
    parser = argparse.ArgumentParser(prog="heform bench")
    bench.add_arguments(parser)
    args = parser.parse_args(["crypto", "--family", "fast", "rlwe"])
    assert args.family == ["fast", "rlwe"]
    with pytest.raises(SystemExit):
        parser.parse_args(["crypto", "--family", "nope"])
    assert crypto.FAMILIES == ("paper", "fast")  # the default run is unchanged

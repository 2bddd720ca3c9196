"""Tests of protocol.crypto.security against the HomomorphicEncryption.org table and NOTES."""

from __future__ import annotations

import math
from typing import Final

import pytest

from protocol.crypto.params import PRESETS
from protocol.crypto.security import delta, estimate_security

TERNARY: Final = math.sqrt(2 / 3)

#: HomomorphicEncryption.org standard, 128-bit classical, σ ≈ 3.2: (n, log2 q ternary, uniform)
HE_TABLE: Final = [(1024, 27, 29), (2048, 54, 56), (4096, 109, 111)]


@pytest.mark.parametrize(("n", "log_q_ternary", "log_q_uniform"), HE_TABLE)
def test_he_standard_table_is_about_128_bits(
    n: int, log_q_ternary: int, log_q_uniform: int
) -> None:
    ternary = estimate_security(n, 2**log_q_ternary, 3.2, TERNARY)
    uniform = estimate_security(n, 2**log_q_uniform, 3.2, 3.2)
    assert abs(ternary.bits_he_standard - 128) <= 10
    assert abs(uniform.bits_he_standard - 128) <= 10
    assert ternary.bits < ternary.bits_he_standard  # core-SVP is the conservative figure


def test_notes_worked_example() -> None:
    est = estimate_security(1024, 2**32, 3.2, 3.2)  # NOTES: β ≈ 296, ≈ 2^86 core-SVP
    assert abs(est.beta - 296) <= 3
    assert est.bits == pytest.approx(0.292 * est.beta)
    assert 85 <= est.bits <= 88


def test_security_grows_with_n_and_shrinks_with_q() -> None:
    bits_n = [estimate_security(n, 2**54, 3.2, TERNARY).bits for n in (1024, 2048, 4096)]
    assert bits_n == sorted(bits_n) and bits_n[0] < bits_n[-1]
    bits_q = [estimate_security(2048, 2**k, 3.2, TERNARY).bits for k in (40, 54, 80)]
    assert bits_q == sorted(bits_q, reverse=True) and bits_q[0] > bits_q[-1]


def test_delta_decreases_with_beta() -> None:
    values = [delta(b) for b in (2, 20, 40, 100, 300, 600)]
    assert values == sorted(values, reverse=True)
    assert delta(2) == pytest.approx(1.0219)
    assert delta(300) == pytest.approx(1.00484, abs=1e-5)  # the formula at β = 300


@pytest.mark.parametrize("name", [n for n in PRESETS if n.startswith("paper")])
def test_paper_presets_have_no_security(name: str) -> None:
    ps = PRESETS[name]
    assert ps.security.bits < 32
    assert ps.security.bits_he_standard < 32
    assert ps.security_note.startswith("DEMONSTRATION PARAMETERS")
    assert "no security" in ps.security.label


def test_fast_and_u64_are_flagged_too() -> None:
    # q = 2^96 at N = 1024 is far beyond the 2^27–2^29 that 128 bits allow
    for name in ("fast", "u64"):
        assert PRESETS[name].security.bits < 64
        assert "DEMONSTRATION" in PRESETS[name].security_note

"""Uniform and scaled logarithmic quantizers, the plaintext bound."""

from __future__ import annotations

import doctest

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.control import quantizers
from protocol.control.quantizers import (
    PlaintextOverflowError,
    QuantizerError,
    check_plaintext_space,
    log_scale_exponent,
    paper_plaintext_bound,
    quantize_log,
    quantize_uniform,
    round_half_away,
)


def test_doctests() -> None:
    """Docstring examples run."""
    assert doctest.testmod(quantizers).failed == 0


def test_round_half_away_from_zero() -> None:
    """⌈·⌋ rounds halves away from zero (numpy's round would give 2, −2, 0)."""
    np.testing.assert_array_equal(
        round_half_away([2.5, -2.5, 0.5, -0.5, 1.49, -1.51]), [3, -3, 1, -1, 1, -2]
    )


def test_uniform_values_dtype_and_shape() -> None:
    """⌈S ν⌋ as int64, shape preserved, odd symmetry."""
    nu = np.array([[0.1234, -0.1234], [0.0, 1e-9]])
    q = quantize_uniform(nu, 1e4)
    assert q.dtype == np.int64 and q.shape == (2, 2)
    np.testing.assert_array_equal(q, [[1234, -1234], [0, 0]])
    assert quantize_uniform(0.05, 10).item() == 1  # 0.5 → 1


def test_uniform_exact_near_int64_limit() -> None:
    """Values just below 2^63 convert exactly; 2^63 and beyond are refused."""
    assert int(quantize_uniform(2.0**62, 1.0).item()) == 2**62
    with pytest.raises(QuantizerError, match="does not fit in int64"):
        quantize_uniform(2.0**63, 1.0)
    with pytest.raises(QuantizerError, match="does not fit in int64"):
        quantize_uniform([1.0, -1e19], 1.0)


def test_uniform_refusals() -> None:
    """NaN/inf, bad scale, and the |m| < p/2 style limit."""
    with pytest.raises(QuantizerError, match="non-finite"):
        quantize_uniform([np.nan], 10)
    with pytest.raises(QuantizerError, match="scale must be"):
        quantize_uniform(1.0, 0.0)
    p = 10**13
    assert quantize_uniform(4.9, 1e12, max_abs=p // 2).item() == 4_900_000_000_000
    with pytest.raises(QuantizerError, match=r"reaches the limit \|m\| < 5000000000000"):
        quantize_uniform(5.0, 1e12, max_abs=p // 2)


def test_log_quantizer_zero_and_decades() -> None:
    """ν = 0 → (0, 10^(sp−1)); exact powers of ten land in their own decade.

    Rounding may carry to 10^sp (9.999 → 1000 with sp = 3): |⌈Sν⌋| ≤ 10^sp, not < 10^sp.
    """
    q, s = quantize_log([0.0, 1000.0, 0.001, 9.999], 3)
    np.testing.assert_array_equal(q, [0, 100, 100, 1000])
    np.testing.assert_array_equal(s, [100.0, 0.1, 1e5, 100.0])
    np.testing.assert_array_equal(log_scale_exponent([1e-5, 1e5], 1), [5, -5])


def test_log_quantizer_refusals() -> None:
    """sp must be a positive integer; values must be finite."""
    with pytest.raises(QuantizerError, match="sp must be an integer >= 1"):
        quantize_log(1.0, 0)
    with pytest.raises(QuantizerError, match="non-finite"):
        quantize_log([1.0, np.inf], 3)


@settings(max_examples=300, deadline=None)
@given(
    nu=st.floats(min_value=1e-12, max_value=1e12) | st.floats(min_value=-1e12, max_value=-1e-12),
    sp=st.integers(1, 8),
)
def test_log_quantizer_keeps_sp_significant_figures(nu: float, sp: int) -> None:
    """10^(sp−1) ≤ |⌈Sν⌋| ≤ 10^sp and |ν − ⌈Sν⌋/S| ≤ ½ S⁻¹ ≤ ½·10^(1−sp)|ν|."""
    q, s = quantize_log(nu, sp)
    qi, si = int(q.item()), float(s.item())
    assert 10 ** (sp - 1) <= abs(qi) <= 10**sp
    assert abs(nu - qi / si) <= 0.5 / si * (1 + 1e-9)
    assert abs(nu - qi / si) <= 0.5 * 10.0 ** (1 - sp) * abs(nu) * (1 + 1e-9)
    assert int(quantize_log(-nu, sp)[0].item()) == -qi


def test_paper_plaintext_bound_exact() -> None:
    """Π 10^(2 sp_i) + 2 Σ 10^(sp_j) as an exact Python int."""
    assert paper_plaintext_bound([1, 2], [3, 1]) == 10**2 * 10**4 + 2 * (10**3 + 10)
    big = paper_plaintext_bound([12, 12], [12])
    assert isinstance(big, int) and big == 10**48 + 2 * 10**12
    assert paper_plaintext_bound([], []) == 1
    with pytest.raises(PlaintextOverflowError, match="non-negative integers"):
        paper_plaintext_bound([-1], [])


def test_check_plaintext_space() -> None:
    """p must strictly exceed the bound; the message names p and the bound."""
    assert check_plaintext_space(10**13, [2, 2, 2], [2]) == 10**12 + 200
    with pytest.raises(PlaintextOverflowError, match="p = 10000000000000 is too small"):
        check_plaintext_space(10**13, [3, 3, 3], [3])
    bound = paper_plaintext_bound([3], [3])
    with pytest.raises(PlaintextOverflowError, match=f"requires p > {bound}"):
        check_plaintext_space(bound, [3], [3])

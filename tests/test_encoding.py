"""Tests of protocol.control.encoding: magnitudes, the p and L budget checks, the L derivation."""

from __future__ import annotations

import pytest

from protocol.control.encoding import Encoding, chain_noise_worst, derive_paper_L
from protocol.control.law import ControlGains
from protocol.control.quantizers import PlaintextOverflowError
from protocol.crypto.errors import NoiseBudgetError
from protocol.crypto.params import ParamSet, get_preset


def test_default_magnitudes() -> None:
    enc = Encoding()
    assert enc.multiplier_bounds == (10**3, 10**4, 10)
    assert enc.gradient_product_bound == 10**11
    assert enc.mu_bar_max == 10**4
    assert enc.compensation_product_bound == 10**12
    assert enc.gain_bar(ControlGains()) == 100  # ⌈0.1·1/1e-3⌋
    assert enc.estimator_bound(ControlGains()) == 10**9 + 100 * 10**6


@pytest.mark.parametrize("n", [10, 30, 60, 90, 120])
def test_paper_presets_carry_the_derived_L(n: int) -> None:
    name = "paper" if n == 10 else f"paper-N{n}"
    assert derive_paper_L(n) == get_preset(name).L


def test_derived_L_is_the_smallest_power_of_ten() -> None:
    ps = get_preset("paper")
    bounds = Encoding().multiplier_bounds
    assert 2 * chain_noise_worst(ps, bounds) < ps.L
    smaller = ps.model_copy(update={"L": ps.L // 10})
    assert 2 * chain_noise_worst(smaller, bounds) >= smaller.L


def test_chain_noise_formula_by_hand() -> None:
    ps = get_preset("paper")
    delta = ps.rows * 9 * 100  # rows · (B−1) · e_max
    expected = ((100 * 1000 + delta) * 10**4 + delta) * 10 + delta
    assert chain_noise_worst(ps, (1000, 10**4, 10)) == expected


@pytest.mark.parametrize("name", ["paper", "paper-N30", "paper-N120", "fast", "fast@N120"])
def test_check_accepts_sized_presets(name: str) -> None:
    Encoding().check(get_preset(name), ControlGains())


def test_check_refuses_small_p() -> None:
    with pytest.raises(PlaintextOverflowError, match="p/2 = 8388608"):
        Encoding().check(get_preset("u64"), ControlGains())


def test_check_refuses_small_L() -> None:
    ps = ParamSet(name="tiny-L", n=10, p=10**13, L=10**9, base=10, error_bound=100)
    with pytest.raises(NoiseBudgetError, match="L/2 = 500000000"):
        Encoding().check(ps, ControlGains())


def test_check_refuses_zero_integer_gain() -> None:
    with pytest.raises(PlaintextOverflowError, match="s1"):
        Encoding(s1=1.0).check(get_preset("paper"), ControlGains(kappa=1.0, ts=0.1))


@pytest.mark.parametrize(
    "kwargs", [{"sp_z": 0}, {"sp_e": 10}, {"s1": 0.0}, {"s_mu": float("nan")}, {"sp_gain": 1.5}]
)
def test_bad_encoding_values_are_refused(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        Encoding(**kwargs)  # type: ignore[arg-type]


def test_paper_formula_is_more_conservative() -> None:
    # The paper's Π 10^(2 sp_i) bound counts each factor twice; it exceeds p = 10^13 here
    # although the exact product bound 10^11 fits — documented in docs/control.md.
    assert Encoding().paper_bound() > 10**13 > 2 * Encoding().gradient_product_bound

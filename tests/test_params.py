"""Tests of protocol.crypto.params: derived quantities, presets, NAME@N<n>, validation."""

from __future__ import annotations

import math

import pytest
from pydantic import ValidationError

from protocol.crypto.errors import ParameterError
from protocol.crypto.params import PRESETS, ParamSet, get_preset
from protocol.crypto.security import estimate_security


def test_paper_derived_numbers() -> None:
    ps = get_preset("paper")
    assert (ps.n, ps.p, ps.L, ps.q) == (10, 10**13, 10**11, 10**24)
    assert ps.n_digits == 24  # the paper's log(q)
    assert ps.rows == 24 * 11 == 264
    assert ps.digit_max == 9
    assert ps.digit_mean_square == pytest.approx(28.5)  # E[d²] of a uniform digit 0..9
    assert ps.error_max == 100
    assert ps.error_sigma == pytest.approx(math.sqrt(100 * 101 / 3))
    assert ps.secret_width == ps.error_sigma


def test_fast_derived_numbers() -> None:
    ps = get_preset("fast")
    assert ps.q == 2**96
    assert ps.n_digits == 6 and ps.base**6 == ps.q  # balanced top digit wraps
    assert ps.rows == 6 * 1025
    assert ps.digit_max == 2**15
    assert ps.digit_mean_square == pytest.approx((2**32 + 2) / 12)
    assert ps.error_max == 39  # ⌈12·3.2⌉: the sampler's cut
    assert ps.error_sigma == 3.2
    assert ps.secret_width == pytest.approx(math.sqrt(2 / 3))


def test_odd_base_balanced_digits() -> None:
    ps = ParamSet(
        name="odd",
        n=2,
        p=3**10,
        L=3**8,
        base=3,
        digits="balanced",
        error="uniform",
        error_bound=1,
    )
    assert ps.n_digits == 18 and ps.base**18 == ps.q
    assert ps.digit_max == 1  # digits in {−1, 0, 1}
    assert ps.digit_mean_square == pytest.approx(2 / 3)


def test_every_preset_is_consistent() -> None:
    for name, ps in PRESETS.items():
        assert ps.name == name
        assert ps.q == ps.L * ps.p
        assert ps.base ** (ps.n_digits - 1) < ps.q <= ps.base**ps.n_digits
        assert 2 * ps.error_max < ps.L


@pytest.mark.parametrize(("name", "n"), [("paper@N30", 30), ("fast@N16", 16), ("u64@N7", 7)])
def test_with_n_names(name: str, n: int) -> None:
    ps = get_preset(name)
    assert ps.n == n and ps.name == name
    assert ps.rows == ps.n_digits * (n + 1)
    assert get_preset(name.split("@")[0]).with_n(n) == ps


def test_with_n_recomputes_security() -> None:
    base = get_preset("fast")
    _ = base.security  # cached on the original
    small = base.with_n(64)
    want = estimate_security(64, small.q, small.error_sigma, small.secret_width)
    assert small.security == want
    assert small.security.samples != base.security.samples


def test_with_n_validates() -> None:
    with pytest.raises(ParameterError, match="n: Input should be less than or equal to 8192"):
        get_preset("paper@N9000")
    with pytest.raises(ParameterError, match="greater than or equal to 1"):
        get_preset("paper@N0")
    with pytest.raises(ParameterError, match="bad key length"):
        get_preset("paper@Nx")


def test_unknown_preset_lists_known() -> None:
    with pytest.raises(ParameterError, match=r"unknown parameter set 'nope'; known: paper, "):
        get_preset("nope")


def test_replace_validates() -> None:
    ps = get_preset("paper")
    assert ps.replace(L=10**12).q == 10**25
    with pytest.raises(ParameterError, match="fresh noise bound 100 is not below L/2 = 50"):
        ps.replace(L=100)


def test_constructor_rejects_bad_sets() -> None:
    kw = dict(name="x", n=4, p=1000, L=1000, base=10)
    with pytest.raises(ValidationError, match="uniform error needs error_bound"):
        ParamSet(**kw)
    with pytest.raises(ValidationError, match="gaussian error needs sigma"):
        ParamSet(**kw, error="gaussian")
    with pytest.raises(ValidationError, match=r"p = 4611686018427387904 must be < 2\^62"):
        ParamSet(**{**kw, "p": 2**62}, error_bound=1)
    with pytest.raises(ValidationError, match=r"2\^60"):
        ParamSet(**{**kw, "L": 2**60}, error_bound=1)
    with pytest.raises(ValidationError, match="extra"):
        ParamSet(**kw, error_bound=1, colour="red")


def test_paramset_is_frozen() -> None:
    ps = get_preset("paper")
    with pytest.raises(ValidationError):
        ps.n = 11  # type: ignore[misc]


def test_summary_uses_decimal_strings() -> None:
    s = get_preset("paper").summary()
    assert (s["N"], s["p"], s["L"], s["q"]) == ("10", str(10**13), str(10**11), str(10**24))
    assert s["base"] == 10 and s["n_digits"] == 24 and s["bound"] == 100
    assert s["sigma"] is None and s["demonstration"] is True
    assert "DEMONSTRATION" in str(s["security_note"])
    g = get_preset("fast").summary()
    assert g["sigma"] == 3.2 and g["bound"] is None and g["q"] == str(2**96)

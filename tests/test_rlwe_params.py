"""The RLWE/RGSW parameter family: validation, the HE-standard row, both cost models, noise and
the planner that the presets' literals come from."""

from __future__ import annotations

import math

import pytest

from protocol.control.encoding import DEFAULT_MULTIPLIERS, Encoding
from protocol.crypto.errors import NoiseBudgetError, ParameterError
from protocol.crypto.rlwe import noise as rn
from protocol.crypto.rlwe.params import (
    HE_STANDARD_128_TERNARY,
    RING_PRESETS,
    RingParamSet,
    get_ring_preset,
    is_ring_preset,
)


def test_presets_lie_in_the_he_standard_row_and_show_both_cost_models() -> None:
    std = get_ring_preset("rlwe-4096")
    assert std.n == 4096 and 1 << HE_STANDARD_128_TERNARY[4096] >= std.Q and std.within_he_standard
    assert std.sigma == 3.2 and std.secret == "ternary" and std.error_max == 39
    sec = std.security
    # The HE-standard row by this project's estimator: ≈ 128 in the standard's own model,
    # ≈ 95 core-SVP (the issue quotes 98–101 from a coarser probe).
    assert 126 <= sec.bits_he_standard <= 130
    assert 93 <= sec.bits <= 101
    cons = get_ring_preset("rlwe-8192")
    assert cons.security.bits >= 128 and cons.within_he_standard
    for ps in RING_PRESETS.values():
        assert not ps.demonstration and "DEMONSTRATION" not in ps.security_note
        summary = ps.summary()
        assert summary["security_bits"] == round(ps.security.bits, 1)
        assert summary["security_bits_he_standard_model"] == round(ps.security.bits_he_standard, 1)
        assert all(q < 1 << 62 and (q - 1) % (2 * ps.n) == 0 for q in ps.primes)


def test_small_variants_are_flagged_demonstration() -> None:
    ps = get_ring_preset("rlwe-4096@N16")
    assert ps.n == 16 and ps.primes == get_ring_preset("rlwe-4096").primes
    assert ps.demonstration and ps.security_note.startswith("DEMONSTRATION")
    assert is_ring_preset("rlwe-8192@N32") and not is_ring_preset("paper")


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"n": 48}, "power of two"),
        ({"primes": (25476206681915393, 25476206681915393)}, "distinct"),
        ({"primes": (25476206681915393, 25476206681915395)}, "NTT-friendly|prime"),
        ({"primes": (25476206681915393 + (1 << 17),)}, "prime|NTT"),
        ({"digits": 3}, "does not cover"),
        ({"digits": 5}, "top digit"),
        ({"t": 1 << 104}, "fresh noise"),
    ],
)
def test_validation(change: dict[str, object], message: str) -> None:
    with pytest.raises(ParameterError, match=message):
        get_ring_preset("rlwe-4096").replace(**change)


def test_unknown_names() -> None:
    with pytest.raises(ParameterError, match="unknown ring parameter set"):
        get_ring_preset("rlwe-1")
    with pytest.raises(ParameterError):
        get_ring_preset("rlwe-4096@Nx")


def test_the_law_chain_is_the_encodings() -> None:
    assert rn.LAW_CHAIN == DEFAULT_MULTIPLIERS == Encoding().multiplier_bounds


def test_noise_formulas_by_hand() -> None:
    ps = get_ring_preset("rlwe-4096")
    d, n, b = ps.digits, ps.n, ps.base
    top = (ps.Q - 1) // b ** (d - 1) + 1
    term = rn.product_term(ps)
    assert term.worst == 2 * n * 39 * ((d - 1) * (b // 2) + top)
    x = rn.fresh(ps)
    for m in rn.LAW_CHAIN:
        x = rn.NoiseBound(m * x.worst + term.worst, m * m * x.variance + term.variance)
    assert rn.law_chain(ps) == x
    assert rn.fits(ps, x) and 2 * x.worst < ps.delta
    assert rn.margin_bits(ps, x) == pytest.approx(math.log2(ps.delta / 2 / x.worst))
    assert rn.high_probability_bound(x) < x.worst
    rn.check_noise_budget(ps, x)
    with pytest.raises(NoiseBudgetError):
        rn.check_noise_budget(ps, rn.chain(ps, [*rn.LAW_CHAIN, 10**3]))


@pytest.mark.parametrize(
    ("name", "max_log_q"),
    [("rlwe-4096", HE_STANDARD_128_TERNARY[4096]), ("rlwe-8192", None)],
)
def test_the_planner_reproduces_the_presets(name: str, max_log_q: int | None) -> None:
    preset = get_ring_preset(name)
    if max_log_q is None:  # the conservative set: the largest Q with >= 128 bits core-SVP
        max_log_q = rn.max_log_q_for_core_svp(preset.n, 128)
        assert max_log_q <= HE_STANDARD_128_TERNARY[preset.n]
    plan = rn.plan(preset.n, max_log_q, name=name)
    got = plan.params
    assert (got.primes, got.base_bits, got.digits, got.t) == (
        preset.primes,
        preset.base_bits,
        preset.digits,
        preset.t,
    )
    assert plan.margin_bits >= rn.MIN_MARGIN_BITS
    assert plan.ntts == rn.ntts_per_product(preset.k, preset.digits)
    # one digit fewer does not hold the chain at this Q (or needs a base above 2^61)
    bits = -(-(preset.Q - 1).bit_length() // (preset.digits - 1))
    if bits <= 61:
        fewer = preset.replace(digits=preset.digits - 1, base_bits=bits)
        assert rn.margin_bits(fewer, rn.law_chain(fewer)) < rn.MIN_MARGIN_BITS


def test_a_128_bit_core_svp_set_at_n_4096_costs_more_than_n_8192() -> None:
    # 128 bits core-SVP at n = 4096 allows log2 Q <= 88: the chain then needs 15 digits of
    # 2^6, 64 NTTs of length 4096 per product, against 16 of length 8192 for rlwe-8192.
    cap = rn.max_log_q_for_core_svp(4096, 128)
    small = rn.plan(4096, cap)
    assert cap == 88 and small.params.security.bits >= 128
    cons = get_ring_preset("rlwe-8192")
    ntt_work = small.ntts * 4096 * 12  # n·log2 n per NTT
    assert ntt_work > rn.ntts_per_product(cons.k, cons.digits) * 8192 * 13
    assert small.params.rows * 4096 > cons.rows * 8192  # and its RGSW is larger


def test_plaintext_modulus_holds_the_laws_products() -> None:
    enc = Encoding()
    t = get_ring_preset("rlwe-4096").t
    assert 2 * enc.gradient_product_bound < t and 2 * enc.compensation_product_bound < t


def test_param_set_is_immutable_and_hashable() -> None:
    ps = get_ring_preset("rlwe-4096")
    with pytest.raises(Exception):  # noqa: B017 - pydantic's frozen error
        ps.n = 8  # type: ignore[misc]
    assert hash(ps) == hash(RingParamSet.model_validate(ps.model_dump()))

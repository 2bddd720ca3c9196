"""Ciphertext blocks: exact byte layout, round trips on every ring, and each refusal's code."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from protocol.crypto.lwe import Ciphertext, Enc2Ciphertext
from protocol.crypto.params import get_preset
from protocol.crypto.rng import CryptoRng
from protocol.crypto.secret import SecretContext, secret_context_for
from protocol.wire import (
    CiphertextBlock,
    ErrorCode,
    ProtocolError,
    block_entries,
    block_from_ciphertext,
    ciphertext_from_block,
    context_for,
    wire_width,
)

SETS = ("paper@N1", "paper@N4", "u64@N2", "fast@N2", "paper")


def _key(name: str, seed: int = 3):  # type: ignore[no-untyped-def]
    ctx = secret_context_for(name)
    rng = CryptoRng.from_seed(seed)
    return ctx, ctx.keygen(rng), rng


@pytest.mark.parametrize("name", SETS)
def test_round_trip_enc_and_enc2(name: str) -> None:
    ctx, sk, rng = _key(name)
    msgs = [[5, -7], 11]
    for m in msgs:
        c = ctx.enc(sk, m, rng)
        block = block_from_ciphertext(c)
        shape = tuple(np.shape(m))
        assert block.kind == "enc" and block.shape == shape and block.width == ctx.ring.width
        assert len(block.data) == math.prod(shape) * ctx.n1 * block.width
        back = ciphertext_from_block(block, name, "enc", shape)
        assert isinstance(back, Ciphertext) and not isinstance(back, Enc2Ciphertext)
        assert np.array_equal(ctx.dec(sk, back), np.array(m))
        m2 = ctx.enc2(sk, m, rng)
        b2 = block_from_ciphertext(m2)
        assert b2.kind == "enc2"
        assert len(b2.data) == math.prod(shape) * ctx.params.rows * ctx.n1 * b2.width
        back2 = ciphertext_from_block(b2, name, "enc2", shape)
        assert isinstance(back2, Enc2Ciphertext)
        prod = ctx.mult(back2, ctx.enc(sk, np.full(shape, 3, dtype=np.int64), rng))
        assert np.array_equal(ctx.dec(sk, prod), 3 * np.array(m))
        assert block_from_ciphertext(back2) == b2
        # Built without re-validation: the same model that validating its fields gives.
        for made in (block, b2):
            again = CiphertextBlock.model_validate(made.model_dump())
            assert again == made and again.model_fields_set == made.model_fields_set


@pytest.mark.parametrize("name", SETS)
def test_entries_are_little_endian_row_major(name: str) -> None:
    ctx, sk, rng = _key(name)
    c = ctx.enc(sk, [1, 2], rng)
    block = block_from_ciphertext(c)
    w = block.width
    entries = [
        int.from_bytes(block.data[i : i + w], "little") for i in range(0, len(block.data), w)
    ]
    assert entries == [int(v) for v in ctx.to_ints(c).reshape(-1)]
    assert all(0 <= v < ctx.params.q for v in entries)
    assert w == wire_width(ctx.params.q)


def test_enc2_row_order_by_hand() -> None:
    """Row r = i·(N+1) + j of Enc2(m) has phase m·B^i·s_j + e, with s = [1, sk]."""
    name = "paper@N4"
    ctx, sk, rng = _key(name)
    ps = ctx.params
    m = 37
    block = block_from_ciphertext(ctx.enc2(sk, m, rng))
    w, n1, q = block.width, ctx.n1, ps.q
    vals = [int.from_bytes(block.data[i : i + w], "little") for i in range(0, len(block.data), w)]
    s = ctx.secret_vector_ints(sk)
    for r in range(ps.rows):
        i, j = divmod(r, n1)
        row = vals[r * n1 : (r + 1) * n1]
        phase = sum(a * b for a, b in zip(row, s, strict=True)) % q
        noise = (phase - m * ps.base**i * s[j]) % q
        noise = noise - q if noise > q // 2 else noise
        assert abs(noise) <= ps.error_max, (r, noise)
    # with B^i = L, row i·(N+1) alone is an ordinary Enc(m)
    i_l = round(math.log(ps.L, ps.base))
    row = vals[i_l * n1 * n1 : i_l * n1 * n1 + n1]
    ct = ctx.ciphertext_from_ints(row)
    assert int(ctx.dec(sk, ct)) == m


def test_context_cache_and_names() -> None:
    assert context_for("paper@N4") is context_for("paper@N4")
    for bad in ("nope", "paper@N10", "paper@N0", "paper@N9000", "paper@N", ""):
        with pytest.raises(ProtocolError) as info:
            context_for(bad)
        assert info.value.code is ErrorCode.WRONG_PARAM_SET, bad
    for name in ("paper", "fast", "u64", "paper-N30", "paper@N30"):
        ctx = context_for(name)
        assert ctx.ring.width == wire_width(ctx.params.q)


def test_block_from_other_ring_representation() -> None:
    # q = 2^64 on the limb path (prefer_limbs) must give the same wire bytes as on uint64
    ps = get_preset("u64@N2")
    limb = SecretContext(ps, prefer_limbs=True)
    rng = CryptoRng.from_seed(4)
    sk = limb.keygen(rng)
    c = limb.enc(sk, [9, -9], rng)
    block = block_from_ciphertext(c)
    native = ciphertext_from_block(block, "u64@N2", "enc", (2,))
    assert [int(v) for v in secret_context_for("u64@N2").to_ints(native).reshape(-1)] == [
        int(v) for v in limb.to_ints(c).reshape(-1)
    ]


def test_block_from_foreign_params_refused() -> None:
    ps = get_preset("paper@N1").model_copy(update={"L": 10**10})
    ctx = SecretContext(ps)
    rng = CryptoRng.from_seed(1)
    with pytest.raises(ProtocolError) as info:
        block_from_ciphertext(ctx.enc(ctx.keygen(rng), 1, rng))
    assert info.value.code is ErrorCode.WRONG_PARAM_SET


def _expect(code: ErrorCode, *args: object) -> None:
    with pytest.raises(ProtocolError) as info:
        ciphertext_from_block(*args)  # type: ignore[arg-type]
    assert info.value.code is code


def test_ciphertext_from_block_refusals() -> None:
    ctx, sk, rng = _key("paper@N1")
    b = block_from_ciphertext(ctx.enc(sk, [1, 2], rng))
    _expect(ErrorCode.WRONG_PARAM_SET, b, "paper@N4", "enc", (2,))
    _expect(ErrorCode.BAD_SHAPE, b, "paper@N1", "enc2", (2,))
    _expect(ErrorCode.BAD_SHAPE, b, "paper@N1", "enc", ())
    _expect(ErrorCode.BAD_SHAPE, b, "paper@N1", "enc", (1, 2))
    # bypass the model's own checks to reach the decoder's
    odd = CiphertextBlock.model_construct(**{**b.__dict__, "width": 12})
    _expect(ErrorCode.BAD_SHAPE, odd, "paper@N1", "enc", (2,))
    short = CiphertextBlock.model_construct(**{**b.__dict__, "data": b.data[:-1]})
    _expect(ErrorCode.BAD_SHAPE, short, "paper@N1", "enc", (2,))
    unknown = CiphertextBlock.model_construct(**{**b.__dict__, "param_set": "zzz"})
    _expect(ErrorCode.WRONG_PARAM_SET, unknown, "zzz", "enc", (2,))
    q, w = ctx.params.q, b.width
    big = CiphertextBlock(
        param_set="paper@N1",
        kind="enc",
        width=w,
        shape=(2,),
        data=b.data[:w] + q.to_bytes(w, "little") + b.data[2 * w :],
    )
    _expect(ErrorCode.OUT_OF_RANGE, big, "paper@N1", "enc", (2,))


def _validation_type(**fields: object) -> str:
    with pytest.raises(ValidationError) as info:
        CiphertextBlock.model_validate(fields, context={"check_entries": True})
    return info.value.errors()[0]["type"]


def test_block_model_validation() -> None:
    ctx = secret_context_for("paper@N1")
    w = ctx.ring.width
    n = math.prod(block_entries(ctx, "enc", ()))
    ok = {"param_set": "paper@N1", "kind": "enc", "width": w, "shape": [], "data": bytes(n * w)}
    assert CiphertextBlock.model_validate(ok).shape == ()
    assert _validation_type(**{**ok, "param_set": "nope"}) == "heform_wrong_param_set"
    assert _validation_type(**{**ok, "width": 8}) == "heform_bad_shape"
    assert _validation_type(**{**ok, "data": bytes(n * w + 1)}) == "heform_bad_shape"
    assert _validation_type(**{**ok, "data": b"\xff" * (n * w)}) == "heform_out_of_range"
    assert _validation_type(**{**ok, "shape": [0]}) == "greater_than_equal"
    assert _validation_type(**{**ok, "shape": [1] * 5}) == "too_long"
    assert _validation_type(**{**ok, "width": True}) == "int_type"
    assert _validation_type(**{**ok, "data": "00"}) == "bytes_type"
    assert _validation_type(**{**ok, "kind": "enc3"}) == "literal_error"
    assert _validation_type(**{**ok, "param_set": "a/b"}) == "string_pattern_mismatch"
    with pytest.raises(ValidationError):
        CiphertextBlock.model_validate({**ok, "extra": 1})
    block = CiphertextBlock.model_validate(ok)
    with pytest.raises(ValidationError):
        block.width = 3  # type: ignore[misc]
    assert hash(block) == hash(CiphertextBlock.model_validate(ok))

"""Tests of protocol.evaluate: the edge's pure function on ciphertexts."""

from __future__ import annotations

import inspect

import numpy as np
import pytest

from protocol.control.dataflow import EdgeInput, EstimatorInput, EvalKeys
from protocol.crypto import kernels
from protocol.crypto.errors import CiphertextShapeError
from protocol.crypto.rng import CryptoRng
from protocol.crypto.secret import SecretContext
from protocol.evaluate import evaluate_step

PRESETS = ["paper", "fast@N16"]


def _setup(name: str, seed: int = 5):
    ctx = SecretContext.for_preset(name)
    rng = CryptoRng.from_seed(seed)
    sk = ctx.keygen(rng)
    keys = EvalKeys(
        c1=ctx.enc2(sk, 3, rng),
        c2=ctx.enc2(sk, 7, rng),
        one=ctx.enc2(sk, 1, rng),
        gain=ctx.enc2(sk, 100, rng),
    )
    return ctx, rng, sk, keys


@pytest.mark.parametrize("name", PRESETS)
def test_products_decrypt_exactly(name: str) -> None:
    ctx, rng, sk, keys = _setup(name)
    gen = np.random.default_rng(1)
    edges, expect = [], []
    for k in range(3):
        z = gen.integers(-9999, 10000, size=2)
        zi = int(gen.integers(100, 1000))
        e = int(gen.integers(-999, 1000))
        est = None
        if k != 1:
            y, mu, xi = (
                int(gen.integers(-(10**6), 10**6)),
                int(gen.integers(-(10**4), 10**4)),
                12345,
            )
            est = EstimatorInput(ctx.enc(sk, y, rng), ctx.enc(sk, mu, rng), ctx.enc(sk, xi, rng))
            expect.append((z, zi, e, (y, mu, xi)))
        else:
            expect.append((z, zi, e, None))
        edges.append(
            EdgeInput(
                f"{k + 1}-{k + 2}",
                ctx.enc2(sk, z, rng),
                ctx.enc2(sk, zi, rng),
                ctx.enc(sk, e, rng),
                est,
            )
        )
    out = evaluate_step(ctx, keys, edges)
    assert [o.edge for o in out] == [e.edge for e in edges]
    for o, (z, zi, e, est) in zip(out, expect, strict=True):
        assert ctx.dec(sk, o.gradient).tolist() == [3 * int(zc) * zi * e for zc in z]
        if est is None:
            assert o.compensation is None and o.xi_next is None
        else:
            y, mu, xi = est
            assert ctx.dec(sk, o.compensation).tolist() == [7 * int(zc) * zi * mu for zc in z]
            assert ctx.dec(sk, o.xi_next).tolist() == xi + 100 * y


def test_evaluation_is_a_pure_function_of_its_inputs() -> None:
    ctx, rng, sk, keys = _setup("paper")
    edges = [
        EdgeInput("1-2", ctx.enc2(sk, [10, -20], rng), ctx.enc2(sk, 500, rng), ctx.enc(sk, 7, rng))
    ]
    a = evaluate_step(ctx, keys, edges)
    b = evaluate_step(ctx, keys, edges)
    assert np.array_equal(a[0].gradient.data, b[0].gradient.data)
    # The edge's signature admits no key material.
    assert set(inspect.signature(evaluate_step).parameters) == {"ctx", "keys", "edges"}


def test_no_edges_no_work() -> None:
    ctx, _, _, keys = _setup("paper")
    assert evaluate_step(ctx, keys, []) == []


def test_shared_multiplier_must_be_scalar() -> None:
    ctx, rng, sk, _ = _setup("paper")
    with pytest.raises(CiphertextShapeError, match="one integer"):
        ctx.mult_shared(ctx.enc2(sk, [1, 2], rng), ctx.enc(sk, [1, 2], rng))


def test_operands_of_the_wrong_message_shape_are_refused() -> None:
    ctx, rng, sk, keys = _setup("paper")
    good = dict(
        edge="1-2", z=ctx.enc2(sk, [1, 2], rng), z_inv=ctx.enc2(sk, 3, rng), e=ctx.enc(sk, 4, rng)
    )
    for field, bad in (
        ("z", ctx.enc2(sk, 1, rng)),
        ("z_inv", ctx.enc2(sk, [1, 2], rng)),
        ("e", ctx.enc(sk, [4, 5], rng)),
    ):
        with pytest.raises(CiphertextShapeError, match=f"{field} must have message shape"):
            evaluate_step(ctx, keys, [EdgeInput(**{**good, field: bad})])
    est = EstimatorInput(ctx.enc(sk, [1, 2], rng), ctx.enc(sk, 1, rng), ctx.enc(sk, 0, rng))
    with pytest.raises(CiphertextShapeError, match="y must have message shape"):
        evaluate_step(ctx, keys, [EdgeInput(**good, estimator=est)])


@pytest.mark.parametrize("compiled", [False, True])
def test_evaluation_keys_are_packed_once_and_per_step_enc2_never(
    compiled: bool, restore_kernels: None
) -> None:
    # Evaluation keys live for the session (packed, cached on them, where the one-pass product
    # is not compiled); the agent's per-step Enc2 are read once and keep no packed copy.
    if compiled and not kernels.enabled():
        pytest.skip("numba kernels unavailable here")
    kernels.set_enabled(compiled)
    ctx, rng, sk, keys = _setup("paper")
    edge = EdgeInput(
        "1-2", ctx.enc2(sk, [10, -20], rng), ctx.enc2(sk, 500, rng), ctx.enc(sk, 7, rng)
    )
    out = evaluate_step(ctx, keys, [edge])
    assert ctx.dec(sk, out[0].gradient).tolist() == [3 * 10 * 500 * 7, 3 * -20 * 500 * 7]
    want = 0 if compiled else 1
    assert all(len(k._forms) == want for k in (keys.c1, keys.c2, keys.one, keys.gain))
    assert not edge.z._forms and not edge.z_inv._forms

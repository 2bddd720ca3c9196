"""protocol/convert.py: wire blocks ↔ ciphertext objects, both ways, checked on the way in."""

from __future__ import annotations

import numpy as np
import pytest

from protocol.control import dataflow as df
from protocol.control.scenario import paper_scenario
from protocol.convert import (
    eval_keys_from_wire,
    eval_keys_to_wire,
    inputs_from_wire,
    inputs_to_wire,
    outputs_from_wire,
    outputs_to_wire,
)
from protocol.crypto.rng import CryptoRng
from protocol.evaluate import evaluate_step
from protocol.wire import ErrorCode, ProtocolError

PS = "paper@N4"


@pytest.fixture(scope="module")
def step() -> tuple:
    """(ctx, sk, eval keys, inputs) of agent 1 of the triangle at N = 4."""
    from agent_client.encrypted import EncryptedAgent
    from protocol.control.law import AgentMeasurement
    from protocol.crypto.params import get_preset

    sc = paper_scenario()
    agent = EncryptedAgent(sc.agent_law(0), get_preset(PS), rng=CryptoRng.from_seed(3))
    m = AgentMeasurement.from_mapping(0, {1: np.array([0.7, 0.1]), 2: np.array([0.2, 0.8])})
    inputs, _ = agent.prepare(m)
    return agent.ctx, agent._sk, agent.eval_keys, inputs


def _same(ctx: object, a: object, b: object) -> bool:
    return bool(np.array_equal(ctx.to_ints(a), ctx.to_ints(b)))  # type: ignore[attr-defined]


def test_eval_keys_round_trip(step: tuple) -> None:
    ctx, _sk, keys, _ = step
    back = eval_keys_from_wire(eval_keys_to_wire(keys), PS)
    for name in ("c1", "c2", "one", "gain"):
        assert _same(ctx, getattr(back, name), getattr(keys, name))


def test_inputs_round_trip_and_evaluate_the_same(step: tuple) -> None:
    ctx, sk, keys, inputs = step
    back = inputs_from_wire(inputs_to_wire(inputs), PS)
    assert [e.edge for e in back] == [e.edge for e in inputs]
    for a, b in zip(inputs, back, strict=True):
        assert _same(ctx, a.z, b.z) and _same(ctx, a.z_inv, b.z_inv) and _same(ctx, a.e, b.e)
        assert (a.estimator is None) == (b.estimator is None)
        if a.estimator is not None and b.estimator is not None:
            assert _same(ctx, a.estimator.xi, b.estimator.xi)
    ours, theirs = evaluate_step(ctx, keys, inputs), evaluate_step(ctx, keys, back)
    for o, t in zip(ours, theirs, strict=True):
        assert ctx.dec(sk, o.gradient).tolist() == ctx.dec(sk, t.gradient).tolist()


def test_outputs_round_trip(step: tuple) -> None:
    ctx, _sk, keys, inputs = step
    out = evaluate_step(ctx, keys, inputs)
    back = outputs_from_wire(outputs_to_wire(out), PS)
    for o, b in zip(out, back, strict=True):
        assert _same(ctx, o.gradient, b.gradient)
        assert (o.xi_next is None) == (b.xi_next is None)


def test_decoding_checks_kind_shape_and_set(step: tuple) -> None:
    ctx, _sk, keys, inputs = step
    wire = inputs_to_wire(inputs)
    with pytest.raises(ProtocolError) as info:
        inputs_from_wire(wire, "paper@N5")  # blocks of another parameter set
    assert info.value.code is ErrorCode.WRONG_PARAM_SET
    bad = wire[0].model_copy(update={"z": wire[0].z_inv})  # an enc2 [] where enc2 [2] belongs
    with pytest.raises(ProtocolError) as info:
        inputs_from_wire((bad, *wire[1:]), PS)
    assert info.value.code is ErrorCode.BAD_SHAPE
    out = outputs_to_wire(evaluate_step(ctx, keys, inputs))
    swapped = out[0].model_copy(update={"gradient": wire[0].z})  # an enc2 block as a result
    with pytest.raises(ProtocolError):
        outputs_from_wire((swapped,), PS)
    assert isinstance(outputs_from_wire(out, PS)[0], df.EdgeOutput)

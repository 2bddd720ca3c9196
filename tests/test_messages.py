"""Message models: construction rules, key_set_id, edge labels and the modules' doc examples."""

from __future__ import annotations

import doctest
import hashlib
import importlib
import math
import random
from typing import Any

import pytest
from pydantic import ValidationError

from protocol.messages import (
    MAX_EDGES,
    MESSAGE_CLASSES,
    EdgeInput,
    EdgeOutput,
    EdgeSpec,
    EdgeStatus,
    ErrorCode,
    ErrorMessage,
    EstimatorInput,
    EvalKeys,
    Register,
    RegisterAck,
    StepRequest,
    StepResult,
    edge_label,
    key_set_id,
    parse_edge_label,
)
from protocol.wire import CiphertextBlock, block_entries, context_for

PS = "paper@N1"


def blk(kind: str, shape: tuple[int, ...], seed: int = 0, ps: str = PS) -> CiphertextBlock:
    ctx = context_for(ps)
    n = math.prod(block_entries(ctx, kind, shape))  # type: ignore[arg-type]
    rnd = random.Random(seed)
    w = ctx.ring.width
    data = b"".join(rnd.randrange(ctx.params.q).to_bytes(w, "little") for _ in range(n))
    return CiphertextBlock(param_set=ps, kind=kind, width=w, shape=shape, data=data)  # type: ignore[arg-type]


def keys(ps: str = PS, seed: int = 0) -> EvalKeys:
    return EvalKeys(
        c1=blk("enc2", (), seed, ps),
        c2=blk("enc2", (), seed + 1, ps),
        one=blk("enc2", (), seed + 2, ps),
        gain=blk("enc2", (), seed + 3, ps),
    )


def edge_in(label: str = "1-2", estimator: bool = True, ps: str = PS) -> EdgeInput:
    est = (
        EstimatorInput(y=blk("enc", (), 1, ps), mu=blk("enc", (), 2, ps), xi=blk("enc", (), 3, ps))
        if estimator
        else None
    )
    return EdgeInput(
        edge=label,
        z=blk("enc2", (2,), 4, ps),
        z_inv=blk("enc2", (), 5, ps),
        e=blk("enc", (), 6, ps),
        estimator=est,
    )


@pytest.mark.parametrize(
    "module",
    [
        "protocol.wire",
        "protocol.messages",
        "protocol.codec",
        "protocol.keys",
        "protocol.schema",
        "protocol.golden",
    ],
)
def test_doc_examples(module: str) -> None:
    result = doctest.testmod(importlib.import_module(module))
    assert result.failed == 0 and result.attempted > 0


def test_types_and_tags() -> None:
    assert {c.model_fields["type"].default for c in MESSAGE_CLASSES.values()} == set(
        MESSAGE_CLASSES
    )
    for tag, cls in MESSAGE_CLASSES.items():
        assert cls.model_fields["type"].default == tag
        assert list(cls.model_fields)[:2] == ["v", "type"]
        assert cls.model_fields["v"].default == 1


def test_key_set_id_formula() -> None:
    k = keys()
    h = hashlib.sha256(b"heform/key-set/v1\x00")
    h.update(len(PS).to_bytes(2, "little") + PS.encode())
    for name in ("c1", "c2", "one", "gain"):
        data = getattr(k, name).data
        h.update(len(data).to_bytes(8, "little") + data)
    assert key_set_id(k) == h.hexdigest()
    assert key_set_id(keys(seed=1)) != key_set_id(k)
    swapped = EvalKeys(c1=k.c2, c2=k.c1, one=k.one, gain=k.gain)
    assert key_set_id(swapped) != key_set_id(k)  # order matters


def test_register_rules() -> None:
    k = keys()
    good = dict(
        agent_id=0,
        param_set=PS,
        key_set_id=key_set_id(k),
        eval_keys=k,
        edges=[EdgeSpec(edge="1-2", estimating=True), EdgeSpec(edge="3-1", estimating=False)],
    )
    reg = Register(**good)
    assert reg.edges[0].estimating and reg.type == "register"
    bad_cases: list[dict[str, Any]] = [
        {"key_set_id": "0" * 64},
        {"param_set": "paper@N4"},
        {"edges": []},
        {"edges": [EdgeSpec(edge="3-1", estimating=True)]},  # only tails estimate
        {"edges": [EdgeSpec(edge="2-3", estimating=False)]},  # not incident
        {"edges": [EdgeSpec(edge="1-2", estimating=True)] * 2},
        {"agent_id": -1},
        {"agent_id": "0"},
        {"agent_id": True},
        {"eval_keys": keys(ps="u64@N1")},  # keys of another set than param_set says
    ]
    for change in bad_cases:
        with pytest.raises(ValidationError):
            Register(**{**good, **change})
    with pytest.raises(ValidationError):
        EvalKeys(c1=blk("enc", ()), c2=k.c2, one=k.one, gain=k.gain)
    with pytest.raises(ValidationError) as info:
        EvalKeys(c1=k.c1, c2=k.c2, one=k.one, gain=blk("enc2", (), 9, "u64@N1"))
    assert info.value.errors()[0]["type"] == "heform_wrong_param_set"


def test_frozen_and_strict() -> None:
    ack = RegisterAck(agent_id=1, key_set_id="ab" * 32, edge_id="e")
    with pytest.raises(ValidationError):
        ack.agent_id = 2  # type: ignore[misc]
    with pytest.raises(ValidationError):
        RegisterAck(agent_id=1, key_set_id="ab" * 32, edge_id="e", extra=1)  # type: ignore[call-arg]
    for bad in (
        {"edge_id": "a/b"},
        {"edge_id": "x" * 65},
        {"key_set_id": "AB" * 32},
        {"agent_id": 1.0},
        {"v": 2},
        {"type": "result"},
    ):
        with pytest.raises(ValidationError):
            RegisterAck(**{"agent_id": 1, "key_set_id": "ab" * 32, "edge_id": "e", **bad})
    assert hash(ack) == hash(RegisterAck(agent_id=1, key_set_id="ab" * 32, edge_id="e"))


def test_step_rules() -> None:
    step = StepRequest(agent_id=0, key_set_id="ab" * 32, seq=0, edges=[edge_in()])
    assert step.mode == "evolve" and step.edges[0].estimator is not None
    with pytest.raises(ValidationError):
        StepRequest(agent_id=0, key_set_id="ab" * 32, seq=0, edges=[edge_in(), edge_in()])
    with pytest.raises(ValidationError):
        StepRequest(
            agent_id=0, key_set_id="ab" * 32, seq=0, edges=[edge_in(), edge_in("1-3", ps="u64@N1")]
        )
    with pytest.raises(ValidationError):
        StepRequest(
            agent_id=0,
            key_set_id="ab" * 32,
            seq=0,
            mode="rewind",  # type: ignore[arg-type]
            edges=[edge_in()],
        )
    many = [edge_in(f"1-{k}", estimator=False) for k in range(2, 3 + MAX_EDGES)]
    with pytest.raises(ValidationError):
        StepRequest(agent_id=0, key_set_id="ab" * 32, seq=0, edges=many)
    assert (
        len(StepRequest(agent_id=0, key_set_id="ab" * 32, seq=0, edges=many[:MAX_EDGES]).edges)
        == MAX_EDGES
    )
    # positions fix kind and shape
    e = edge_in()
    for field, block in [
        ("z", blk("enc2", ())),
        ("z_inv", blk("enc", ())),
        ("e", blk("enc", (2,))),
        ("e", blk("enc2", ())),
    ]:
        with pytest.raises(ValidationError) as info:
            EdgeInput(**{**dict(e), field: block})
        assert info.value.errors()[0]["type"] == "heform_bad_shape"


def test_result_rules() -> None:
    out = EdgeOutput(
        edge="1-2",
        gradient=blk("enc", (2,)),
        compensation=blk("enc", (2,), 1),
        xi_next=blk("enc", (), 2),
    )
    res = StepResult(agent_id=0, seq=3, edge_id="edge-1", eval_ms=2, edges=[out])
    assert res.eval_ms == 2.0 and isinstance(res.eval_ms, float)
    with pytest.raises(ValidationError):
        EdgeOutput(edge="1-2", gradient=blk("enc", (2,)), compensation=blk("enc", (2,)))
    with pytest.raises(ValidationError):
        EdgeOutput(edge="1-2", gradient=blk("enc", ()))
    for bad in (-1.0, float("nan"), float("inf"), "2", True):
        with pytest.raises(ValidationError):
            StepResult(agent_id=0, seq=3, edge_id="e", eval_ms=bad, edges=[out])  # type: ignore[arg-type]


def test_error_and_status() -> None:
    msg = ErrorMessage(code=ErrorCode.DUPLICATE_SEQ, message="again", seq=5, agent_id=1)
    assert msg.code is ErrorCode.DUPLICATE_SEQ
    assert ErrorMessage(code="STALE_SEQ", message="").code is ErrorCode.STALE_SEQ  # type: ignore[arg-type]
    with pytest.raises(ValidationError):
        ErrorMessage(code="NOPE", message="")  # type: ignore[arg-type]
    with pytest.raises(ValidationError):
        ErrorMessage(code=ErrorCode.INTERNAL, message="x" * 1025)
    status = dict(
        edge_id="e",
        uptime_s=0.0,
        agents_cached=0,
        cache_capacity=0,
        queue_depth=0,
        served=0,
        errors=0,
        workers=1,
    )
    EdgeStatus(**status)
    for bad in ({"workers": 0}, {"served": -1}, {"uptime_s": float("inf")}):
        with pytest.raises(ValidationError):
            EdgeStatus(**{**status, **bad})


def test_error_codes_fixed() -> None:
    assert [c.value for c in ErrorCode] == [
        "MALFORMED",
        "UNSUPPORTED_VERSION",
        "BAD_TYPE",
        "MISSING_FIELD",
        "OVERSIZE",
        "UNKNOWN_AGENT",
        "UNKNOWN_KEY_SET",
        "WRONG_PARAM_SET",
        "BAD_SHAPE",
        "OUT_OF_RANGE",
        "DUPLICATE_SEQ",
        "STALE_SEQ",
        "INTERNAL",
    ]


def test_edge_labels() -> None:
    assert parse_edge_label("1-2") == (1, 2)
    assert edge_label(0, 1) == "1-2" and edge_label(2, 0) == "3-1"
    for bad in ("1-1", "0-1", "1", "a-b", "1-2-3", "1-99999", "-1-2", ""):
        with pytest.raises(ValueError):
            parse_edge_label(bad)
    with pytest.raises(ValidationError):
        EdgeSpec(edge="01-2", estimating=False)
    with pytest.raises(ValidationError):
        EdgeSpec(edge="1-2", estimating=1)  # type: ignore[arg-type]

"""msgpack codec: hypothesis round trips, canonical bytes and every class of malformed input."""

from __future__ import annotations

import functools
import math
import random
from collections.abc import Callable
from typing import Any

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from protocol.codec import (
    MAX_DEPTH,
    MAX_MESSAGE_BYTES,
    SIZE_LIMITS,
    ErrorCode,
    ProtocolError,
    decode,
    encode,
    encode_chunks,
    error_reply,
    size_limit,
)
from protocol.crypto.rng import CryptoRng
from protocol.crypto.secret import SecretContext, secret_context_for
from protocol.messages import (
    MESSAGE_CLASSES,
    EdgeInput,
    EdgeOutput,
    EdgeSpec,
    EdgeStatus,
    ErrorMessage,
    EstimatorInput,
    EvalKeys,
    Register,
    RegisterAck,
    StepRequest,
    StepResult,
    key_set_id,
)
from protocol.wire import CiphertextBlock, block_entries, block_from_ciphertext

# Small sets keep hypothesis fast while covering both rings (limbs and uint64) and 3 widths.
PARAM_SETS = ("paper@N1", "u64@N1", "fast@N1")
FAST = settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# -- strategies -----------------------------------------------------------------------------
def random_block(param_set: str, kind: str, shape: tuple[int, ...], seed: int) -> CiphertextBlock:
    """A valid block with pseudo-random entries in [0, q) (no encryption needed)."""
    ctx = secret_context_for(param_set)
    q, width = ctx.params.q, ctx.ring.width
    count = math.prod(block_entries(ctx, kind, shape))  # type: ignore[arg-type]
    rnd = random.Random(seed)
    data = b"".join(rnd.randrange(q).to_bytes(width, "little") for _ in range(count))
    return CiphertextBlock(param_set=param_set, kind=kind, width=width, shape=shape, data=data)


seeds = st.integers(0, 2**32)
agent_ids = st.integers(0, 20)
key_ids = st.binary(min_size=32, max_size=32).map(bytes.hex)
sequence = st.integers(0, 2**63 - 1)
edge_ids = st.from_regex(r"\A[A-Za-z0-9_-]{1,64}\Z")


@st.composite
def labels_for(draw: st.DrawFn, agent_id: int, max_edges: int = 3) -> list[tuple[str, bool]]:
    """Distinct edges incident to the agent, with whether the agent is their tail."""
    me = agent_id + 1
    others = draw(
        st.lists(
            st.integers(1, 40).filter(lambda o: o != me),
            min_size=1,
            max_size=max_edges,
            unique=True,
        )
    )
    out = []
    for other in others:
        tail = draw(st.booleans())
        out.append((f"{me}-{other}" if tail else f"{other}-{me}", tail))
    return out


@st.composite
def registers(draw: st.DrawFn) -> Register:
    ps = draw(st.sampled_from(PARAM_SETS))
    seed = draw(seeds)
    keys = EvalKeys(
        **{
            k: random_block(ps, "enc2", (), seed + i)
            for i, k in enumerate(("c1", "c2", "one", "gain"))
        }
    )
    agent = draw(agent_ids)
    edges = [
        EdgeSpec(edge=lab, estimating=tail and draw(st.booleans()))
        for lab, tail in draw(labels_for(agent))
    ]
    return Register(
        agent_id=agent, param_set=ps, key_set_id=key_set_id(keys), eval_keys=keys, edges=edges
    )


@st.composite
def steps(draw: st.DrawFn) -> StepRequest:
    ps = draw(st.sampled_from(PARAM_SETS))
    seed = draw(seeds)
    agent = draw(agent_ids)
    edges = []
    for k, (lab, tail) in enumerate(draw(labels_for(agent, 2))):
        s = seed + 10 * k
        est = None
        if tail and draw(st.booleans()):
            est = EstimatorInput(
                y=random_block(ps, "enc", (), s + 3),
                mu=random_block(ps, "enc", (), s + 4),
                xi=random_block(ps, "enc", (), s + 5),
            )
        edges.append(
            EdgeInput(
                edge=lab,
                z=random_block(ps, "enc2", (2,), s),
                z_inv=random_block(ps, "enc2", (), s + 1),
                e=random_block(ps, "enc", (), s + 2),
                estimator=est,
            )
        )
    return StepRequest(
        agent_id=agent,
        key_set_id=draw(key_ids),
        seq=draw(sequence),
        mode=draw(st.sampled_from(["evolve", "refresh"])),
        edges=edges,
    )


@st.composite
def results(draw: st.DrawFn) -> StepResult:
    ps = draw(st.sampled_from(PARAM_SETS))
    seed = draw(seeds)
    agent = draw(agent_ids)
    edges = []
    for k, (lab, tail) in enumerate(draw(labels_for(agent, 4))):
        s = seed + 10 * k
        full = tail and draw(st.booleans())
        edges.append(
            EdgeOutput(
                edge=lab,
                gradient=random_block(ps, "enc", (2,), s),
                compensation=random_block(ps, "enc", (2,), s + 1) if full else None,
                xi_next=random_block(ps, "enc", (), s + 2) if full else None,
            )
        )
    return StepResult(
        agent_id=agent,
        seq=draw(sequence),
        edge_id=draw(edge_ids),
        eval_ms=draw(st.floats(0, 1e9, allow_nan=False)),
        edges=edges,
    )


acks = st.builds(RegisterAck, agent_id=agent_ids, key_set_id=key_ids, edge_id=edge_ids)
errors = st.builds(
    ErrorMessage,
    code=st.sampled_from(list(ErrorCode)),
    message=st.text(max_size=1024),
    seq=st.none() | sequence,
    agent_id=st.none() | agent_ids,
)
counters = st.integers(0, 2**63 - 1)
statuses = st.builds(
    EdgeStatus,
    edge_id=edge_ids,
    uptime_s=st.floats(0, 1e12, allow_nan=False),
    agents_cached=counters,
    cache_capacity=counters,
    queue_depth=counters,
    served=counters,
    errors=counters,
    workers=st.integers(1, 4096),
)
STRATEGIES: dict[str, st.SearchStrategy[Any]] = {
    "register": registers(),
    "register_ack": acks,
    "step": steps(),
    "result": results(),
    "error": errors,
    "status": statuses,
}


# -- fixtures -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def real() -> dict[str, Any]:
    """Real ciphertexts under one key: a register and a step of agent 0."""
    ctx = SecretContext.for_preset("paper@N1")
    rng = CryptoRng.from_seed(5)
    sk = ctx.keygen(rng)

    def b(ct: Any) -> CiphertextBlock:
        return block_from_ciphertext(ct)

    keys = EvalKeys(
        c1=b(ctx.enc2(sk, 3, rng)),
        c2=b(ctx.enc2(sk, 3, rng)),
        one=b(ctx.enc2(sk, 1, rng)),
        gain=b(ctx.enc2(sk, 2, rng)),
    )
    reg = Register(
        agent_id=0,
        param_set="paper@N1",
        key_set_id=key_set_id(keys),
        eval_keys=keys,
        edges=[EdgeSpec(edge="1-2", estimating=True)],
    )
    step = StepRequest(
        agent_id=0,
        key_set_id=reg.key_set_id,
        seq=4,
        edges=[
            EdgeInput(
                edge="1-2",
                z=b(ctx.enc2(sk, [1, 2], rng)),
                z_inv=b(ctx.enc2(sk, 3, rng)),
                e=b(ctx.enc(sk, 4, rng)),
                estimator=EstimatorInput(
                    y=b(ctx.enc(sk, 5, rng)), mu=b(ctx.enc(sk, 6, rng)), xi=b(ctx.enc(sk, 7, rng))
                ),
            )
        ],
    )
    return {"ctx": ctx, "sk": sk, "register": reg, "step": step}


def raw(msg: Any) -> Any:
    """The decoded msgpack object of a message, for mutation."""
    return msgpack.unpackb(encode(msg), raw=False)


def pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def error_of(data: bytes, **kw: Any) -> ProtocolError:
    """The ProtocolError decode raises on ``data`` (fails the test if it does not raise)."""
    with pytest.raises(ProtocolError) as info:
        decode(data, **kw)
    return info.value


def code_of(data: bytes, **kw: Any) -> ErrorCode:
    """The ErrorCode decode raises on ``data``."""
    return error_of(data, **kw).code


# -- round trips ----------------------------------------------------------------------------
@pytest.mark.parametrize("tag", sorted(STRATEGIES))
def test_round_trip_every_type(tag: str) -> None:
    @FAST
    @given(STRATEGIES[tag])
    def check(msg: Any) -> None:
        data = encode(msg)
        back = decode(data)
        assert back == msg
        assert type(back) is MESSAGE_CLASSES[tag]
        assert decode(data, MESSAGE_CLASSES[tag]) == msg
        assert encode(back) == data  # canonical: re-encoding is byte-identical

    check()


def test_canonical_layout(real: dict[str, Any]) -> None:
    data = encode(real["step"])
    obj = msgpack.unpackb(data, raw=False)
    assert list(obj) == ["v", "type", "agent_id", "key_set_id", "seq", "mode", "edges"]
    assert list(obj["edges"][0]) == ["edge", "z", "z_inv", "e", "estimator"]
    assert list(obj["edges"][0]["z"]) == ["param_set", "kind", "width", "shape", "data"]
    assert data[:4] == bytes([0x87, 0xA1, ord("v"), 0x01])
    # bytes travel as bin 16 here (960 bytes), never as str or arrays of ints
    z = encode(real["step"]).find(b"\xc5\x03\xc0")
    assert z > 0
    nil_field = encode(real["register"].model_copy())
    assert nil_field == encode(real["register"])


def test_optional_fields_are_written_as_nil() -> None:
    msg = ErrorMessage(code=ErrorCode.INTERNAL, message="x")
    obj = raw(msg)
    assert obj["seq"] is None and obj["agent_id"] is None
    assert list(obj) == ["v", "type", "code", "message", "seq", "agent_id"]


def test_real_ciphertexts_survive(real: dict[str, Any]) -> None:
    from protocol.wire import ciphertext_from_block

    back = decode(encode(real["step"]), StepRequest)
    e = ciphertext_from_block(back.edges[0].e, "paper@N1", "enc", ())
    assert int(real["ctx"].dec(real["sk"], e)) == 4


# -- malformed input ------------------------------------------------------------------------
@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=512))
def test_fuzz_arbitrary_bytes_only_protocol_errors(data: bytes) -> None:
    try:
        decode(data)
    except ProtocolError as exc:
        assert exc.code is not ErrorCode.INTERNAL, exc
    # a random string that happens to be a valid message is fine too


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_fuzz_mutated_messages(real: dict[str, Any], data: st.DataObject) -> None:
    base = bytearray(encode(real["step"]))
    for _ in range(data.draw(st.integers(1, 4))):
        pos = data.draw(st.integers(0, len(base) - 1))
        base[pos] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(base)))
    try:
        decode(bytes(base[:cut]) if data.draw(st.booleans()) else bytes(base))
    except ProtocolError as exc:
        assert exc.code is not ErrorCode.INTERNAL, exc


@settings(max_examples=100, deadline=None)
@given(
    st.recursive(
        st.none()
        | st.booleans()
        | st.integers(-(2**63), 2**64 - 1)
        | st.floats()
        | st.text(max_size=8)
        | st.binary(max_size=8),
        lambda kids: (
            st.lists(kids, max_size=4)
            | st.dictionaries(
                st.sampled_from(["v", "type", "edges", "agent_id", "z", "x"]), kids, max_size=4
            )
        ),
        max_leaves=20,
    )
)
def test_fuzz_structured_values(obj: Any) -> None:
    for candidate in (
        obj,
        {"v": 1, "type": "step", "edges": obj},
        {"v": 1, "type": "register", "eval_keys": obj},
    ):
        try:
            decode(pack(candidate))
        except ProtocolError as exc:
            assert exc.code is not ErrorCode.INTERNAL, exc


def test_random_bytes_and_empty() -> None:
    assert code_of(b"") is ErrorCode.MALFORMED
    assert code_of(b"\xc1") is ErrorCode.MALFORMED  # never-used msgpack byte
    assert code_of(random.Random(1).randbytes(4096)) is ErrorCode.MALFORMED
    with pytest.raises(ProtocolError):
        decode("not bytes")  # type: ignore[call-overload]


def test_truncated(real: dict[str, Any]) -> None:
    data = encode(real["step"])
    for cut in [*range(0, 64), *range(64, len(data), 97), len(data) - 1]:
        assert code_of(data[:cut]) is ErrorCode.MALFORMED, cut


def test_trailing_bytes(real: dict[str, Any]) -> None:
    data = encode(real["step"])
    assert code_of(data + b"\x00") is ErrorCode.MALFORMED
    assert code_of(data + data) is ErrorCode.MALFORMED


@pytest.mark.parametrize("depth", [MAX_DEPTH + 1, 1000, 1100, 100_000])
def test_deep_nesting(depth: int) -> None:
    assert code_of(b"\x91" * depth + b"\xc0") is ErrorCode.MALFORMED
    nested = {"v": 1, "type": "step", "edges": [[[[[[[[[1]]]]]]]]]}
    assert code_of(pack(nested)) is ErrorCode.MALFORMED


@pytest.mark.parametrize(
    "header",
    [
        b"\xc6\xff\xff\xff\xff",  # bin 32 declaring 4 GiB
        b"\xdb\xff\xff\xff\xff",  # str 32
        b"\xdd\xff\xff\xff\xff",  # array 32
        b"\xdf\xff\xff\xff\xff",  # map 32
        b"\xdc\xff\xff",  # array 16: more entries than any message has
        b"\xde\x01\x00",  # map 16 of 256 pairs
        b"\xc9\xff\xff\xff\xff\x01",  # ext 32
    ],
)
def test_huge_declared_sizes(header: bytes) -> None:
    assert code_of(header + b"\x00" * 64) is ErrorCode.MALFORMED
    # inside an otherwise valid prefix, too
    assert code_of(b"\x83\xa1v\x01\xa4type\xa4step\xa5edges" + header) is ErrorCode.MALFORMED


def test_ext_types_and_odd_keys() -> None:
    assert code_of(pack({"v": 1, "type": "error", "x": msgpack.ExtType(1, b"a")})) is (
        ErrorCode.MALFORMED
    )
    assert code_of(pack(msgpack.Timestamp(1, 0))) is ErrorCode.MALFORMED
    assert code_of(pack({1: 1})) is ErrorCode.MALFORMED  # int keys
    assert code_of(pack({b"v": 1})) is ErrorCode.MALFORMED  # bin keys
    assert code_of(pack({"v": 1, "type": "error", b"code": 1})) is ErrorCode.MALFORMED
    assert code_of(b"\xa2\xff\xfe") is ErrorCode.MALFORMED  # invalid UTF-8
    assert code_of(pack([1, "step"])) is ErrorCode.MALFORMED  # not a map


def test_version_rules(real: dict[str, Any]) -> None:
    obj = raw(real["step"])
    for v in (0, 2, 99, -1, 2**64 - 1):
        obj["v"] = v
        exc = error_of(pack(obj))
        assert exc.code is ErrorCode.UNSUPPORTED_VERSION
        assert exc.seq == 4  # recovered for the error reply
    for v in ("1", 1.0, True, None, b"\x01"):
        obj["v"] = v
        assert code_of(pack(obj)) is ErrorCode.BAD_TYPE
    del obj["v"]
    assert code_of(pack(obj)) is ErrorCode.MISSING_FIELD
    # a future version is reported as such even when its body is unknown to us
    assert (
        code_of(pack({"v": 2, "type": "teleport", "frobs": [1]})) is ErrorCode.UNSUPPORTED_VERSION
    )


def test_type_rules(real: dict[str, Any]) -> None:
    obj = raw(real["step"])
    obj["type"] = "teleport"
    assert code_of(pack(obj)) is ErrorCode.BAD_TYPE
    obj["type"] = 3
    assert code_of(pack(obj)) is ErrorCode.BAD_TYPE
    del obj["type"]
    assert code_of(pack(obj)) is ErrorCode.MISSING_FIELD
    data = encode(real["step"])
    assert code_of(data, expected=StepResult) is ErrorCode.BAD_TYPE
    assert decode(data, expected=StepRequest) == real["step"]


@pytest.mark.parametrize(
    ("path", "value"),
    [
        (("agent_id",), "0"),
        (("agent_id",), True),
        (("agent_id",), 0.0),
        (("agent_id",), None),
        (("seq",), b"\x04"),
        (("key_set_id",), 5),
        (("edges",), {"0": 1}),
        (("edges",), "1-2"),
        (("edges", 0), [1, 2]),
        (("edges", 0, "z"), b"zz"),
        (("edges", 0, "z", "data"), "text, not bin"),
        (("edges", 0, "z", "width"), "10"),
        (("edges", 0, "z", "shape"), 2),
        (("edges", 0, "z", "shape"), ["2"]),
        (("edges", 0, "e", "shape"), {"x": 1}),
        (("edges", 0, "estimator"), 7),
        (("edges", 0, "estimator", "y", "kind"), 1),
    ],
)
def test_wrong_types(real: dict[str, Any], path: tuple[Any, ...], value: Any) -> None:
    obj = raw(real["step"])
    node = obj
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    exc = error_of(pack(obj))
    assert exc.code is ErrorCode.BAD_TYPE, exc
    assert exc.seq == (4 if path != ("seq",) else None)


def test_wrong_types_other_messages() -> None:
    ok = raw(
        EdgeStatus(
            edge_id="e",
            uptime_s=1.0,
            agents_cached=0,
            cache_capacity=1,
            queue_depth=0,
            served=0,
            errors=0,
            workers=1,
        )
    )
    for field, value in [("uptime_s", "1.0"), ("workers", 1.5), ("edge_id", 7), ("served", False)]:
        bad = dict(ok, **{field: value})
        assert code_of(pack(bad)) is ErrorCode.BAD_TYPE, field
    err = raw(ErrorMessage(code=ErrorCode.INTERNAL, message="m"))
    assert code_of(pack(dict(err, message=b"m"))) is ErrorCode.BAD_TYPE
    assert code_of(pack(dict(err, code="NOT_A_CODE"))) is ErrorCode.MALFORMED


def _paths(node: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every map field path of a raw message."""
    out = []
    if isinstance(node, dict):
        for k, v in node.items():
            out.append((*prefix, k))
            out.extend(_paths(v, (*prefix, k)))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out.extend(_paths(v, (*prefix, i)))
    return out


@pytest.mark.parametrize("which", ["register", "step"])
def test_missing_fields_everywhere(real: dict[str, Any], which: str) -> None:
    base = raw(real[which])
    for path in _paths(base):
        obj = raw(real[which])
        node = obj
        for p in path[:-1]:
            node = node[p]
        if node is None:
            continue
        del node[path[-1]]
        assert code_of(pack(obj)) is ErrorCode.MISSING_FIELD, path


def test_missing_nilable_field_is_missing_not_nil() -> None:
    obj = raw(ErrorMessage(code=ErrorCode.INTERNAL, message="m"))
    del obj["seq"]
    assert code_of(pack(obj)) is ErrorCode.MISSING_FIELD


def test_extra_fields_and_constraints(real: dict[str, Any]) -> None:
    obj = raw(real["step"])
    assert code_of(pack(dict(obj, extra=1))) is ErrorCode.MALFORMED
    obj2 = raw(real["step"])
    obj2["edges"][0]["z"]["extra"] = 1
    assert code_of(pack(obj2)) is ErrorCode.MALFORMED
    for field, value in [
        ("agent_id", -1),
        ("agent_id", 70000),
        ("seq", -1),
        ("seq", 2**63),
        ("key_set_id", "AB" * 32),
        ("key_set_id", "ab"),
        ("mode", "rewind"),
        ("edges", []),
    ]:
        assert code_of(pack(dict(raw(real["step"]), **{field: value}))) is ErrorCode.MALFORMED
    obj3 = raw(real["step"])
    obj3["edges"] = obj3["edges"] * 2  # duplicate edge
    assert code_of(pack(obj3)) is ErrorCode.MALFORMED
    obj4 = raw(real["step"])
    obj4["edges"][0]["edge"] = "2-3"  # not incident to agent 1
    assert code_of(pack(obj4)) is ErrorCode.MALFORMED
    obj5 = raw(real["register"])
    obj5["key_set_id"] = "0" * 64
    assert code_of(pack(obj5)) is ErrorCode.MALFORMED
    res = raw(
        StepResult(
            agent_id=0,
            seq=1,
            edge_id="e",
            eval_ms=1.0,
            edges=[EdgeOutput(edge="1-2", gradient=random_block("paper@N1", "enc", (2,), 1))],
        )
    )
    res["eval_ms"] = float("nan")
    assert code_of(pack(res)) is ErrorCode.MALFORMED


def test_too_many_edges(real: dict[str, Any]) -> None:
    obj = raw(real["step"])
    edge = obj["edges"][0]
    obj["edges"] = [dict(edge, edge=f"1-{k}") for k in range(2, 2 + 65)]
    assert code_of(pack(obj), max_size=10**9) is ErrorCode.MALFORMED


def test_oversize() -> None:
    big = b"\x00" * (SIZE_LIMITS["step"] + 1)
    assert code_of(big, expected=StepRequest) is ErrorCode.OVERSIZE  # before parsing
    assert code_of(b"\x00" * (MAX_MESSAGE_BYTES + 1)) is ErrorCode.OVERSIZE
    ack = encode(RegisterAck(agent_id=0, key_set_id="ab" * 32, edge_id="e"))
    assert code_of(ack, max_size=len(ack) - 1) is ErrorCode.OVERSIZE
    assert decode(ack, max_size=len(ack)).type == "register_ack"
    # a small type's own limit applies once its header is read
    padded = pack(
        {
            "v": 1,
            "type": "error",
            "code": "INTERNAL",
            "message": "x",
            "seq": None,
            "agent_id": None,
            "pad": b"\x00" * (SIZE_LIMITS["error"] + 1),
        }
    )
    assert code_of(padded) is ErrorCode.OVERSIZE
    assert size_limit(StepRequest) == size_limit("step") == 64 * 1024 * 1024


def test_encode_oversize_and_non_messages() -> None:
    msg = ErrorMessage(code=ErrorCode.INTERNAL, message="x" * 100, seq=3)
    with pytest.raises(ProtocolError) as info:
        encode(msg, max_size=50)
    assert info.value.code is ErrorCode.OVERSIZE and info.value.seq == 3
    with pytest.raises(TypeError):
        encode(random_block("paper@N1", "enc", (), 1))  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        decode(b"\x80", expected=CiphertextBlock)  # type: ignore[arg-type]


def _mutate_block(obj: Any, fn: Callable[[dict[str, Any]], None], where: str = "e") -> bytes:
    fn(obj["edges"][0][where])
    return pack(obj)


def test_entries_outside_zq(real: dict[str, Any]) -> None:
    ctx = real["ctx"]
    q, width = ctx.params.q, ctx.ring.width

    def set_entry(block: dict[str, Any], value: int, index: int = 1) -> None:
        data = bytearray(block["data"])
        data[index * width : (index + 1) * width] = value.to_bytes(width, "little")
        block["data"] = bytes(data)

    for value in (q, q + 1, 256**width - 1):
        data = _mutate_block(raw(real["step"]), lambda b, v=value: set_entry(b, v))
        assert code_of(data) is ErrorCode.OUT_OF_RANGE
        # the receiver may defer the scan to ciphertext_from_block
        msg = decode(data, check_entries=False)
        from protocol.wire import ciphertext_from_block

        with pytest.raises(ProtocolError) as info:
            ciphertext_from_block(msg.edges[0].e, "paper@N1", "enc", ())
        assert info.value.code is ErrorCode.OUT_OF_RANGE
    data = _mutate_block(raw(real["step"]), lambda b: set_entry(b, q - 1))
    assert decode(data).type == "step"  # q − 1 is the largest valid entry
    enc2 = _mutate_block(raw(real["step"]), lambda b: set_entry(b, q, 7), where="z")
    assert code_of(enc2) is ErrorCode.OUT_OF_RANGE


def test_wrong_param_set(real: dict[str, Any]) -> None:
    for name in ("nope", "paper@N10", "paper@N99999", "paper@Nx", "fast@N0"):
        data = _mutate_block(raw(real["step"]), lambda b, n=name: b.update(param_set=n))
        assert code_of(data) is ErrorCode.WRONG_PARAM_SET, name
    # relabelled: a known set whose sizes the block does not have is a shape fault of the block
    data = _mutate_block(raw(real["step"]), lambda b: b.update(param_set="paper@N2"))
    assert code_of(data) is ErrorCode.BAD_SHAPE
    # a whole message consistently of another set is fine, mixing sets is not
    other = random_block("u64@N1", "enc", (), 1)
    obj = raw(real["step"])
    obj["edges"][0]["e"] = raw_block(other)
    assert code_of(pack(obj)) is ErrorCode.WRONG_PARAM_SET
    reg = raw(real["register"])
    reg["param_set"] = "u64@N1"
    assert code_of(pack(reg)) is ErrorCode.WRONG_PARAM_SET
    keys = raw(real["register"])
    keys["eval_keys"]["gain"] = raw_block(random_block("u64@N1", "enc2", (), 2))
    assert code_of(pack(keys)) is ErrorCode.WRONG_PARAM_SET


def raw_block(block: CiphertextBlock) -> dict[str, Any]:
    return {
        "param_set": block.param_set,
        "kind": block.kind,
        "width": block.width,
        "shape": list(block.shape),
        "data": block.data,
    }


@pytest.mark.parametrize(
    ("where", "change"),
    [
        ("z", {"shape": []}),  # z must be [2]
        ("z", {"kind": "enc"}),  # z must be enc2
        ("e", {"kind": "enc2"}),
        ("e", {"shape": [2]}),
        ("e", {"width": 8}),
        ("e", {"width": 11}),
        ("z_inv", {"shape": [1, 1]}),
    ],
)
def test_wrong_shapes(real: dict[str, Any], where: str, change: dict[str, Any]) -> None:
    data = _mutate_block(raw(real["step"]), lambda b: b.update(change), where=where)
    assert code_of(data) is ErrorCode.BAD_SHAPE


def test_wrong_lengths_and_positions(real: dict[str, Any]) -> None:
    for delta in (-1, 1, -10):
        data = _mutate_block(
            raw(real["step"]),
            lambda b, d=delta: b.update(data=b["data"][:d] if d < 0 else b["data"] + b"\x00" * d),
        )
        assert code_of(data) is ErrorCode.BAD_SHAPE
    # a well-formed Enc2 block in an Enc position
    obj = raw(real["step"])
    obj["edges"][0]["e"] = obj["edges"][0]["z_inv"]
    assert code_of(pack(obj)) is ErrorCode.BAD_SHAPE
    # compensation without xi_next
    res = StepResult(
        agent_id=0,
        seq=1,
        edge_id="e",
        eval_ms=1.0,
        edges=[EdgeOutput(edge="1-2", gradient=random_block("paper@N1", "enc", (2,), 1))],
    )
    obj = raw(res)
    obj["edges"][0]["compensation"] = raw_block(random_block("paper@N1", "enc", (2,), 2))
    assert code_of(pack(obj)) is ErrorCode.MALFORMED
    obj["edges"][0]["compensation"] = raw_block(random_block("paper@N1", "enc", (), 2))
    assert code_of(pack(obj)) is ErrorCode.BAD_SHAPE


# -- error replies --------------------------------------------------------------------------
def test_error_reply_echoes_request(real: dict[str, Any]) -> None:
    obj = raw(real["step"])
    obj["agent_id"] = 0
    obj["edges"][0]["z"]["shape"] = []
    with pytest.raises(ProtocolError) as info:
        decode(pack(obj))
    reply = error_reply(info.value)
    assert reply.code is ErrorCode.BAD_SHAPE and reply.seq == 4 and reply.agent_id == 0
    assert "edges.0.z" in reply.message
    assert decode(encode(reply)) == reply
    assert error_reply(info.value, seq=9).seq == 9


def test_error_reply_for_internal_failures_leaks_nothing() -> None:
    reply = error_reply(RuntimeError("secret plaintext 1234"), seq=2, agent_id=1)
    assert reply.code is ErrorCode.INTERNAL
    assert "1234" not in reply.message and reply.seq == 2 and reply.agent_id == 1
    long = error_reply(ProtocolError(ErrorCode.MALFORMED, "x" * 5000, seq=-1))
    assert len(long.message) == 1024 and long.seq is None


def test_every_error_code_round_trips() -> None:
    for code in ErrorCode:
        msg = ErrorMessage(code=code, message=code.value.lower(), seq=1, agent_id=0)
        assert decode(encode(msg), ErrorMessage).code is code


@pytest.mark.parametrize("ps", ["paper", "paper-N30", "fast@N30"])
def test_encoding_is_msgpacks_own_byte_for_byte_with_large_blocks(ps: str) -> None:
    # Large bins are appended by reference (no growing-buffer copies); the bytes must still be
    # exactly msgpack.packb's, for blocks below and above that threshold.
    from protocol.codec import _BIN_BY_REFERENCE, _to_wire

    keys = EvalKeys(
        **{
            k: random_block(ps, "enc2", (), 7 + i)
            for i, k in enumerate(("c1", "c2", "one", "gain"))
        }
    )
    reg = Register(
        agent_id=0,
        param_set=ps,
        key_set_id=key_set_id(keys),
        eval_keys=keys,
        edges=[EdgeSpec(edge="1-2", estimating=True)],
    )
    data = encode(reg)
    assert data == msgpack.packb(_to_wire(reg), use_bin_type=True, strict_types=True)
    assert decode(data, Register) == reg
    big = len(keys.c1.data) >= _BIN_BY_REFERENCE
    assert big == (ps != "paper")  # both paths are exercised
    # The pieces a shared-memory sender writes are the message, large bins not copied.
    chunks = encode_chunks(reg)
    assert b"".join(chunks) == data
    assert (len(chunks) > 1) == big
    if big:
        assert any(c is keys.c1.data for c in chunks)
    with pytest.raises(ProtocolError) as info:
        encode_chunks(reg, max_size=len(data) - 1)
    assert info.value.code is ErrorCode.OVERSIZE


@functools.cache
def _large_register() -> Register:
    """A Register of 4 MiB and more (paper-N60): decoded by the zero-copy reader."""
    keys = EvalKeys(
        **{
            k: random_block("paper-N60", "enc2", (), 3 + i)
            for i, k in enumerate(("c1", "c2", "one", "gain"))
        }
    )
    return Register(
        agent_id=0,
        param_set="paper-N60",
        key_set_id=key_set_id(keys),
        eval_keys=keys,
        edges=[EdgeSpec(edge="1-2", estimating=True)],
    )


def test_large_register_is_above_the_zero_copy_threshold() -> None:
    from protocol.codec import _VIEWS_FROM_SIZE

    assert len(encode(_large_register())) >= _VIEWS_FROM_SIZE


def test_smaller_messages_decode_to_bytes() -> None:
    # Below the threshold msgpack's copy is cheaper than the zero-copy reader.
    keys = EvalKeys(
        **{k: random_block("paper-N30", "enc2", (), 3) for k in ("c1", "c2", "one", "gain")}
    )
    reg = Register(
        agent_id=0,
        param_set="paper-N30",
        key_set_id=key_set_id(keys),
        eval_keys=keys,
        edges=[EdgeSpec(edge="1-2", estimating=True)],
    )
    back = decode(encode(reg), Register)
    assert type(back.eval_keys.c1.data) is bytes and back == reg


def test_large_messages_decode_to_views_of_the_received_bytes() -> None:
    # A 26 MB step request is not copied again by the decoder: its blocks view the input.
    reg = _large_register()
    data = encode(reg)
    back = decode(data, Register)
    block = back.eval_keys.c1.data
    assert isinstance(block, memoryview) and block.readonly and block.obj is data
    assert back == reg and encode(back) == data  # equal, and re-encoded byte for byte
    # a mutable buffer is copied (a view of it could change under the decoded message)
    assert type(decode(bytearray(data), Register).eval_keys.c1.data) is bytes


def test_writable_views_are_not_accepted_as_block_data() -> None:
    reg = _large_register()
    fields = reg.eval_keys.c1.model_dump()
    fields["data"] = memoryview(bytearray(fields["data"]))
    with pytest.raises(ValidationError):
        CiphertextBlock(**fields)


@settings(max_examples=150, deadline=None)
@given(st.data())
def test_fuzz_mutated_large_messages(data: st.DataObject) -> None:
    # The zero-copy reader serves messages of 4 MiB and more: hostile ones get typed errors.
    from protocol.codec import _VIEWS_FROM_SIZE

    base = bytearray(encode(_large_register()))
    for _ in range(data.draw(st.integers(1, 4))):
        pos = data.draw(st.one_of(st.integers(0, 400), st.integers(0, len(base) - 1)))
        base[pos] = data.draw(st.integers(0, 255))
    cut = data.draw(st.one_of(st.just(len(base)), st.integers(_VIEWS_FROM_SIZE, len(base))))
    try:
        decode(bytes(base[:cut]), Register)
    except ProtocolError as exc:
        assert exc.code is not ErrorCode.INTERNAL, exc

"""Conformance cases on refused steps: each malformed input gets its documented error code.

Every case ends by checking that the valid step at the refused request's seq is still served:
no refusal consumes a seq (docs/protocol.md §7).
"""

from __future__ import annotations

import secrets
from collections.abc import Callable
from typing import Final, Literal

from heform.conformance.agents import PreparedStep, SuiteAgent, as_map, oversize_payload, pack
from heform.conformance.context import CaseContext, SeqRule, other_param_set
from protocol.codec import SIZE_LIMITS, encode
from protocol.messages import MAX_AGENT_ID
from protocol.wire import ErrorCode, context_for

#: moving 64 MiB through a remote router takes longer than a normal reply
OVERSIZE_WAIT_FACTOR: Final = 3.0
#: ids for "never registered": drawn at random per run, far above the sequential case ids,
#: so that a second run against the same edge does not reuse one
UNKNOWN_AGENT_IDS: Final = (60_000, MAX_AGENT_ID - 4)


def _refused(
    ctx: CaseContext,
    data: Callable[[SuiteAgent, PreparedStep], bytes],
    code: ErrorCode,
    rule: SeqRule = "exact",
    *,
    channel: Literal["register", "step"] = "step",
    timeout_s: float | None = None,
) -> str:
    """Register, publish the bytes ``data`` makes of a valid step, expect ``code``, then check
    that the valid step at the same seq is served (no refusal consumes a seq, §7)."""
    a = ctx.new_agent()
    ctx.register(a)
    prepared = a.prepare()
    ctx.publish(a.agent_id, channel, data(a, prepared))
    err = ctx.expect_error(a.agent_id, code, prepared.seq, rule, timeout_s=timeout_s)
    seq = "nil" if err.seq is None else str(err.seq)
    return (
        f"{err.code.value} (seq {seq}): {err.message[:80]!r}; {ctx.served_at_same_seq(a, prepared)}"
    )


def _edit(edit: Callable[[dict, SuiteAgent], None]) -> Callable[[SuiteAgent, PreparedStep], bytes]:
    """Bytes of the valid step after ``edit`` changed its msgpack map in place."""

    def make(a: SuiteAgent, p: PreparedStep) -> bytes:
        m = as_map(p.payload)
        edit(m, a)
        return pack(m)

    return make


def case_malformed_msgpack(ctx: CaseContext) -> str:
    """Bytes that are not msgpack → MALFORMED with a nil seq."""
    return _refused(ctx, lambda a, p: b"\xc1\x00\xff", ErrorCode.MALFORMED, "nil")


def case_malformed_trailing_bytes(ctx: CaseContext) -> str:
    """A valid step followed by one more byte → MALFORMED."""
    return _refused(ctx, lambda a, p: p.payload + b"\x00", ErrorCode.MALFORMED, "exact_or_nil")


def case_unsupported_version(ctx: CaseContext) -> str:
    """v = 2 → UNSUPPORTED_VERSION, whatever the rest holds."""

    def edit(m: dict, a: SuiteAgent) -> None:
        m["v"] = 2

    return _refused(ctx, _edit(edit), ErrorCode.UNSUPPORTED_VERSION, "exact_or_nil")


def case_unknown_key_set(ctx: CaseContext) -> str:
    """A registered agent naming a key set the edge never saw → UNKNOWN_KEY_SET."""

    def edit(m: dict, a: SuiteAgent) -> None:
        m["key_set_id"] = secrets.token_hex(32)

    return _refused(ctx, _edit(edit), ErrorCode.UNKNOWN_KEY_SET)


def case_unknown_agent(ctx: CaseContext) -> str:
    """A step from an agent id that never registered → UNKNOWN_AGENT."""
    low, high = UNKNOWN_AGENT_IDS
    a = ctx.new_agent(agent_id=low + secrets.randbelow(high - low))
    prepared = ctx.step(a)
    err = ctx.expect_error(a.agent_id, ErrorCode.UNKNOWN_AGENT, prepared.seq)
    ctx.register(a)
    return (
        f"{err.code.value} for agent {a.agent_id}; registered, "
        f"{ctx.served_at_same_seq(a, prepared)}"
    )


def case_wrong_param_set(ctx: CaseContext) -> str:
    """A step whose blocks are of another set than the registered one → WRONG_PARAM_SET."""
    a = ctx.new_agent()
    ctx.register(a)
    other = SuiteAgent(a.agent_id, other_param_set(a.param_set))
    prepared = a.prepare()
    req = other.prepare(prepared.seq).request.model_copy(update={"key_set_id": a.key_set_id})
    ctx.publish(a.agent_id, "step", encode(req))
    err = ctx.expect_error(a.agent_id, ErrorCode.WRONG_PARAM_SET, prepared.seq)
    return f"{err.code.value} for {other.param_set} blocks on a {a.param_set} key set; " + (
        ctx.served_at_same_seq(a, prepared)
    )


def case_wrong_param_set_unknown(ctx: CaseContext) -> str:
    """A block naming an unknown parameter set → WRONG_PARAM_SET."""

    def edit(m: dict, a: SuiteAgent) -> None:
        m["edges"][0]["e"]["param_set"] = "nosuchset"

    return _refused(ctx, _edit(edit), ErrorCode.WRONG_PARAM_SET)


def case_bad_shape(ctx: CaseContext) -> str:
    """An Enc of shape [2] where the position needs shape [] → BAD_SHAPE."""

    def edit(m: dict, a: SuiteAgent) -> None:
        e = m["edges"][0]["e"]
        e["shape"] = [2]
        e["data"] = e["data"] * 2  # a consistent enc [2] block, at the wrong position

    return _refused(ctx, _edit(edit), ErrorCode.BAD_SHAPE)


def case_bad_shape_length(ctx: CaseContext) -> str:
    """A block one entry short of its shape → BAD_SHAPE."""

    def edit(m: dict, a: SuiteAgent) -> None:
        e = m["edges"][0]["e"]
        e["data"] = e["data"][: -e["width"]]

    return _refused(ctx, _edit(edit), ErrorCode.BAD_SHAPE)


def case_out_of_range(ctx: CaseContext) -> str:
    """A ciphertext entry equal to q (entries must lie in [0, q)) → OUT_OF_RANGE."""
    ring = context_for(ctx.config.param_set).ring
    q, width = ring.q, ring.width
    if q >= 1 << (8 * width):
        return f"not applicable: every {width}-byte entry is < q = {q}"

    def edit(m: dict, a: SuiteAgent) -> None:
        e = m["edges"][0]["e"]
        e["data"] = q.to_bytes(width, "little") + e["data"][width:]

    return _refused(ctx, _edit(edit), ErrorCode.OUT_OF_RANGE)


def case_oversize(ctx: CaseContext) -> str:
    """A step one byte over the step limit → OVERSIZE, decided before parsing."""
    limit = SIZE_LIMITS["step"]
    return (
        _refused(
            ctx,
            lambda a, p: oversize_payload(p.payload, limit),
            ErrorCode.OVERSIZE,
            "exact_or_nil",
            timeout_s=ctx.timeout * OVERSIZE_WAIT_FACTOR,
        )
        + f" ({limit + 1} bytes sent)"
    )


def case_bad_type_key(ctx: CaseContext) -> str:
    """A step published on the register key → BAD_TYPE."""
    return _refused(ctx, lambda a, p: p.payload, ErrorCode.BAD_TYPE, "exact_or_nil",
                    channel="register")  # fmt: skip


def case_bad_type_field(ctx: CaseContext) -> str:
    """key_set_id as bin instead of str → BAD_TYPE."""

    def edit(m: dict, a: SuiteAgent) -> None:
        m["key_set_id"] = bytes.fromhex(m["key_set_id"])

    return _refused(ctx, _edit(edit), ErrorCode.BAD_TYPE)


def case_missing_field(ctx: CaseContext) -> str:
    """A step without ``mode`` → MISSING_FIELD."""

    def edit(m: dict, a: SuiteAgent) -> None:
        del m["mode"]

    return _refused(ctx, _edit(edit), ErrorCode.MISSING_FIELD)


def case_missing_nil_field(ctx: CaseContext) -> str:
    """A nil ``estimator`` left out instead of written as nil → MISSING_FIELD."""

    def edit(m: dict, a: SuiteAgent) -> None:
        edge = next(e for e in m["edges"] if e["estimator"] is None)
        del edge["estimator"]

    return _refused(ctx, _edit(edit), ErrorCode.MISSING_FIELD)


def case_agent_id_mismatch_step(ctx: CaseContext) -> str:
    """Agent B's step on agent A's key → MALFORMED on A's error key; B's state untouched."""
    a, b = ctx.new_agent(), ctx.new_agent()
    ctx.register(a)
    ctx.register(b)
    prepared = b.prepare()
    ctx.publish(a.agent_id, "step", prepared.payload)
    err = ctx.expect_error(a.agent_id, ErrorCode.MALFORMED, prepared.seq)
    ctx.publish(b.agent_id, "step", prepared.payload)
    ctx.expect_result(b, prepared)
    return (
        f"{err.code.value} on agent {a.agent_id}'s key; the same step on agent {b.agent_id}'s "
        f"own key then served (seq not consumed); {ctx.healthy(a)}"
    )


def case_agent_id_mismatch_register(ctx: CaseContext) -> str:
    """Agent B's Register on agent A's key → MALFORMED; B's keys are not stored."""
    a, b = ctx.new_agent(), ctx.new_agent()
    ctx.register(a)
    ctx.publish(a.agent_id, "register", b.register_payload)
    err = ctx.expect_error(a.agent_id, ErrorCode.MALFORMED, None, "nil")
    probe = ctx.step(b)
    # The point here is "not stored"; which of the two codes is right is case unknown_agent's.
    ctx.expect_error(
        b.agent_id, ErrorCode.UNKNOWN_AGENT, probe.seq, also=(ErrorCode.UNKNOWN_KEY_SET,)
    )
    return f"{err.code.value} on agent {a.agent_id}'s key; B not registered; {ctx.healthy(a)}"


def case_estimator_missing(ctx: CaseContext) -> str:
    """A nil estimator on an edge registered as estimating → MALFORMED."""

    def edit(m: dict, a: SuiteAgent) -> None:
        edge = next(e for e in m["edges"] if a.estimating[e["edge"]])
        edge["estimator"] = None

    return _refused(ctx, _edit(edit), ErrorCode.MALFORMED)


def case_estimator_extra(ctx: CaseContext) -> str:
    """Estimator inputs on an edge registered as not estimating → MALFORMED."""

    def edit(m: dict, a: SuiteAgent) -> None:
        donor = next(e for e in m["edges"] if a.estimating[e["edge"]])
        edge = next(e for e in m["edges"] if not a.estimating[e["edge"]])
        edge["estimator"] = donor["estimator"]

    return _refused(ctx, _edit(edit), ErrorCode.MALFORMED)

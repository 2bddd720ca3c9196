"""Conformance cases on registration: acks, idempotence, refused Registers, new key sets."""

from __future__ import annotations

from heform.conformance.agents import PreparedStep, ResultMismatch, SuiteAgent, as_map, pack
from heform.conformance.context import CaseContext, CaseFailure, other_param_set, require
from protocol.messages import StepResult
from protocol.wire import ErrorCode


def case_register(ctx: CaseContext) -> str:
    """Register → RegisterAck with the agent id and the key set's id."""
    a = ctx.new_agent()
    ack = ctx.register(a)
    return f"register_ack from {ack.edge_id}, key set {ack.key_set_id[:12]}…; {ctx.healthy(a)}"


def case_register_idempotent(ctx: CaseContext) -> str:
    """The same key set registered again is acked again and keeps its seq state."""
    a = ctx.new_agent()
    ctx.register(a)
    first = ctx.serve(a)
    ctx.register(a)
    ctx.publish(a.agent_id, "step", first.payload)
    ctx.expect_error(a.agent_id, ErrorCode.DUPLICATE_SEQ, first.seq)
    return f"acked twice; seq {first.seq} still answered (DUPLICATE_SEQ); {ctx.healthy(a)}"


def case_register_bad_key_set_id(ctx: CaseContext) -> str:
    """A Register whose key_set_id is not the hash of its keys → MALFORMED."""
    a = ctx.new_agent()
    reg = as_map(a.register_payload)
    reg["key_set_id"] = "0" * 64
    ctx.publish(a.agent_id, "register", pack(reg))
    err = ctx.expect_error(a.agent_id, ErrorCode.MALFORMED, None, "nil")
    ctx.register(a)
    return f"{err.code.value}; then registered properly, {ctx.healthy(a)}"


def case_register_wrong_param_set(ctx: CaseContext) -> str:
    """A Register naming another parameter set than its keys' → WRONG_PARAM_SET."""
    a = ctx.new_agent()
    reg = as_map(a.register_payload)
    reg["param_set"] = other_param_set(a.param_set)
    ctx.publish(a.agent_id, "register", pack(reg))
    err = ctx.expect_error(a.agent_id, ErrorCode.WRONG_PARAM_SET, None, "nil")
    ctx.register(a)
    return f"{err.code.value}; then registered properly, {ctx.healthy(a)}"


def case_new_key_set(ctx: CaseContext) -> str:
    """New keys for the same agent replace the old set, whose seq state starts fresh."""
    old = ctx.new_agent()
    ctx.register(old)
    served = ctx.serve(old, seq=5)
    new = ctx.new_agent(agent_id=old.agent_id)
    ctx.register(new)
    refused = ctx.step(old, seq=served.seq + 1)
    ctx.expect_error(old.agent_id, ErrorCode.UNKNOWN_KEY_SET, refused.seq)
    restart = ctx.serve(new, seq=0)
    return (
        f"old key set refused (UNKNOWN_KEY_SET) after the new one registered; new key set "
        f"served from seq {restart.seq}"
    )


def _register_edges(a: SuiteAgent, estimating: dict[str, bool]) -> bytes:
    """The agent's Register (same key set) naming only ``estimating``'s edges, with its flags."""
    reg = as_map(a.register_payload)
    reg["edges"] = [{"edge": lab, "estimating": est} for lab, est in estimating.items()]
    return pack(reg)


def _step_edges(
    p: PreparedStep, keep: set[str], nil_estimator: frozenset[str] = frozenset()
) -> bytes:
    """The valid step ``p`` with only the edges in ``keep``, estimator nil on ``nil_estimator``."""
    m = as_map(p.payload)
    m["edges"] = [e for e in m["edges"] if e["edge"] in keep]
    for e in m["edges"]:
        if e["edge"] in nil_estimator:
            e["estimator"] = None
    return pack(m)


def _expect_partial(
    ctx: CaseContext, a: SuiteAgent, p: PreparedStep, estimating: dict[str, bool]
) -> StepResult:
    """The result of a step with the edges of ``estimating`` only; gradients decrypt exactly."""
    reply = ctx.answer(a.agent_id, p.seq)
    msg = reply.message
    require(isinstance(msg, StepResult), f"step seq {p.seq} refused: {reply.describe()}")
    assert isinstance(msg, StepResult)
    try:
        a.verify_gradients(p, msg, estimating)
    except ResultMismatch as exc:
        raise CaseFailure(f"result of seq {p.seq}: {exc}") from None
    return msg


def case_reregister_edges(ctx: CaseContext) -> str:
    """The same key set registered again with other edges: the new edges are the agent's."""
    a = ctx.new_agent()
    ctx.register(a)
    ctx.serve(a)
    fixed = {lab: est for lab, est in a.estimating.items() if not est}  # the head-side edge
    ctx.register(a, _register_edges(a, fixed))
    fewer = a.prepare()
    ctx.publish(a.agent_id, "step", _step_edges(fewer, set(fixed)))
    _expect_partial(ctx, a, fewer, fixed)
    full = a.prepare()
    ctx.publish(a.agent_id, "step", full.payload)
    err = ctx.expect_error(a.agent_id, ErrorCode.MALFORMED, full.seq)
    ctx.register(a)
    return (
        f"re-registered with {sorted(fixed)}: a step with those edges served, one with the old "
        f"edges {err.code.value}; registered back, {ctx.served_at_same_seq(a, full)}"
    )


def case_reregister_estimating(ctx: CaseContext) -> str:
    """The same key set registered again with other estimating flags: the new flags hold."""
    a = ctx.new_agent()
    ctx.register(a)
    ctx.serve(a)
    flags = dict.fromkeys(a.estimating, False)
    ctx.register(a, _register_edges(a, flags))
    full = a.prepare()
    ctx.publish(a.agent_id, "step", full.payload)
    err = ctx.expect_error(a.agent_id, ErrorCode.MALFORMED, full.seq)
    plain = a.prepare()
    was = {lab for lab, est in a.estimating.items() if est}
    ctx.publish(a.agent_id, "step", _step_edges(plain, set(a.estimating), frozenset(was)))
    _expect_partial(ctx, a, plain, flags)
    ctx.register(a)
    return (
        f"re-registered with no estimating edge: estimator inputs on {sorted(was)} "
        f"{err.code.value}, nil ones served with nil compensation; registered back, "
        f"{ctx.healthy(a)}"
    )

"""Conformance cases on what the edge signs and publishes: signed replies, the status stream."""

from __future__ import annotations

from heform.conformance.context import CaseContext, require
from protocol import keys as K
from protocol.auth import TrustedEdges, format_public_key
from protocol.messages import StepResult
from protocol.wire import ErrorCode


def case_replies_signed(ctx: CaseContext) -> str:
    """register_ack, result and error each carry the edge's signature over the request."""
    a = ctx.new_agent()
    ctx.register(a)
    first = ctx.serve(a)
    ctx.publish(a.agent_id, "step", first.payload)
    ctx.expect_error(a.agent_id, ErrorCode.DUPLICATE_SEQ, first.seq)
    replies = ctx.link.inbox(a.agent_id).replies()
    kinds = {r.channel for r in replies if r.message is not None}
    require(kinds >= {"register_ack", "result", "error"}, f"replies seen: {sorted(kinds)}")
    bad = [p for r in replies if (p := ctx.signature_problem(r)) is not None]
    require(not bad, bad[0] if bad else "")
    signers = sorted({format_public_key(r.attachment[:32]) for r in replies if r.attachment})
    pinned = "a pinned key" if ctx.config.trusted is not None else "one key (none pinned)"
    return f"{len(replies)} replies signed by {pinned}: {', '.join(s[:20] + '…' for s in signers)}"


def case_signature_binds_request(ctx: CaseContext) -> str:
    """A result's signature is valid for its own seq, agent and key set only."""
    a = ctx.new_agent()
    ctx.register(a)
    prepared = ctx.serve(a)
    reply = next(
        r
        for r in ctx.link.inbox(a.agent_id).replies()
        if isinstance(r.message, StepResult) and r.message.seq == prepared.seq
    )
    require(reply.attachment is not None, f"unsigned {reply.describe()}")
    assert reply.attachment is not None
    trusted = TrustedEdges.of([reply.attachment[:32]])
    fleet, att, data = ctx.link.fleet, reply.attachment, reply.payload
    ok = trusted.verify(att, fleet, "result", a.agent_id, a.key_set_id, prepared.seq, data)
    require(ok, "the result's signature does not verify for its own request")
    moved = {
        "the next seq": (fleet, a.agent_id, a.key_set_id, prepared.seq + 1, data),
        "another agent": (fleet, a.agent_id + 1, a.key_set_id, prepared.seq, data),
        "another key set": (fleet, a.agent_id, "0" * 64, prepared.seq, data),
        "another fleet": (fleet + "x", a.agent_id, a.key_set_id, prepared.seq, data),
        "other bytes": (fleet, a.agent_id, a.key_set_id, prepared.seq, data + b"\x00"),
    }
    for what, (f, aid, ksid, seq, payload) in moved.items():
        require(
            not trusted.verify(att, f, "result", aid, ksid, seq, payload),
            f"the result's signature also verifies for {what}",
        )
    return f"valid for seq {prepared.seq} only (not {', '.join(moved)})"


def case_status(ctx: CaseContext) -> str:
    """The edge publishes valid EdgeStatus messages; its counters never decrease."""
    require(
        ctx.link.status.wait_any(ctx.timeout),
        f"no status on {K.edge_status_pattern(ctx.link.fleet)} within {ctx.timeout:g} s",
    )
    seen = ctx.link.status.snapshot()
    bad = [f"{key}: {problem}" for key, s, problem in seen if s is None]
    require(not bad, f"invalid status: {bad[:1]}")
    last: dict[str, tuple[float, int, int]] = {}
    for key, s, _ in seen:
        assert s is not None
        edge = K.parse_edge_key(key, ctx.link.fleet).edge_id
        require(edge == s.edge_id, f"status on {key} names edge {s.edge_id!r}")
        now = (s.uptime_s, s.served, s.errors)
        if edge in last:
            prev = last[edge]
            require(
                all(n >= p for n, p in zip(now, prev, strict=True)),
                f"edge {edge}: (uptime, served, errors) went from {prev} to {now}",
            )
        last[edge] = now
    edge, (_, served, errors) = next(iter(last.items()))
    return f"{len(seen)} valid status message(s); {edge}: served {served}, errors {errors}"

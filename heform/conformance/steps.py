"""Conformance cases on valid steps and seqs: exact results, concurrency, duplicates, stale seqs."""

from __future__ import annotations

from typing import Literal

from heform.conformance.agents import as_map, pack
from heform.conformance.context import CaseContext
from protocol.wire import ErrorCode, context_for

# -- valid steps --------------------------------------------------------------------------


def _steps(ctx: CaseContext, mode: Literal["evolve", "refresh"], n: int = 3) -> str:
    """``n`` valid steps of one agent in ``mode``, every decrypted integer checked."""
    a = ctx.new_agent(mode=mode)
    ctx.register(a)
    integers = 0
    seqs = []
    for _ in range(n):
        prepared = ctx.serve(a)
        integers += prepared.integers
        seqs.append(prepared.seq)
    state = "ξ carried as the edge returned it" if mode == "evolve" else "ξ re-encrypted each step"
    return (
        f"seqs {seqs}: all {integers} decrypted integers equal the exact products "
        f"(gradient, compensation, ξ_next); {state}"
    )


def case_step_evolve(ctx: CaseContext) -> str:
    """Valid steps in mode evolve decrypt to the exact integer products."""
    return _steps(ctx, "evolve")


def case_step_refresh(ctx: CaseContext) -> str:
    """Valid steps in mode refresh decrypt to the exact integer products."""
    return _steps(ctx, "refresh")


def case_concurrent_agents(ctx: CaseContext) -> str:
    """Several agents stepping at once each get their own correct result."""
    n = max(2, ctx.config.concurrent_agents)
    agents = [ctx.new_agent() for _ in range(n)]
    for a in agents:
        ctx.register(a)
    rounds = 2
    for _ in range(rounds):
        prepared = [a.prepare() for a in agents]  # encrypt first, then send in one burst
        for a, p in zip(agents, prepared, strict=True):
            ctx.publish(a.agent_id, "step", p.payload)
        for a, p in zip(agents, prepared, strict=True):
            ctx.expect_result(a, p)
    ids = [a.agent_id for a in agents]
    return f"agents {ids[0]}…{ids[-1]} × {rounds} rounds at once: every result its own, exact"


# -- sequence numbers --------------------------------------------------------------------------


def case_duplicate_seq(ctx: CaseContext) -> str:
    """The same seq again → DUPLICATE_SEQ (answered once, never re-served)."""
    a = ctx.new_agent()
    ctx.register(a)
    first = ctx.serve(a, seq=3)
    ctx.publish(a.agent_id, "step", first.payload)
    err = ctx.expect_error(a.agent_id, ErrorCode.DUPLICATE_SEQ, first.seq)
    return f"{err.code.value} for seq {first.seq}; {ctx.healthy(a)}"


def case_stale_seq(ctx: CaseContext) -> str:
    """An older seq → STALE_SEQ, repeats of older seqs included; gaps are served."""
    a = ctx.new_agent()
    ctx.register(a)
    low = ctx.serve(a, seq=3)
    ctx.serve(a, seq=10)  # a gap of 7: allowed
    older = ctx.step(a, seq=5)
    ctx.expect_error(a.agent_id, ErrorCode.STALE_SEQ, older.seq)
    ctx.publish(a.agent_id, "step", older.payload)
    ctx.expect_error(a.agent_id, ErrorCode.STALE_SEQ, older.seq)
    ctx.publish(a.agent_id, "step", low.payload)
    ctx.expect_error(a.agent_id, ErrorCode.STALE_SEQ, low.seq)
    return f"seq 3, 10 served; 5, 5 again and 3 again STALE_SEQ; {ctx.healthy(a)}"


def case_refusal_answered_per_request(ctx: CaseContext) -> str:
    """A refused request sent twice is refused twice; only the result consumes the seq."""
    ring = context_for(ctx.config.param_set).ring
    q, width = ring.q, ring.width
    a = ctx.new_agent()
    ctx.register(a)
    prepared = a.prepare()
    m = as_map(prepared.payload)
    if q < 1 << (8 * width):  # an entry equal to q: OUT_OF_RANGE, found after the seq check
        e = m["edges"][0]["e"]
        e["data"] = q.to_bytes(width, "little") + e["data"][width:]
        code = ErrorCode.OUT_OF_RANGE
    else:
        m["edges"][0]["e"]["data"] = m["edges"][0]["e"]["data"][:-width]
        code = ErrorCode.BAD_SHAPE
    bad = pack(m)
    for _ in range(2):
        ctx.publish(a.agent_id, "step", bad)
        ctx.expect_error(a.agent_id, code, prepared.seq)
    served = ctx.served_at_same_seq(a, prepared)
    ctx.publish(a.agent_id, "step", prepared.payload)
    ctx.expect_error(a.agent_id, ErrorCode.DUPLICATE_SEQ, prepared.seq)
    return f"{code.value} twice for seq {prepared.seq}; {served}; then DUPLICATE_SEQ"

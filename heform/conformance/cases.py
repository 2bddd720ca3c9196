"""The conformance cases: each sends one documented situation and checks the documented answer.

A case is a function ``(CaseContext) -> str``: it returns a one-line detail when the edge
behaved as docs/protocol.md says, and raises :class:`CaseFailure` (or records a deferred
failure) when it did not. Every error case ends by checking that the edge still serves a valid
step of the same agent (:meth:`CaseContext.healthy`). After each case the context checks what
every case implies: each reply decodes strictly and carries a valid signature of the edge over
the request it answers (protocol/auth.py; of a pinned key if the suite has a trust list), a
result names the agent of its key, no seq gets two results, and no reply arrived that no
request asked for.
"""

from __future__ import annotations

import secrets
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Final, Literal

from heform.conformance.agents import (
    PreparedStep,
    ResultMismatch,
    SuiteAgent,
    as_map,
    oversize_payload,
    pack,
)
from heform.conformance.client import Reply, SuiteLink
from protocol import keys as K
from protocol.auth import ATTACHMENT_BYTES, TrustedEdges, format_public_key, peek_key_set_id
from protocol.codec import SIZE_LIMITS, encode
from protocol.messages import MAX_AGENT_ID, ErrorMessage, RegisterAck, StepResult
from protocol.wire import ErrorCode, context_for

SeqRule = Literal["exact", "exact_or_nil", "nil"]

#: a lost Register is re-sent this often (registering the same key set again is idempotent)
REGISTER_RETRY_S: Final = 1.0
#: moving 64 MiB through a remote router takes longer than a normal reply
OVERSIZE_WAIT_FACTOR: Final = 3.0
#: ids for "never registered": drawn at random per run, far above the sequential case ids,
#: so that a second run against the same edge does not reuse one
UNKNOWN_AGENT_IDS: Final = (60_000, MAX_AGENT_ID - 4)


class CaseFailure(Exception):
    """The edge did not do what the contract says (the text says what it did instead)."""


def require(condition: bool, detail: str) -> None:
    """Fail the case with ``detail`` unless ``condition`` holds."""
    if not condition:
        raise CaseFailure(detail)


@dataclass(frozen=True)
class SuiteConfig:
    """Settings of one suite run."""

    fleet: str = "conformance"
    timeout_s: float = 10.0
    param_set: str = "paper"
    agent_base: int = 1000
    concurrent_agents: int = 4
    #: the edge keys replies must be signed with; None: any key, but a valid signature
    trusted: TrustedEdges | None = None


class CaseContext:
    """What a case works with: fresh agent ids, the link, and request/answer helpers."""

    def __init__(
        self, link: SuiteLink, config: SuiteConfig, ids: Iterator[int], edges: list[str]
    ) -> None:
        self.link = link
        self.config = config
        self.timeout = config.timeout_s
        self.edges = edges
        self._ids = ids
        self._watched: list[int] = []
        self._key_sets: dict[int, set[str]] = {}
        self.deferred: list[str] = []

    # -- agents ------------------------------------------------------------------------------
    def new_agent(
        self,
        *,
        mode: Literal["evolve", "refresh"] = "evolve",
        agent_id: int | None = None,
        param_set: str | None = None,
    ) -> SuiteAgent:
        """A fresh test agent (fresh key) whose reply keys are already subscribed."""
        aid = next(self._ids) if agent_id is None else agent_id
        if aid not in self._watched:
            self.link.watch(aid)
            self._watched.append(aid)
        agent = SuiteAgent(aid, param_set or self.config.param_set, mode)
        self._key_sets.setdefault(aid, set()).add(agent.key_set_id)
        return agent

    def signature_problem(self, reply: Reply, key_sets: set[str] | None = None) -> str | None:
        """Why ``reply`` is not validly signed for its agent, type, key set and seq (or None)."""
        m = reply.message
        if m is None:
            return None  # reported as undecodable already
        att = reply.attachment
        if att is None:
            return f"unsigned {reply.describe()}"
        if len(att) != ATTACHMENT_BYTES:
            return f"{reply.describe()}: attachment of {len(att)} bytes, not {ATTACHMENT_BYTES}"
        trusted = self.config.trusted or TrustedEdges.of([att[:32]])
        if self.config.trusted is not None and bytes(att[:32]) not in trusted.keys:
            return f"{reply.describe()}: signed by {format_public_key(att[:32])}, not a pinned key"
        seq = getattr(m, "seq", None)
        if isinstance(m, RegisterAck):
            candidates: list[str | None] = [m.key_set_id]
        else:
            candidates = sorted(self._key_sets.get(reply.key_agent, set()) if key_sets is None
                                else key_sets)  # fmt: skip
            if isinstance(m, ErrorMessage):
                candidates.append(None)
        fleet = self.link.fleet
        for ksid in candidates:
            if trusted.verify(att, fleet, m.type, reply.key_agent, ksid, seq, reply.payload):
                return None
        return f"{reply.describe()}: the signature does not cover this agent, key set and seq"

    def publish(self, agent_id: int, channel: Literal["register", "step"], data: bytes) -> None:
        """Put ``data`` on the agent's register or step key."""
        ksid = peek_key_set_id(data)  # an error answering it is signed over this key set
        if ksid is not None:
            self._key_sets.setdefault(agent_id, set()).add(ksid)
        self.link.publish(K.agent_key(self.link.fleet, agent_id, channel), data)

    # -- registration --------------------------------------------------------------------------
    def register(self, agent: SuiteAgent, payload: bytes | None = None) -> RegisterAck:
        """Register (re-sending a lost Register); the ack must name the agent and key set.

        ``payload`` replaces the agent's own Register (the same key set with other edges).
        """
        inbox = self.link.inbox(agent.agent_id)
        data = agent.register_payload if payload is None else payload
        deadline = time.monotonic() + self.timeout

        def match(r: Reply) -> bool:
            m = r.message
            if isinstance(m, RegisterAck):
                return m.key_set_id == agent.key_set_id  # not a late ack of an older key set
            # a register carries no seq, so its errors have none; undecodable: report it
            return r.channel == "error" and (m is None or getattr(m, "seq", None) is None)

        while True:
            self.publish(agent.agent_id, "register", data)
            wait = min(REGISTER_RETRY_S, max(0.0, deadline - time.monotonic()))
            reply = inbox.wait(match, wait)
            if reply is not None:
                break
            if time.monotonic() >= deadline:
                others = [r.describe() for r in inbox.unmatched() if r.channel == "register_ack"]
                raise CaseFailure(
                    f"no register_ack for agent {agent.agent_id}, key set "
                    f"{agent.key_set_id[:12]}… within {self.timeout:g} s"
                    + (f"; other acks: {others[:2]}" if others else "")
                )
        msg = reply.message
        require(msg is not None, f"register answered by {reply.describe()}")
        require(not isinstance(msg, ErrorMessage), f"register refused: {reply.describe()}")
        assert isinstance(msg, RegisterAck)
        require(
            msg.agent_id == agent.agent_id,
            f"register_ack names agent {msg.agent_id}, expected {agent.agent_id}",
        )
        require(
            not self.edges or msg.edge_id in self.edges,
            f"register_ack from edge {msg.edge_id!r}, but the live edge(s) are {self.edges}",
        )
        agent.edge_id = msg.edge_id
        return msg

    # -- steps -----------------------------------------------------------------------------------
    def answer(self, agent_id: int, seq: int | None, timeout_s: float | None = None) -> Reply:
        """The edge's answer (result or error) to the request with ``seq`` on this agent's keys.

        With ``seq`` None (an unreadable request) any error counts; an error with a nil seq
        answers any request.
        """

        def match(r: Reply) -> bool:
            if r.channel not in ("result", "error"):
                return False
            m = r.message
            if m is None:
                return True  # an undecodable reply: report it instead of waiting on
            if isinstance(m, ErrorMessage):
                return seq is None or m.seq is None or m.seq == seq
            return isinstance(m, StepResult) and seq is not None and m.seq == seq

        wait = self.timeout if timeout_s is None else timeout_s
        reply = self.link.inbox(agent_id).wait(match, wait)
        what = "the request" if seq is None else f"seq {seq}"
        require(reply is not None, f"no answer to {what} of agent {agent_id} within {wait:g} s")
        assert reply is not None
        require(reply.message is not None, f"answer to {what}: {reply.describe()}")
        return reply

    def step(self, agent: SuiteAgent, seq: int | None = None) -> PreparedStep:
        """Prepare and publish a valid step (no waiting)."""
        prepared = agent.prepare(seq)
        self.publish(agent.agent_id, "step", prepared.payload)
        return prepared

    def expect_result(self, agent: SuiteAgent, prepared: PreparedStep) -> StepResult:
        """Wait for the result of ``prepared`` and check every decrypted integer."""
        reply = self.answer(agent.agent_id, prepared.seq)
        msg = reply.message
        require(isinstance(msg, StepResult), f"step seq {prepared.seq} refused: {reply.describe()}")
        assert isinstance(msg, StepResult)
        try:
            agent.verify(prepared, msg)
        except ResultMismatch as exc:
            raise CaseFailure(f"result of seq {prepared.seq}: {exc}") from None
        return msg

    def serve(self, agent: SuiteAgent, seq: int | None = None) -> PreparedStep:
        """One valid step, answered by a correct result."""
        prepared = self.step(agent, seq)
        self.expect_result(agent, prepared)
        return prepared

    def served_at_same_seq(self, agent: SuiteAgent, prepared: PreparedStep) -> str:
        """The valid step at a refused request's seq is served: a refusal consumes no seq."""
        self.publish(agent.agent_id, "step", prepared.payload)
        reply = self.answer(agent.agent_id, prepared.seq)
        msg = reply.message
        if isinstance(msg, ErrorMessage) and msg.code in (
            ErrorCode.DUPLICATE_SEQ,
            ErrorCode.STALE_SEQ,
        ):
            raise CaseFailure(
                f"the refusal consumed seq {prepared.seq}: the valid step at that seq then got "
                f"{reply.describe()}"
            )
        require(isinstance(msg, StepResult), f"valid retry refused: {reply.describe()}")
        assert isinstance(msg, StepResult)
        try:
            agent.verify(prepared, msg)
        except ResultMismatch as exc:
            raise CaseFailure(f"result of seq {prepared.seq}: {exc}") from None
        return f"then the valid step at seq {prepared.seq} served (seq not consumed)"

    def healthy(self, agent: SuiteAgent) -> str:
        """The edge still serves a valid step of ``agent`` (its next seq)."""
        prepared = self.serve(agent)
        return f"then seq {prepared.seq} served correctly"

    def expect_error(
        self,
        agent_id: int,
        code: ErrorCode,
        seq: int | None,
        rule: SeqRule = "exact",
        *,
        also: tuple[ErrorCode, ...] = (),
        timeout_s: float | None = None,
    ) -> ErrorMessage:
        """Wait for the error answering ``seq``; a wrong code is a deferred failure."""
        reply = self.answer(agent_id, seq, timeout_s)
        msg = reply.message
        require(isinstance(msg, ErrorMessage), f"expected {code.value}, got {reply.describe()}")
        assert isinstance(msg, ErrorMessage)
        if msg.code != code and msg.code not in also:
            self.deferred.append(
                f"expected {code.value}, got {msg.code.value}: {msg.message[:200]!r}"
            )
        if rule == "exact":
            ok = msg.seq == seq
        elif rule == "exact_or_nil":
            ok = msg.seq is None or msg.seq == seq
        else:
            ok = msg.seq is None
        if not ok:
            want = {"exact": _seq_text(seq), "exact_or_nil": f"{_seq_text(seq)} or nil"}
            self.deferred.append(
                f"{msg.code.value} carries seq {_seq_text(msg.seq)}, expected "
                f"{want.get(rule, 'nil')} (the refused request's seq, nil only if unreadable)"
            )
        if msg.agent_id not in (None, agent_id):
            self.deferred.append(
                f"{msg.code.value} on agent {agent_id}'s error key names agent {msg.agent_id}"
            )
        return msg

    # -- after the case --------------------------------------------------------------------
    def close(self) -> list[str]:
        """Checks every case implies; unsubscribe. Returns the problems found."""
        problems: list[str] = []
        for aid in self._watched:
            inbox = self.link.inbox(aid)
            results: dict[int, int] = {}
            for r in inbox.replies():
                m = r.message
                if m is None:
                    problems.append(f"agent {aid}: {r.describe()}")
                    continue
                bad = self.signature_problem(r)
                if bad is not None:
                    problems.append(f"agent {aid}: {bad}")
                if isinstance(m, StepResult | RegisterAck) and m.agent_id != aid:
                    problems.append(f"agent {aid}'s {r.channel} key carried agent {m.agent_id}'s")
                if isinstance(m, StepResult):
                    results[m.seq] = results.get(m.seq, 0) + 1
            problems += [
                f"agent {aid}: {n} results for seq {s}" for s, n in results.items() if n > 1
            ]
            for r in inbox.unmatched():
                # extra acks are expected when a Register was re-sent
                if r.message is not None and r.channel != "register_ack":
                    problems.append(f"agent {aid}: unrequested {r.describe()}")
            self.link.unwatch(aid)
        return problems


Case = Callable[[CaseContext], str]


def _seq_text(seq: int | None) -> str:
    return "nil" if seq is None else str(seq)


# -- registration ------------------------------------------------------------------------------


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
    reg["param_set"] = _other_param_set(a.param_set)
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


# -- valid steps --------------------------------------------------------------------------


def _steps(ctx: CaseContext, mode: Literal["evolve", "refresh"], n: int = 3) -> str:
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


# -- error classes -------------------------------------------------------------------------------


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


def _other_param_set(name: str) -> str:
    return "paper@N4" if name != "paper@N4" else "paper"


def case_wrong_param_set(ctx: CaseContext) -> str:
    """A step whose blocks are of another set than the registered one → WRONG_PARAM_SET."""
    a = ctx.new_agent()
    ctx.register(a)
    other = SuiteAgent(a.agent_id, _other_param_set(a.param_set))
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


# -- status ------------------------------------------------------------------------------------


# -- signed replies ------------------------------------------------------------------------------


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


#: every case in run order (the runner adds ``edge_alive`` first)
CASES: Final[dict[str, Case]] = {
    "register": case_register,
    "register_idempotent": case_register_idempotent,
    "register_bad_key_set_id": case_register_bad_key_set_id,
    "register_wrong_param_set": case_register_wrong_param_set,
    "step_evolve": case_step_evolve,
    "step_refresh": case_step_refresh,
    "concurrent_agents": case_concurrent_agents,
    "new_key_set": case_new_key_set,
    "reregister_edges": case_reregister_edges,
    "reregister_estimating": case_reregister_estimating,
    "duplicate_seq": case_duplicate_seq,
    "stale_seq": case_stale_seq,
    "refusal_answered_per_request": case_refusal_answered_per_request,
    "malformed_msgpack": case_malformed_msgpack,
    "malformed_trailing_bytes": case_malformed_trailing_bytes,
    "unsupported_version": case_unsupported_version,
    "unknown_key_set": case_unknown_key_set,
    "unknown_agent": case_unknown_agent,
    "wrong_param_set": case_wrong_param_set,
    "wrong_param_set_unknown": case_wrong_param_set_unknown,
    "bad_shape": case_bad_shape,
    "bad_shape_length": case_bad_shape_length,
    "out_of_range": case_out_of_range,
    "oversize": case_oversize,
    "bad_type_key": case_bad_type_key,
    "bad_type_field": case_bad_type_field,
    "missing_field": case_missing_field,
    "missing_nil_field": case_missing_nil_field,
    "estimator_missing": case_estimator_missing,
    "estimator_extra": case_estimator_extra,
    "agent_id_mismatch_step": case_agent_id_mismatch_step,
    "agent_id_mismatch_register": case_agent_id_mismatch_register,
    "replies_signed": case_replies_signed,
    "signature_binds_request": case_signature_binds_request,
    "status": case_status,
}
CASE_NAMES: Final[tuple[str, ...]] = ("edge_alive", *CASES)

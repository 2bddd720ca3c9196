"""What a conformance case works with: the suite's settings, fresh agents, request/answer helpers.

A case is a function ``(CaseContext) -> str``: it returns a one-line detail when the edge
behaved as docs/protocol.md says, and raises :class:`CaseFailure` (or records a deferred
failure) when it did not. After each case the context checks what every case implies: each
reply decodes strictly and carries a valid signature of the edge over the request it answers
(protocol/auth.py; of a pinned key if the suite has a trust list), a result names the agent of
its key, no seq gets two results, and no reply arrived that no request asked for.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Final, Literal

from heform.conformance.agents import PreparedStep, ResultMismatch, SuiteAgent
from heform.conformance.client import Reply, SuiteLink
from protocol import keys as K
from protocol.auth import ATTACHMENT_BYTES, TrustedEdges, format_public_key, peek_key_set_id
from protocol.messages import ErrorMessage, RegisterAck, StepResult
from protocol.wire import ErrorCode

SeqRule = Literal["exact", "exact_or_nil", "nil"]

#: a lost Register is re-sent this often (registering the same key set again is idempotent)
REGISTER_RETRY_S: Final = 1.0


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


def other_param_set(name: str) -> str:
    """A parameter set other than ``name`` (for the wrong-parameter-set cases)."""
    return "paper@N4" if name != "paper@N4" else "paper"

"""Test agents of the suite: real encrypted agents under the suite's own keys, on any agent id.

A :class:`SuiteAgent` runs agent 1 of the paper's triangle (one estimating edge, one not) with
a fresh key, but speaks as agent ``agent_id``: its edge labels are renumbered so that every
edge touches that id. It builds valid Register and StepRequest messages and checks a result
by decrypting it and comparing every integer with the exact product it encrypted (nothing
else can tell a correct evaluation from a plausible-looking one). The helpers at the bottom
turn a valid message into raw msgpack maps so that cases can break exactly one rule.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Final

import msgpack

from agent_client.encrypted import EncryptedAgent, ResultRejected, StateMode, StepPrivate
from protocol.codec import encode
from protocol.control import dataflow as df
from protocol.control.law import AgentMeasurement
from protocol.control.scenario import paper_scenario
from protocol.convert import eval_keys_to_wire, inputs_to_wire
from protocol.crypto.params import get_preset
from protocol.messages import (
    MAX_AGENT_ID,
    EdgeSpec,
    Register,
    StepRequest,
    StepResult,
    key_set_id,
    parse_edge_label,
)
from protocol.wire import ProtocolError, ciphertext_from_block

#: the triangle agent every test agent imitates: tail of "1-2" (estimating), head of "3-1"
LAW_AGENT: Final = 0
#: measurements wobble by this much (metres) per agent and step, so that no two test agents
#: (or two steps) encrypt the same integers and a misrouted result cannot decrypt correctly
WOBBLE_M: Final = 0.03


class ResultMismatch(Exception):
    """A result that is not the correct answer to the step (text says what is wrong)."""


@dataclass
class PreparedStep:
    """One valid step of a test agent: the message, its bytes and the agent-private half."""

    seq: int
    mode: StateMode
    request: StepRequest
    payload: bytes
    private: StepPrivate

    @property
    def integers(self) -> int:
        """How many plaintext integers the result must decrypt to."""
        n = 0
        for pe in self.private.edges:
            n += len(pe.expect_grad)
            if pe.expect_comp is not None:
                n += len(pe.expect_comp) + 1
        return n


class SuiteAgent:
    """An encrypted agent with its own key, speaking as ``agent_id`` on the wire."""

    def __init__(self, agent_id: int, param_set: str, mode: StateMode = "evolve") -> None:
        if not 0 <= agent_id <= MAX_AGENT_ID:
            raise ValueError(f"agent id {agent_id} outside 0…{MAX_AGENT_ID}")
        scenario = paper_scenario()
        self.agent_id = agent_id
        self.param_set = param_set
        self.enc = EncryptedAgent(
            scenario.agent_law(LAW_AGENT), get_preset(param_set), mode=mode, verify=True
        )
        self._positions = scenario.positions0
        self._to_wire, self._from_wire = _relabelling(
            agent_id, [e.label for e in self.enc.law.edges]
        )
        self.estimating = {
            self._to_wire[e.label]: e.estimating and scenario.estimator for e in self.enc.law.edges
        }
        self.eval_keys = eval_keys_to_wire(self.enc.eval_keys)
        self.key_set_id = key_set_id(self.eval_keys)
        self.register_msg = Register(
            agent_id=agent_id,
            param_set=param_set,
            key_set_id=self.key_set_id,
            eval_keys=self.eval_keys,
            edges=tuple(EdgeSpec(edge=lab, estimating=est) for lab, est in self.estimating.items()),
        )
        self.register_payload = encode(self.register_msg)
        self.next_seq = 0
        self.edge_id: str | None = None

    def __repr__(self) -> str:
        return f"SuiteAgent({self.agent_id}, {self.param_set!r}, key set {self.key_set_id[:12]}…)"

    def measurement(self) -> AgentMeasurement:
        """What the imitated agent senses at its current step (relative positions)."""
        t = self.enc.steps
        wobble = WOBBLE_M * math.sin(0.7 * self.agent_id + 1.3 * t)
        p = self._positions.copy()
        p[1, 0] += wobble
        p[2, 1] -= 0.5 * wobble
        me = p[LAW_AGENT]
        return AgentMeasurement.from_mapping(
            LAW_AGENT, {j: p[j] - me for j in range(len(p)) if j != LAW_AGENT}
        )

    def prepare(self, seq: int | None = None, mode: StateMode | None = None) -> PreparedStep:
        """Encrypt the current measurement as a step with ``seq`` (default: the next one)."""
        if mode is not None:
            self.enc.mode = mode
        if seq is None:
            seq = self.next_seq
        self.next_seq = max(self.next_seq, seq + 1)
        inputs, private = self.enc.prepare(self.measurement())
        request = StepRequest(
            agent_id=self.agent_id,
            key_set_id=self.key_set_id,
            seq=seq,
            mode=self.enc.mode,
            edges=tuple(
                w.model_copy(update={"edge": self._to_wire[w.edge]}) for w in inputs_to_wire(inputs)
            ),
        )
        return PreparedStep(seq, self.enc.mode, request, encode(request), private)

    def verify(self, step: PreparedStep, result: StepResult) -> None:
        """Decrypt ``result`` and compare every integer with the exact product (else raise)."""
        if result.agent_id != self.agent_id:
            raise ResultMismatch(f"result names agent {result.agent_id}, not {self.agent_id}")
        if result.seq != step.seq:
            raise ResultMismatch(f"result carries seq {result.seq}, the step had {step.seq}")
        if self.edge_id is not None and result.edge_id != self.edge_id:
            raise ResultMismatch(
                f"result from edge {result.edge_id!r}, registered with {self.edge_id!r}"
            )
        labels = sorted(o.edge for o in result.edges)
        if labels != sorted(self.estimating):
            raise ResultMismatch(f"result edges {labels}, the step had {sorted(self.estimating)}")
        outputs = []
        for o in result.edges:
            est = self.estimating[o.edge]
            if (o.compensation is not None) != est or (o.xi_next is not None) != est:
                raise ResultMismatch(
                    f"edge {o.edge}: compensation/xi_next must be "
                    f"{'blocks' if est else 'nil'} (estimating={est})"
                )
            try:
                outputs.append(
                    df.EdgeOutput(
                        edge=self._from_wire[o.edge],
                        gradient=self._enc(o.gradient, (2,)),
                        compensation=None
                        if o.compensation is None
                        else self._enc(o.compensation, (2,)),
                        xi_next=None if o.xi_next is None else self._enc(o.xi_next, ()),
                    )
                )
            except ProtocolError as exc:
                raise ResultMismatch(f"edge {o.edge}: {exc.code.value}: {exc.message}") from None
        before = self.enc.decrypt_errors
        try:
            self.enc.finish(outputs, step.private)
        except ResultRejected as exc:
            wrong = self.enc.decrypt_errors - before
            what = (
                f"{wrong} decrypted block(s) differ from the exact integer products "
                f"(of {step.integers} integers)"
                if wrong
                else "results outside what the law can produce"
            )
            raise ResultMismatch(f"{what}: {exc}") from None

    def verify_gradients(
        self, step: PreparedStep, result: StepResult, estimating: dict[str, bool]
    ) -> None:
        """Check a result for a subset of the step's edges (a re-registration with other edges).

        The result must name exactly the edges of ``estimating`` (wire label → estimating as
        registered), carry compensation/xi_next exactly on the estimating ones, and every
        gradient must decrypt to the exact product. The agent's state does not advance.
        """
        if result.agent_id != self.agent_id or result.seq != step.seq:
            raise ResultMismatch(
                f"result for agent {result.agent_id} seq {result.seq}, the step was agent "
                f"{self.agent_id} seq {step.seq}"
            )
        labels = sorted(o.edge for o in result.edges)
        if labels != sorted(estimating):
            raise ResultMismatch(f"result edges {labels}, the step had {sorted(estimating)}")
        expect = {self._to_wire[pe.label]: pe.expect_grad for pe in step.private.edges}
        for o in result.edges:
            est = estimating[o.edge]
            if (o.compensation is not None) != est or (o.xi_next is not None) != est:
                raise ResultMismatch(
                    f"edge {o.edge}: compensation/xi_next must be "
                    f"{'blocks' if est else 'nil'} (registered estimating={est})"
                )
            try:
                ct = self._enc(o.gradient, (2,))
            except ProtocolError as exc:
                raise ResultMismatch(f"edge {o.edge}: {exc.code.value}: {exc.message}") from None
            # The suite's own key: the test agent decrypts what it encrypted.
            got = [int(v) for v in self.enc.ctx.dec(self.enc._sk, ct)]
            if got != [int(v) for v in expect[o.edge]]:
                raise ResultMismatch(
                    f"edge {o.edge}: gradient decrypts to {got}, the exact product is "
                    f"{[int(v) for v in expect[o.edge]]}"
                )

    def _enc(self, block: Any, shape: tuple[int, ...]) -> Any:
        return ciphertext_from_block(block, self.param_set, "enc", shape)


def _relabelling(agent_id: int, labels: list[str]) -> tuple[dict[str, str], dict[str, str]]:
    """Law label → wire label and back: the law's agent becomes ``agent_id``, its neighbours
    the next ids up (or down, near the top of the id range)."""
    me_law = LAW_AGENT + 1
    me = agent_id + 1
    others = sorted({n for lab in labels for n in parse_edge_label(lab)} - {me_law})
    step = 1 if me + len(others) <= MAX_AGENT_ID + 1 else -1
    number = {me_law: me} | {n: me + step * (i + 1) for i, n in enumerate(others)}
    to_wire = {}
    for lab in labels:
        tail, head = parse_edge_label(lab)
        to_wire[lab] = f"{number[tail]}-{number[head]}"
    return to_wire, {w: law for law, w in to_wire.items()}


# -- raw message surgery ---------------------------------------------------------------------


def as_map(payload: bytes) -> dict[str, Any]:
    """A canonical message as a plain msgpack map (bytes stay bytes, key order kept)."""
    obj = msgpack.unpackb(payload, raw=False)
    if not isinstance(obj, dict):
        raise TypeError("not a message map")
    return obj


def pack(obj: object) -> bytes:
    """A plain map back to msgpack (bin for bytes, str for text)."""
    return msgpack.packb(obj, use_bin_type=True)


def oversize_payload(template: bytes, limit: int) -> bytes:
    """``template`` (a step) with its first z block padded so the message is ``limit + 1`` bytes.

    The result is one well-formed msgpack map; a receiver must refuse it by size alone.
    """
    marker = b"\xa5" * 70_000  # > 65535 bytes: packed as bin 32, whose header has a fixed size
    obj = as_map(template)
    obj["edges"][0]["z"]["data"] = marker
    small = pack(obj)
    header = b"\xc6" + len(marker).to_bytes(4, "big")
    at = small.index(header + marker)
    pad = limit + 1 - (len(small) - len(marker))
    if pad <= len(marker):
        raise ValueError(f"limit {limit} too small for an oversize step")
    out = bytearray(limit + 1)
    head = small[:at]
    tail = small[at + len(header) + len(marker) :]
    out[: len(head)] = head
    out[len(head) : len(head) + 5] = b"\xc6" + pad.to_bytes(4, "big")
    # the pad itself stays zero bytes (bytearray is zero-filled)
    out[len(out) - len(tail) :] = tail
    return bytes(out)

"""Hostile input: ≥ 10 000 malformed or adversarial messages at a running edge while three real
agents hold their formation (router, edge, pymunk world in lockstep, 3 agents: real processes).

Every message goes to its own agent key (a fresh unregistered id, a registered fuzz agent, or
a real agent for replays), so each reply is matched to its request by key. Each message's
expected reply is fixed in advance: by its category (the code docs/protocol.md §7 documents
for it) and, for randomised bytes, by the strict decoder the edge runs (whose verdict must be
one of the category's documented codes). Samples on keys the edge cannot parse are dropped, as
documented, and logged. Afterwards: the edge still runs and still serves, its resident memory
grew by less than :data:`RSS_GROWTH_BOUND_KIB`, and the formation's metrics equal the run
without fuzzing (μ̂ within 1e-3, no decrypt error, no missed deadline).
"""

from __future__ import annotations

import copy
import random
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import msgpack
import zenoh
from live_fleet import Fleet, assert_converged, baseline, fleet_dir

from agent_client.encrypted import EncryptedAgent
from edge_server.limits import EDGE_RX_MAX_MESSAGE_BYTES
from edge_server.replicas import peek_seq
from protocol import keys as K
from protocol.codec import decode, encode
from protocol.control.scenario import paper_scenario
from protocol.convert import eval_keys_to_wire, inputs_to_wire
from protocol.crypto.params import get_preset
from protocol.crypto.rng import CryptoRng
from protocol.messages import (
    EdgeSpec,
    EdgeStatus,
    ErrorMessage,
    Register,
    RegisterAck,
    StepRequest,
    StepResult,
    key_set_id,
)
from protocol.wire import ProtocolError
from sim.runner import make_world

FLEET: Final[str] = "default"
MIN_MESSAGES: Final[int] = 10_000
SEED: Final[int] = 20261214
# Messages in flight at once (each on its own key): keeps the edge busy, never overloaded.
WINDOW: Final[int] = 64
REPLY_TIMEOUT_S: Final[float] = 30.0
# A message the edge must drop without a reply: no reply within this long.
DROP_WAIT_S: Final[float] = 5.0
FUZZ_TIMEOUT_S: Final[float] = 240.0
# Registered fuzz agents (ids) whose sequence numbers the fuzz replays and reorders.
REGISTERED: Final[tuple[int, ...]] = tuple(range(2000, 2016))
# Unregistered ids: every other message names a fresh one (the edge must not keep state per id).
FRESH_IDS: Final[range] = range(3000, 65000)
# The edge may grow by this much over the fuzz (KiB): each of its (at most 2) malloc arenas may
# keep zenoh's reassembly buffer of the largest message it held (<= 65 MiB, edge_server/limits),
# plus ~0.3 KiB of zenoh key state per agent id seen (a few MiB here).
RSS_GROWTH_BOUND_KIB: Final[int] = (2 * 65 + 32) * 1024
# Over the second half (the same kinds of messages, no 64 MiB ones) it must stay almost flat:
# nothing accumulates per message.
RSS_SECOND_HALF_BOUND_KIB: Final[int] = 16 * 1024
MiB: Final[int] = 1024 * 1024
UNKNOWN: Final[frozenset[str]] = frozenset({"UNKNOWN_AGENT", "UNKNOWN_KEY_SET"})
DECODE_CODES: Final[frozenset[str]] = frozenset(
    {
        "MALFORMED",
        "BAD_TYPE",
        "MISSING_FIELD",
        "OVERSIZE",
        "WRONG_PARAM_SET",
        "BAD_SHAPE",
        "OUT_OF_RANGE",
        "UNSUPPORTED_VERSION",
    }
)


@dataclass
class Msg:
    """One fuzz message: where it goes, what it is, which replies are the documented ones."""

    category: str
    channel: str  # "step" or "register"
    agent: int  # the key's agent id (its reply comes on that agent's keys)
    payload: bytes | Callable[[], bytes | None]
    expect: frozenset[str]  # error codes, "result", "register_ack" or "dropped" (no reply)
    seq: int | None = None  # the seq a reply must carry, when known
    timeout_s: float = REPLY_TIMEOUT_S


@dataclass
class Outcome:
    """What came back for one message."""

    msg: Msg
    reply: str | None = None
    seq: int | None = None
    detail: str = ""


# -- templates: a real encrypted step and registration (paper@N1: small, same q as paper) ---------


@dataclass
class Templates:
    """Decoded-to-plain-dict messages of the paper's agent 1, to mutate and re-pack."""

    step: dict[str, Any]
    register: dict[str, Any]
    step_n4_edges: list[Any]
    ksid: str
    q: int
    width: int


def _templates() -> Templates:
    scenario = paper_scenario()
    law = scenario.agent_law(0)
    m = make_world(scenario).measure()[0]
    out = []
    for ps in ("paper@N1", "paper@N4"):
        agent = EncryptedAgent(law, get_preset(ps), rng=CryptoRng.from_seed(SEED))
        inputs, _ = agent.prepare(m)
        keys = eval_keys_to_wire(agent.eval_keys)
        ksid = key_set_id(keys)
        step = StepRequest(agent_id=0, key_set_id=ksid, seq=1, edges=inputs_to_wire(inputs))
        reg = Register(
            agent_id=0,
            param_set=ps,
            key_set_id=ksid,
            eval_keys=keys,
            edges=tuple(EdgeSpec(edge=e.label, estimating=e.estimating) for e in law.edges),
        )
        out.append((msgpack.unpackb(encode(step)), msgpack.unpackb(encode(reg)), ksid, agent))
    (step, reg, ksid, agent), (step4, _, _, _) = out
    return Templates(step, reg, step4["edges"], ksid, agent.params.q, agent.ctx.ring.width)


def _label(label: str, agent: int) -> str:
    """The paper's agent-1 label renumbered around ``agent`` (1-2 → a+1-a+2, 3-1 → a+3-a+1)."""
    me = agent + 1
    return {"1-2": f"{me}-{me + 1}", "3-1": f"{me + 2}-{me}"}[label]


def _for_agent(obj: dict[str, Any], agent: int, **fields: Any) -> dict[str, Any]:
    """A deep copy of a template message as agent ``agent``'s, with some fields replaced."""
    o = copy.deepcopy(obj)
    o["agent_id"] = agent
    for e in o["edges"]:
        e["edge"] = _label(e["edge"], agent)
    o.update(fields)
    return o


def pack(obj: object) -> bytes:
    """msgpack bytes of a plain object (bin for bytes, as the protocol wants)."""
    return msgpack.packb(obj, use_bin_type=True)


def oracle(channel: str, agent: int, payload: bytes) -> frozenset[str] | None:
    """What the edge must answer a message on an unregistered id; None for a valid register."""
    cls = Register if channel == "register" else StepRequest
    try:
        msg = decode(payload, cls, check_entries=channel == "register")
    except ProtocolError as exc:
        return frozenset({exc.code.value})
    if msg.agent_id != agent:
        return frozenset({"MALFORMED"})
    return None if channel == "register" else UNKNOWN


# -- the generator ------------------------------------------------------------------------------


class Generator:
    """Builds the fuzz messages, category by category, from one seeded PRNG."""

    def __init__(
        self,
        t: Templates,
        real_steps: dict[int, deque[bytes]],
        real_registers: dict[int, bytes],
        real_ksids: dict[int, str],
    ) -> None:
        self.t = t
        self.rng = random.Random(SEED)
        self.ids = list(FRESH_IDS)
        self.rng.shuffle(self.ids)
        self.next_id = 0
        self.real_steps = real_steps
        self.real_registers = real_registers
        self.real_ksids = real_ksids
        self.newest: dict[int, int | None] = dict.fromkeys(REGISTERED)
        self.msgs: list[Msg] = []
        self.drops: list[tuple[str, bytes]] = []

    def fresh(self) -> int:
        """An unregistered agent id not used before."""
        self.next_id += 1
        return self.ids[(self.next_id - 1) % len(self.ids)]

    def add_fresh(
        self, category: str, channel: str, payload: bytes, documented: frozenset[str]
    ) -> None:
        """A message on a fresh id; its expected reply from the decoder, checked against docs."""
        agent = self.fresh()
        expect = oracle(channel, agent, payload)
        if expect is None:
            return  # a valid registration would register the id: not a fuzz message
        assert expect <= documented, (category, expect, documented)
        self.msgs.append(Msg(category, channel, agent, payload, expect))

    def valid_step(self, agent: int, seq: int, **fields: Any) -> dict[str, Any]:
        """The template step as ``agent``'s with ``seq`` (and other fields replaced)."""
        return _for_agent(self.t.step, agent, seq=seq, **fields)

    # -- categories on fresh ids --------------------------------------------------------------
    def random_bytes(self, n: int) -> None:
        for _ in range(n):
            data = self.rng.randbytes(self.rng.randrange(0, 600))
            self.add_fresh(
                "random bytes", self.rng.choice(["step", "register"]), data, DECODE_CODES
            )

    def truncated(self, n: int) -> None:
        for _ in range(n):
            channel = self.rng.choice(["step", "register"])
            tpl = self.t.step if channel == "step" else self.t.register
            data = pack(_for_agent(tpl, 0))
            cut = data[: self.rng.randrange(1, len(data))]
            self.add_fresh("truncated msgpack", channel, cut, frozenset({"MALFORMED"}))

    def deep(self, n: int) -> None:
        for i in range(n):
            depth = self.rng.choice([9, 10, 20, 100, 1000, 100_000])
            # arrays in arrays, or maps in maps
            data = (b"\x91" if i % 2 else b"\x81\xa1k") * depth + b"\xc0"
            self.add_fresh("deep nesting", "step", data, frozenset({"MALFORMED"}))

    def huge_sizes(self, n: int) -> None:
        headers = [b"\xc6", b"\xdb", b"\xdd", b"\xdf", b"\xc5", b"\xda", b"\xdc", b"\xde"]
        for _ in range(n):
            h = self.rng.choice(headers)
            size = b"\xff\xff\xff\xff" if h in (b"\xc6", b"\xdb", b"\xdd", b"\xdf") else b"\xff\xff"
            tail = self.rng.randbytes(self.rng.randrange(0, 64))
            if self.rng.random() < 0.5:  # inside an otherwise plausible step
                data = b"\x83" + pack("v") + pack(1) + pack("type") + pack("step") + pack("edges")
                data += h + size + tail
            else:
                data = h + size + tail
            self.add_fresh("huge declared size", "step", data, frozenset({"MALFORMED"}))

    def wrong_types(self, n: int) -> None:
        bad_values: list[Any] = ["7", 1.5, True, None, b"\x07", [7], {"a": 1}, -1, 2**64 - 1]
        for _ in range(n):
            obj = self.valid_step(self.fresh(), seq=self.rng.randrange(2**40))
            agent = obj["agent_id"]
            where = self.rng.choice(
                [
                    "seq",
                    "agent_id",
                    "key_set_id",
                    "v",
                    "mode",
                    "type",
                    "edges",
                    "block",
                    "width",
                    "shape",
                    "data",
                    "label",
                ]
            )
            value = self.rng.choice(bad_values)
            if where in ("seq", "agent_id", "key_set_id", "v", "mode", "type", "edges"):
                obj[where] = value
            elif where == "label":
                obj["edges"][0]["edge"] = value
            else:
                block = obj["edges"][0]["z" if self.rng.random() < 0.5 else "e"]
                if where == "block":
                    obj["edges"][0]["z_inv"] = value
                else:
                    block[where] = value
            self.msgs.append(
                self._checked("wrong types", "step", agent, pack(obj), DECODE_CODES | UNKNOWN)
            )

    def _checked(
        self, category: str, channel: str, agent: int, payload: bytes, documented: frozenset[str]
    ) -> Msg:
        expect = oracle(channel, agent, payload)
        assert expect is not None and expect <= documented, (category, expect)
        return Msg(category, channel, agent, payload, expect)

    def missing_or_unknown_fields(self, n: int) -> None:
        for i in range(n):
            obj = self.valid_step(self.fresh(), seq=5)
            agent = obj["agent_id"]
            if i % 2:
                del obj[self.rng.choice(["agent_id", "key_set_id", "seq", "mode", "edges"])]
                documented = frozenset({"MISSING_FIELD"})
            else:
                obj["extra"] = 1
                documented = frozenset({"MALFORMED"})
            self.msgs.append(
                self._checked("missing/unknown field", "step", agent, pack(obj), documented)
            )

    def versions(self, n: int) -> None:
        for i in range(n):
            obj = self.valid_step(self.fresh(), seq=5, v=[0, 2, 255, 2**40][i % 4])
            self.msgs.append(
                self._checked(
                    "unsupported version",
                    "step",
                    obj["agent_id"],
                    pack(obj),
                    frozenset({"UNSUPPORTED_VERSION"}),
                )
            )

    def register_out_of_range(self, n: int) -> None:
        for _ in range(n):
            agent = self.fresh()
            obj = _for_agent(self.t.register, agent)
            key = self.rng.choice(["c1", "c2", "one", "gain"])
            block = obj["eval_keys"][key]
            data = bytearray(block["data"])
            i = self.rng.randrange(len(data) // self.t.width)
            bad = self.rng.randrange(self.t.q, 2 ** (8 * self.t.width))
            data[i * self.t.width : (i + 1) * self.t.width] = bad.to_bytes(self.t.width, "little")
            block["data"] = bytes(data)
            self.msgs.append(
                self._checked(
                    "entry >= q (register)",
                    "register",
                    agent,
                    pack(obj),
                    frozenset({"OUT_OF_RANGE"}),
                )
            )

    def bad_registers(self, n: int) -> None:
        for i in range(n):
            agent = self.fresh()
            kind = i % 4
            if kind == 0:
                obj = _for_agent(self.t.register, agent, key_set_id="ab" * 32)
            elif kind == 1:
                obj = _for_agent(self.t.register, agent, param_set="paper@N4")
            elif kind == 2:
                obj = _for_agent(self.t.register, agent)
                obj["agent_id"] = agent + 1  # on another agent's key
            else:
                obj = _for_agent(self.t.register, agent)
                obj["edges"][1]["estimating"] = True  # the head cannot estimate
            self.msgs.append(
                self._checked(
                    "bad register",
                    "register",
                    agent,
                    pack(obj),
                    frozenset({"MALFORMED", "WRONG_PARAM_SET"}),
                )
            )

    def unknown_agents(self, n: int) -> None:
        for _ in range(n):
            obj = self.valid_step(self.fresh(), seq=self.rng.randrange(2**40))
            self.msgs.append(
                self._checked(
                    "step of an unknown agent", "step", obj["agent_id"], pack(obj), UNKNOWN
                )
            )

    def impersonation(self, n: int) -> None:
        for _ in range(n):
            agent = self.fresh()
            obj = self.valid_step(agent, seq=9)
            obj["agent_id"] = self.rng.choice([0, 1, 2, agent + 1])
            self.msgs.append(
                self._checked(
                    "agent id of another key", "step", agent, pack(obj), frozenset({"MALFORMED"})
                )
            )

    def wrong_message_type(self, n: int) -> None:
        others = [
            pack(_for_agent(self.t.register, 0)),
            encode(RegisterAck(agent_id=0, key_set_id="ab" * 32, edge_id="e")),
            encode(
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
            ),
        ]
        for i in range(n):
            if i % 4 == 3:  # a step on the register key
                data, channel = pack(self.valid_step(0, seq=3)), "register"
            else:
                data, channel = others[i % 3], "step"
            self.add_fresh("wrong message type for the key", channel, data, frozenset({"BAD_TYPE"}))

    def bad_blocks(self, n: int) -> None:
        for i in range(n):
            obj = self.valid_step(self.fresh(), seq=4)
            block = obj["edges"][0]["z_inv"]
            if i % 3 == 0:
                block["data"] = block["data"][: -self.t.width]  # one entry short
                documented = frozenset({"BAD_SHAPE"})
            elif i % 3 == 1:
                obj["edges"][0]["z_inv"] = copy.deepcopy(obj["edges"][0]["e"])  # enc for enc2
                documented = frozenset({"BAD_SHAPE"})
            else:
                block["param_set"] = "nosuchset"
                documented = frozenset({"WRONG_PARAM_SET"})
            self.msgs.append(
                self._checked("bad block", "step", obj["agent_id"], pack(obj), documented)
            )

    def oversize(self, n: int) -> None:
        for _ in range(n):
            obj = self.valid_step(self.fresh(), seq=1)
            obj["edges"][0]["z"]["data"] = b"\x00" * (64 * MiB + 1)
            self.add_fresh("oversize", "step", pack(obj), frozenset({"OVERSIZE"}))
        for _ in range(n):  # beyond the edge's transport limit: dropped before reassembly
            obj = self.valid_step(self.fresh(), seq=1)
            obj["edges"][0]["z"]["data"] = b"\x00" * (EDGE_RX_MAX_MESSAGE_BYTES + MiB)
            self.msgs.append(
                Msg(
                    "beyond the transport limit",
                    "step",
                    obj["agent_id"],
                    pack(obj),
                    # On one host zenoh may hand it over in shared memory, unfragmented: the
                    # transport limit does not apply, and the edge answers OVERSIZE.
                    frozenset({"dropped", "OVERSIZE"}),
                    timeout_s=DROP_WAIT_S,
                )
            )

    def invalid_keys(self, n: int) -> None:
        chunks = ["abc", "007", "70000", "-1", "1e3", "+5", "0x10", "99999999999"]
        for i in range(n):
            chunk = chunks[i % len(chunks)]
            self.drops.append((f"{K.PREFIX}/{FLEET}/agent/{chunk}/step", pack({"v": 1})))

    # -- categories on registered fuzz agents ---------------------------------------------------
    def registrations(self) -> None:
        for agent in REGISTERED:
            obj = _for_agent(self.t.register, agent)
            self.msgs.append(
                Msg("register", "register", agent, pack(obj), frozenset({"register_ack"}))
            )

    def _seq_verdict(self, agent: int, seq: int, accepted: str) -> frozenset[str]:
        newest = self.newest[agent]
        if newest is None or seq > newest:
            if accepted == "result":  # only a served result consumes a seq (protocol.md §7)
                self.newest[agent] = seq
            return frozenset({accepted})
        return frozenset({"DUPLICATE_SEQ" if seq == newest else "STALE_SEQ"})

    def sequences(self, n: int) -> None:
        """Valid, replayed and out-of-order seqs, entries >= q, foreign key sets, edge faults."""
        for i in range(n):
            agent = REGISTERED[i % len(REGISTERED)]
            newest = self.newest[agent] or 100
            r = self.rng.random()
            if r < 0.30:
                seq = newest + self.rng.randrange(1, 1000)  # fresh, with gaps
                obj, accepted, cat = self.valid_step(agent, seq), "result", "valid step"
            elif r < 0.45:
                seq, obj, accepted, cat = newest, self.valid_step(agent, newest), "result", "replay"
            elif r < 0.60:
                seq = max(0, newest - self.rng.randrange(1, 50))
                obj, accepted, cat = self.valid_step(agent, seq), "result", "out of order"
            elif r < 0.70:
                seq = newest + 1
                obj = self.valid_step(agent, seq)
                block = obj["edges"][0]["e"]
                bad = self.rng.randrange(self.t.q, 2 ** (8 * self.t.width))
                block["data"] = bad.to_bytes(self.t.width, "little") + block["data"][self.t.width :]
                accepted, cat = "OUT_OF_RANGE", "entry >= q (step)"
            elif r < 0.78:
                seq = newest + 1
                obj = self.valid_step(agent, seq)
                obj["edges"] = copy.deepcopy(self.t.step_n4_edges)
                for e in obj["edges"]:
                    e["edge"] = _label(e["edge"], agent)
                accepted, cat = "WRONG_PARAM_SET", "blocks of another parameter set"
            elif r < 0.90:
                seq = newest + 1
                ksid = self.rng.choice([*self.real_ksids.values(), "cd" * 32])
                obj = self.valid_step(agent, seq, key_set_id=ksid)
                self.msgs.append(
                    Msg(
                        "foreign key set",
                        "step",
                        agent,
                        pack(obj),
                        frozenset({"UNKNOWN_KEY_SET"}),
                        seq,
                    )
                )
                continue
            else:
                seq = newest + 1
                obj = self.valid_step(agent, seq)
                if self.rng.random() < 0.5:
                    obj["edges"] = obj["edges"][:1]  # not the registered edges
                else:
                    obj["edges"][1]["estimator"] = copy.deepcopy(obj["edges"][0]["estimator"])
                self.msgs.append(
                    Msg(
                        "edges unlike the registration",
                        "step",
                        agent,
                        pack(obj),
                        frozenset({"MALFORMED"}),
                        seq,
                    )
                )
                continue
            self.msgs.append(
                Msg(cat, "step", agent, pack(obj), self._seq_verdict(agent, seq, accepted), seq)
            )

    # -- replays of the real agents' traffic ----------------------------------------------------
    def real_replays(self, n: int) -> None:
        for i in range(n):
            agent = i % 3
            kind = i % 10
            if kind < 6:  # its own answered step, on its own key
                self.msgs.append(
                    Msg(
                        "replay of a real agent's step",
                        "step",
                        agent,
                        self._answered_step(agent),
                        frozenset({"DUPLICATE_SEQ", "STALE_SEQ"}),
                    )
                )
            elif kind < 9:  # its step on a fresh id's key
                self.msgs.append(
                    Msg(
                        "real step on another key",
                        "step",
                        self.fresh(),
                        self._answered_step(agent),
                        frozenset({"MALFORMED"}),
                    )
                )
            else:  # its registration again: idempotent
                self.msgs.append(
                    Msg(
                        "replay of a real registration",
                        "register",
                        agent,
                        self.real_registers[agent],
                        frozenset({"register_ack"}),
                    )
                )

    def _answered_step(self, agent: int) -> Callable[[], bytes | None]:
        def payload() -> bytes | None:
            steps = self.real_steps[agent]
            return steps[0] if len(steps) == 2 else None  # the older one was answered

        return payload

    def build(self) -> list[Msg]:
        """The whole plan: about 10 500 messages (registrations first)."""
        self.registrations()
        self.random_bytes(1700)
        self.truncated(900)
        self.deep(300)
        self.huge_sizes(500)
        self.wrong_types(1500)
        self.missing_or_unknown_fields(500)
        self.versions(200)
        self.register_out_of_range(300)
        self.bad_registers(300)
        self.unknown_agents(400)
        self.impersonation(300)
        self.wrong_message_type(200)
        self.bad_blocks(300)
        self.oversize(2)
        self.sequences(2400)
        self.real_replays(300)
        self.invalid_keys(100)
        return self.msgs


# -- sending and matching -----------------------------------------------------------------------


@dataclass
class Fuzzer:
    """Sends the plan with at most one message in flight per key and matches every reply."""

    session: Any
    plan: list[Msg]
    lock: threading.Condition = field(default_factory=threading.Condition)
    outcomes: list[Outcome] = field(default_factory=list)
    anomalies: list[str] = field(default_factory=list)
    in_flight: dict[int, tuple[Msg, float]] = field(default_factory=dict)
    queues: dict[int, deque[Msg]] = field(default_factory=dict)
    ready: deque[int] = field(default_factory=deque)  # agents with messages, none in flight
    sent: int = 0

    def _add(self, msgs: list[Msg]) -> None:
        """Queue messages (lock held)."""
        for m in msgs:
            q = self.queues.setdefault(m.agent, deque())
            if not q and m.agent not in self.in_flight:
                self.ready.append(m.agent)
            q.append(m)

    def _done(self, agent: int, outcome: Outcome) -> None:
        """Record an outcome and free the agent's key (lock held)."""
        del self.in_flight[agent]
        self.outcomes.append(outcome)
        if self.queues.get(agent):
            self.ready.append(agent)
        self.lock.notify_all()

    def _on_reply(self, sample: Any, kind: str) -> None:
        agent = K.parse_agent_key(str(sample.key_expr)).agent_id
        data = sample.payload.to_bytes()
        try:
            if kind == "error":
                err = decode(data, ErrorMessage)
                reply, seq, detail = err.code.value, err.seq, err.message
                if err.agent_id not in (None, agent):
                    self._anomaly(f"error for agent {err.agent_id} on agent {agent}'s key")
            elif kind == "result":
                res = decode(data, StepResult)
                reply, seq, detail = "result", res.seq, ""
                if res.agent_id != agent:
                    self._anomaly(f"result for agent {res.agent_id} on agent {agent}'s key")
            else:
                ack = decode(data, RegisterAck)
                reply, seq, detail = "register_ack", None, ack.key_set_id
        except ProtocolError as exc:  # the edge's own replies must decode strictly
            self._anomaly(f"undecodable {kind} on agent {agent}: {exc}")
            return
        with self.lock:
            if agent < 3 and kind == "result":
                return  # a real agent's own traffic
            pending = self.in_flight.get(agent)
            if pending is None:
                self.anomalies.append(f"unasked {reply} on agent {agent}")
                return
            self._done(agent, Outcome(pending[0], reply, seq, detail))

    def _anomaly(self, text: str) -> None:
        with self.lock:
            self.anomalies.append(text)

    def _next_batch(self, now: float) -> list[Msg]:
        """Time out silent keys, then fill the window (lock held)."""
        for agent, (m, t) in list(self.in_flight.items()):
            if now - t > m.timeout_s:
                reply = "dropped" if "dropped" in m.expect else None
                self._done(agent, Outcome(m, reply, None, "no reply"))
        batch: list[Msg] = []
        while self.ready and len(self.in_flight) < WINDOW:
            agent = self.ready.popleft()
            q = self.queues[agent]
            if not q or agent in self.in_flight:
                continue
            m = q.popleft()
            self.in_flight[agent] = (m, now)
            batch.append(m)
        return batch

    def run(self, keep_going: Callable[[], bool], extra: Callable[[], list[Msg]]) -> None:
        """Send everything (and ``extra()`` batches while ``keep_going()``); bounded in time."""
        subs = [
            self.session.declare_subscriber(
                f"{K.PREFIX}/{FLEET}/agent/*/{kind}", lambda s, k=kind: self._on_reply(s, k)
            )
            for kind in ("error", "result", "register_ack")
        ]
        deadline = time.monotonic() + FUZZ_TIMEOUT_S
        with self.lock:
            self._add(self.plan)
        try:
            while True:
                with self.lock:
                    now = time.monotonic()
                    if now > deadline:
                        raise AssertionError(f"fuzz not done in {FUZZ_TIMEOUT_S:g} s")
                    batch = self._next_batch(now)
                    if not batch and not self.in_flight and not self.ready:
                        if keep_going():
                            self._add(extra())
                            continue
                        return
                    if not batch:
                        self.lock.wait(0.05)
                        continue
                deferred = 0
                for m in batch:
                    payload = m.payload() if callable(m.payload) else m.payload
                    if payload is None:  # nothing captured yet: later
                        deferred += 1
                        with self.lock:
                            del self.in_flight[m.agent]
                            self.queues[m.agent].appendleft(m)
                            self.ready.append(m.agent)
                        continue
                    if callable(m.payload) and m.channel == "step" and m.agent < 3:
                        m.seq = peek_seq(payload)  # a replay on its own key: same seq back
                    key = K.agent_key(
                        FLEET, m.agent, "register" if m.channel == "register" else "step"
                    )
                    self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
                    self.sent += 1
                if deferred == len(batch):
                    with self.lock:
                        self.lock.wait(0.05)  # only replays left and nothing captured yet
        finally:
            for sub in subs:
                sub.undeclare()


def _capture(f: Fleet) -> tuple[dict[int, deque[bytes]], dict[int, bytes], list[Any]]:
    """Keep the real agents' two newest steps and their registration (for replays)."""
    steps: dict[int, deque[bytes]] = {i: deque(maxlen=2) for i in range(3)}
    registers: dict[int, bytes] = {}
    session = f.obs.session

    def on_step(sample: Any) -> None:
        steps[K.parse_agent_key(str(sample.key_expr)).agent_id].append(sample.payload.to_bytes())

    def on_register(sample: Any) -> None:
        registers[K.parse_agent_key(str(sample.key_expr)).agent_id] = sample.payload.to_bytes()

    subs = [session.declare_subscriber(K.step_key(FLEET, i), on_step) for i in range(3)]
    subs += [session.declare_subscriber(K.register_key(FLEET, i), on_register) for i in range(3)]
    return steps, registers, subs


def test_fuzz_edge_while_three_agents_hold_their_formation(tmp_path: Path) -> None:
    base = baseline()
    t = _templates()
    with fleet_dir(tmp_path) as f:
        f.start_router()
        f.open_observer(record_steps=False)
        steps, registers, subs = _capture(f)
        edge = f.start_edge()
        f.start_agents(3)
        with f.obs.lock:
            real_ksids = {a: k for _, a, k, _ in f.obs.acks}
        gen = Generator(t, steps, registers, real_ksids)
        plan = gen.build()
        f.start_sim(duration=30.0)
        f.wait_sim_t(20)  # the edge's working set (evaluation, 150 kB steps) is built up
        rss_before = edge.rss_kib()
        peak = [rss_before]
        sampling = threading.Event()

        def sample_rss() -> None:
            while not sampling.wait(0.2):
                peak.append(edge.rss_kib())

        sampler = threading.Thread(target=sample_rss, daemon=True)
        sampler.start()
        for key, payload in gen.drops:  # dropped by the edge (bad key), logged
            f.obs.session.put(key, payload)
        fuzz = Fuzzer(f.obs.session, plan)
        extra_rounds = [0]

        rss_mid: list[int] = []

        def more() -> list[Msg]:
            if not extra_rounds[0]:
                rss_mid.append(edge.rss_kib())  # the planned messages are done
            extra_rounds[0] += 1
            gen.msgs = []
            gen.random_bytes(300)
            gen.wrong_types(300)
            gen.sequences(200)
            return gen.msgs

        t0 = time.monotonic()
        fuzz.run(keep_going=lambda: not f.obs.sim_done, extra=more)
        fuzz_s = time.monotonic() - t0
        sampling.set()
        sampler.join(5)
        sim_t_at_end = f.obs.sim_t
        out = f.finish()
        assert edge.alive(), edge.tail()
        rss_after = edge.rss_kib()
        for s in subs:
            s.undeclare()
        # The edge still serves after all of it: one more registered fuzz agent's fresh step.
        check = Fuzzer(
            f.obs.session,
            [
                Msg(
                    "final check",
                    "step",
                    REGISTERED[0],
                    pack(gen.valid_step(REGISTERED[0], seq=2**62)),
                    frozenset({"result"}),
                )
            ],
        )
        check.run(keep_going=lambda: False, extra=list)
        assert [o.reply for o in check.outcomes] == ["result"]
        assert f.obs.alive("edge-1")
        assert f.stop("edge-1") == 0
        log_text = edge.log.read_text(errors="replace")

    by_category: Counter[str] = Counter(o.msg.category for o in fuzz.outcomes)
    wrong = [
        (o.msg.category, sorted(o.msg.expect), o.reply, o.detail[:120])
        for o in fuzz.outcomes
        if o.reply not in o.msg.expect
    ]
    bad_seq = [
        (o.msg.category, o.msg.seq, o.seq)
        for o in fuzz.outcomes
        if o.msg.seq is not None and o.reply != "register_ack" and o.seq != o.msg.seq
    ]
    codes: Counter[str] = Counter(o.reply or "none" for o in fuzz.outcomes)
    ignored = log_text.count("ignoring sample on")
    print(
        f"[reliability] fuzz: {fuzz.sent + len(gen.drops)} messages in {fuzz_s:.1f} s"
        f" ({extra_rounds[0]} extra rounds; sim at step {sim_t_at_end} when the fuzz ended),"
        f" replies {dict(codes)}, dropped on bad keys {ignored}, categories {dict(by_category)},"
        f" edge VmRSS {rss_before} -> {rss_mid} -> {rss_after} KiB (peak {max(peak)};"
        f" {base['edge_rss_kib']} after the unfuzzed run),"
        f" mu_hat {out['mu_hat_final']} vs {base['mu_hat_final']}"
    )
    assert fuzz.sent + len(gen.drops) >= MIN_MESSAGES
    assert len(fuzz.outcomes) == fuzz.sent
    assert wrong == [], wrong[:20]
    assert bad_seq == [], bad_seq[:20]
    assert fuzz.anomalies == [], fuzz.anomalies[:20]
    assert ignored >= len(gen.drops)
    assert rss_after - rss_before < RSS_GROWTH_BOUND_KIB, (rss_before, rss_after)
    if rss_mid and extra_rounds[0] >= 5:  # a second half long enough to tell
        assert rss_after - rss_mid[0] < RSS_SECOND_HALF_BOUND_KIB, (rss_mid, rss_after)
    # The formation did not notice.
    assert out["steps"] == 300 and out["missed_deadlines"] == 0 and out["decrypt_errors"] == 0
    for label, mu in base["mu_hat_final"].items():
        assert abs(out["mu_hat_final"][label] - mu) < 1e-3
    assert_converged(out)

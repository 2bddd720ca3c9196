"""The scale bench's simulated agent: its own session and key, one step re-sent with fresh seqs.

Each agent encrypts one step once (from the paper's initial measurement), registers through
:class:`~agent_client.edge_client.EdgeClient`, then re-sends those ciphertexts with a new seq
per tick through its own non-blocking subscribers and publisher, timing every round trip.
Only the bench's ``run`` imports this module (it loads zenoh and the agent's cryptography).
"""

from __future__ import annotations

import contextlib
import threading
import time
from dataclasses import dataclass, field
from typing import Final

import zenoh

from agent_client.edge_client import EdgeClient
from agent_client.encrypted import EncryptedAgent, ResultRejected, StepPrivate
from agent_client.shm import ShmPutter
from protocol import keys as K
from protocol.codec import decode, encode
from protocol.control.law import AgentEdge, AgentLaw, AgentMeasurement
from protocol.control.scenario import paper_scenario
from protocol.convert import eval_keys_to_wire, inputs_to_wire, outputs_from_wire
from protocol.crypto.params import get_preset
from protocol.crypto.rng import CryptoRng
from protocol.messages import EdgeInput, EdgeSpec, Register, StepRequest, StepResult, key_set_id
from sim.runner import make_world

#: how long an agent's registration may take (the edge packs its evaluation keys)
READY_S: Final[float] = 60.0


def triangle_law(agent_id: int) -> AgentLaw:
    """Agent ``agent_id``'s law in copy ``agent_id // 3`` of the paper's triangle."""
    base = paper_scenario().agent_law(agent_id % 3)
    off = 3 * (agent_id // 3)
    edges = tuple(
        AgentEdge(e.edge, e.tail + off, e.head + off, agent_id, e.desired_distance)
        for e in base.edges
    )
    return AgentLaw(agent_id, edges, base.gains)


def triangle_measurement(agent_id: int) -> AgentMeasurement:
    """The paper's initial measurement of agent ``agent_id % 3``, neighbour ids shifted."""
    m = make_world(paper_scenario()).measure()[agent_id % 3]
    off = 3 * (agent_id // 3)
    return AgentMeasurement.from_mapping(agent_id, {j + off: r for j, r in m.relative.items()})


@dataclass
class SimAgent:
    """One simulated agent: session, key, one prepared step, send/receive bookkeeping."""

    agent_id: int
    session: zenoh.Session
    fleet: str
    preset: str
    agent: EncryptedAgent | None = None
    wire_inputs: tuple[EdgeInput, ...] = ()
    private: StepPrivate | None = None
    key_set_id: str = ""
    seq: int = 0
    sent: dict[int, float] = field(default_factory=dict)
    timed: set[int] = field(default_factory=set)  # seqs sent inside the timed window
    late: set[int] = field(default_factory=set)  # seqs already counted as missed
    outstanding: int | None = None
    latencies_ms: list[float] = field(default_factory=list)
    eval_ms: list[float] = field(default_factory=list)
    missed: int = 0
    ticks: int = 0
    requests: int = 0
    results: int = 0
    answered: int = 0  # every result, timed or not
    errors: int = 0
    decrypt_checked: bool = False
    decrypt_errors: int = 0
    timing: bool = False
    deadline_s: float = 0.1
    lock: threading.Lock = field(default_factory=threading.Lock)
    _template: tuple[bytearray, int] | None = None
    _shm: ShmPutter | None = None
    _pub: zenoh.Publisher | None = None
    _subs: list[zenoh.Subscriber[None]] = field(default_factory=list)

    @property
    def shm(self) -> ShmPutter | None:
        """The shared-memory putter, once the first request made it (for the put counts)."""
        return self._shm

    def setup(self, seed: int) -> None:
        """Key, evaluation keys, one encrypted step, registration with the edge."""
        law = triangle_law(self.agent_id)
        params = get_preset(self.preset)
        agent = EncryptedAgent(
            law, params, rng=CryptoRng.from_seed(f"bench/{seed}/{self.agent_id}")
        )
        self.agent = agent
        inputs, self.private = agent.prepare(triangle_measurement(self.agent_id))
        self.wire_inputs = inputs_to_wire(inputs)
        keys = eval_keys_to_wire(agent.eval_keys)
        self.key_set_id = key_set_id(keys)
        reg = encode(
            Register(
                agent_id=self.agent_id,
                param_set=params.name,
                key_set_id=self.key_set_id,
                eval_keys=keys,
                edges=tuple(EdgeSpec(edge=e.label, estimating=e.estimating) for e in law.edges),
            )
        )
        client = EdgeClient(self.session, self.fleet, self.agent_id)
        try:
            client.register(reg, self.key_set_id, timeout_s=READY_S)
        finally:
            client.close()
        self._declare()
        self.seq = time.time_ns() // 1000

    def _declare(self) -> None:
        """The timed path's own subscribers and publisher (EdgeClient waits per request)."""
        self._subs = [
            self.session.declare_subscriber(
                K.result_key(self.fleet, self.agent_id), self._on_result
            ),
            self.session.declare_subscriber(K.error_key(self.fleet, self.agent_id), self._on_error),
        ]
        self._pub = self.session.declare_publisher(
            K.step_key(self.fleet, self.agent_id),
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
            express=True,
        )

    def payload(self) -> tuple[int, bytearray]:
        """The prepared step with the next seq, encoded (the template itself, patched).

        ``put`` copies its payload before it returns, and only this agent's tick patches the
        template, so handing out the buffer saves a copy of up to 26 MB per request.
        """
        self.seq += 1
        if self._template is None:
            self._template = self._make_template()
        buf, offset = self._template
        buf[offset : offset + 8] = self.seq.to_bytes(8, "big")
        return self.seq, buf

    def _put(self, data: bytearray) -> None:
        """Put a request the way ``heform agent`` does: large ones through shared memory.

        The pool is made at the first put, inside the untimed warm-up.
        """
        if self._shm is None:
            self._shm = ShmPutter(len(data))
        self._shm.put(self._pub, data)

    def _request(self, seq: int) -> StepRequest:
        """The prepared step as a request with ``seq``."""
        return StepRequest(
            agent_id=self.agent_id, key_set_id=self.key_set_id, seq=seq, edges=self.wire_inputs
        )

    def _make_template(self) -> tuple[bytearray, int]:
        """The canonical encoding once, and where its seq sits.

        The load generator should load the edge, not itself: a seq >= 2^32 is always a msgpack
        uint64 (0xcf + 8 bytes) at a fixed offset, so each request is a copy with 8 bytes
        patched instead of a fresh encode of ~175 KB. Checked by decoding it once.
        """
        data = encode(self._request(self.seq))
        marker = b"\xa3seq\xcf" + self.seq.to_bytes(8, "big")
        offset = data.index(marker) + len(marker) - 8
        buf = bytearray(data)
        probe = self.seq + 12345
        buf[offset : offset + 8] = probe.to_bytes(8, "big")
        if decode(bytes(buf), StepRequest, check_entries=False) != self._request(probe):
            raise RuntimeError("seq patching does not reproduce the canonical encoding")
        return buf, offset

    def tick(self) -> None:
        """One period: send the next request unless the previous is still unanswered."""
        with self.lock:
            pending = self.outstanding
            busy = pending is not None
            if self.timing:
                self.ticks += 1
                if pending is not None:
                    # This period gets no fresh command; the late result is not counted again.
                    self.missed += 1
                    self.late.add(pending)
        if busy:
            return
        seq, data = self.payload()
        with self.lock:
            self.outstanding = seq
            self.sent[seq] = time.perf_counter()
            if self.timing:
                self.requests += 1
                self.timed.add(seq)
        self._put(data)

    def _on_result(self, sample: zenoh.Sample) -> None:
        """Time a result (zenoh's callback thread); decrypt and check the agent's first one."""
        now = time.perf_counter()
        try:
            res = decode(sample.payload.to_bytes(), StepResult)
        except Exception:
            with self.lock:
                self.errors += 1
            return
        with self.lock:
            if not self._record(res, now):
                return
            check = not self.decrypt_checked
            self.decrypt_checked = True
        if check:
            self._check_decryption(res)

    def _record(self, res: StepResult, now: float) -> bool:
        """Book a result that answers a sent request (False if none); the caller holds the lock."""
        sent = self.sent.pop(res.seq, None)
        if sent is None:
            return False
        self.answered += 1
        if self.outstanding == res.seq:
            self.outstanding = None
        rtt_ms = 1000.0 * (now - sent)
        if res.seq in self.timed:
            self.timed.discard(res.seq)
            self.results += 1
            self.latencies_ms.append(rtt_ms)
            self.eval_ms.append(res.eval_ms)
            if rtt_ms > 1000.0 * self.deadline_s and res.seq not in self.late:
                self.missed += 1
        return True

    def _check_decryption(self, res: StepResult) -> None:
        """Decrypt ``res`` and count the entries that differ from the exact integers."""
        agent = self.agent
        assert agent is not None and self.private is not None  # set up before the first tick
        before = agent.decrypt_errors
        with contextlib.suppress(ResultRejected):  # counted as decrypt errors below
            agent.finish(outputs_from_wire(res.edges, agent.params.name), self.private)
        self.decrypt_errors = agent.decrypt_errors - before

    def _on_error(self, _sample: zenoh.Sample) -> None:
        """Count an error reply (zenoh's callback thread)."""
        with self.lock:
            self.errors += 1

    def close(self) -> None:
        """Undeclare the entities (the session is closed by the caller)."""
        for entity in (self._pub, *self._subs):
            if entity is not None:
                with contextlib.suppress(Exception):
                    entity.undeclare()
        if self.agent is not None:
            self.agent.close()

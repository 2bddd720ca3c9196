"""The agent daemon: one robot's controller, with its key, talking to the edge over Zenoh.

Per step: the robot's measurement arrives on the sim link (``heform-sim/**``, the robot's own
sensor wire) → :meth:`EncryptedAgent.prepare` → StepRequest on the edge bus (``heform/**``,
ciphertexts only) → StepResult within the deadline → :meth:`EncryptedAgent.finish` → velocity
command back on the sim link. Late or lost results are counted and logged and the command for
that step is held or zeroed (``--on-deadline hold|stop``). UNKNOWN_KEY_SET / UNKNOWN_AGENT make
the agent register again and retry (an edge restart loses nothing). A plaintext shadow
controller fed the same measurements tracks what the encrypted one should compute.

The secret key is generated in this process and never leaves it (except into an optional 0600
key file, see :mod:`agent_client.keyfile`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, Literal

import numpy as np
import numpy.typing as npt

from agent_client.encrypted import EncryptedAgent, ResultRejected
from agent_client.faults import FaultConfig, fault_stats, wrap
from agent_client.trust import TrustFileError
from protocol import keys as K
from protocol import sim_messages as S
from protocol.auth import ReplyType, TrustedEdges
from protocol.codec import decode, encode, encode_chunks
from protocol.control.law import AgentLaw, AgentMeasurement, PlainAgentController
from protocol.convert import eval_keys_to_wire, inputs_to_wire, outputs_from_wire
from protocol.crypto.params import ParamSet, get_preset
from protocol.crypto.rng import CryptoRng
from protocol.messages import (
    EdgeInput,
    EdgeSpec,
    ErrorMessage,
    Register,
    RegisterAck,
    StepRequest,
    StepResult,
    key_set_id,
)
from protocol.wire import (
    ErrorCode,
    ProtocolError,
    step_request_bytes,
    wire_width,
)

if TYPE_CHECKING:
    import zenoh

    from protocol.control.scenario import Scenario
    from runtime.rerun_sink import RerunSink

log = logging.getLogger("heform.agent")

OnDeadline = Literal["hold", "stop"]

DEFAULT_FLEET: Final[str] = "default"
# Real time: the command must be out before the next measurement (Ts = 100 ms); leave 10 %.
REALTIME_DEADLINE_FRACTION: Final[float] = 0.9
# Lockstep: the world waits for us, so the deadline only guards against a vanished edge.
LOCKSTEP_DEADLINE_MS: Final[float] = 5000.0
# Registration: first wait for the ack, doubling per attempt up to the cap, within a total bound.
REGISTER_FIRST_WAIT_S: Final[float] = 0.5
REGISTER_MAX_WAIT_S: Final[float] = 4.0
DEFAULT_REGISTER_TIMEOUT_S: Final[float] = 30.0
# A step unanswered this long is published again (doubling), when the deadline leaves room
# for it (lockstep's 5 s, not real time's 90 ms): no reply at all means it was lost.
RESEND_AFTER_S: Final[float] = 1.0
# Re-registrations + retries one step may cost before it counts as failed.
MAX_STEP_ATTEMPTS: Final[int] = 3
# Granularity of every wait: how fast SIGINT/SIGTERM is noticed at worst.
POLL_S: Final[float] = 0.05
#: round trips on a made-up measurement between registering and declaring the agent ready:
#: the first two large puts of a zenoh session and the edge's first requests pay one-off
#: costs (buffers, routes, first calls) of 50–150 ms on a loaded 2-core host
WARM_UP_ROUNDS: Final[int] = 2
WARM_UP_TIMEOUT_S: Final[float] = 5.0
#: per-step μ̂ kept for the metrics JSON (an hour at 10 Hz; longer runs keep the first hour)
TRACE_MAX_STEPS: Final[int] = 36_000
#: log the first unauthenticated reply, then one in this many (a forger must not flood the log)
UNAUTHENTICATED_LOG_EVERY: Final[int] = 100
# Microseconds since the epoch start the sequence: a restarted agent (same key file, same key
# set) continues above every seq the edge has seen, with no state kept on disk.
SEQ_CLOCK_NS_PER_SEQ: Final[int] = 1000
RE_REGISTER_CODES: Final[frozenset[ErrorCode]] = frozenset(
    {ErrorCode.UNKNOWN_KEY_SET, ErrorCode.UNKNOWN_AGENT}
)
RESYNC_CODES: Final[frozenset[ErrorCode]] = frozenset(
    {ErrorCode.STALE_SEQ, ErrorCode.DUPLICATE_SEQ}
)


class RegistrationError(RuntimeError):
    """No edge acknowledged the registration in time, or an edge refused it."""


def agent_rng(agent_id: int, *, insecure_key_seed: int | None, key_seed: bytes | None) -> CryptoRng:
    """The agent's random stream: from its key file, fresh from the OS, or (insecure) a seed.

    The default is the OS: nothing public, not the world seed nor the agent id, determines a
    key. With ``insecure_key_seed`` the stream is the one ``heform simulate
    --insecure-key-seed`` gives agent ``agent_id`` (root.spawn per agent in order): anyone who
    knows the seed rebuilds the secret key, so it is for tests and demonstrations only.
    Results never need it: decryptions are exact, so a run's integers do not depend on the key.
    """
    if key_seed is not None:
        from agent_client.keyfile import KeyThenFreshRng

        return KeyThenFreshRng(key_seed)
    if insecure_key_seed is not None:
        root = CryptoRng.from_seed(insecure_key_seed)
        rng = root.spawn("agent-0")
        for j in range(1, agent_id + 1):
            rng = root.spawn(f"agent-{j}")
        return rng
    return CryptoRng()


def trusted_edges(config: AgentConfig) -> TrustedEdges | None:
    """The edge keys this agent obeys (None only with insecure_accept_unsigned).

    ValueError (a TrustFileError for a bad file) when no key is given: an agent that acted on
    any reply on the bus could be steered by anyone who can publish there.
    """
    keys = list(config.trusted_edge_keys)
    if config.trust_file is not None:
        from agent_client.trust import load_trust_file

        keys += list(load_trust_file(config.trust_file).keys)
    if keys:
        return TrustedEdges.of(keys)
    if config.insecure_accept_unsigned:
        log.warning(
            "agent %d: INSECURE: acting on unsigned edge replies; anyone on the bus can steer"
            " this robot (tests only)",
            config.agent_id,
        )
        return None
    raise TrustFileError(
        "no trusted edge key: pass --trust FILE (heform up writes one; heform edge"
        " --signing-key PATH writes PATH.pub) or, for tests only, --insecure-accept-unsigned"
    )


def percentile(values: Sequence[float], q: float) -> float | None:
    """The q-th percentile (nearest rank), None without samples."""
    if not values:
        return None
    s = sorted(values)
    return float(s[max(0, min(len(s) - 1, round(q / 100.0 * (len(s) - 1))))])


# -- the edge-bus client ---------------------------------------------------------------------


@dataclass
class _Mailbox:
    """Replies from the edge, matched to the request that is waiting for them."""

    cond: threading.Condition = field(default_factory=threading.Condition)
    results: dict[int, StepResult] = field(default_factory=dict)
    errors: dict[int | None, ErrorMessage] = field(default_factory=dict)
    acks: dict[str, RegisterAck] = field(default_factory=dict)
    waiting: set[int] = field(default_factory=set)
    late: int = 0
    late_errors: int = 0
    rejected: int = 0
    #: replies dropped unread: no signature, or not a trusted edge's for this request
    unauthenticated: int = 0
    resent: int = 0


class EdgeClient:
    """An agent's end of the edge bus: register, send steps, receive results and errors."""

    def __init__(
        self,
        session: zenoh.Session,
        fleet: str,
        agent_id: int,
        faults: FaultConfig | None = None,
        *,
        largest_step_bytes: int = 0,
        trusted: TrustedEdges | None = None,
        key_set_id: str | None = None,
    ) -> None:
        import zenoh

        from agent_client.shm import ShmPublisher, ShmPutter

        self.fleet = K.validate_fleet(fleet)
        self.agent_id = agent_id
        # None: unsigned replies accepted (insecure_accept_unsigned); else only signed ones.
        self.trusted = trusted
        self.key_set_id = key_set_id
        self.box = _Mailbox()
        # Replies first: our subscriptions reach the router before our first request does.
        self._subs = [
            session.declare_subscriber(K.result_key(fleet, agent_id), self._on_result),
            session.declare_subscriber(K.error_key(fleet, agent_id), self._on_error),
            session.declare_subscriber(K.register_ack_key(fleet, agent_id), self._on_ack),
        ]
        opts = {
            "congestion_control": zenoh.CongestionControl.BLOCK,
            "reliability": zenoh.Reliability.RELIABLE,
        }
        # Large messages go through a shared-memory buffer of ours (agent_client/shm.py).
        self.shm = ShmPutter(largest_step_bytes)
        # express: send at once instead of waiting to fill a batch (halves the round trip here).
        self._raw_step_pub = ShmPublisher(
            session.declare_publisher(K.step_key(fleet, agent_id), express=True, **opts), self.shm
        )
        # The faults model a lossy control loop: warm-up steps go around them (raw_step_pub).
        self._step_pub = wrap(self._raw_step_pub, faults)  # --drop-rate / --delay-ms, if asked
        self._reg_pub = ShmPublisher(
            session.declare_publisher(K.register_key(fleet, agent_id), **opts), self.shm
        )

    # -- callbacks (zenoh threads) --------------------------------------------------------------
    def _signed(
        self,
        sample: zenoh.Sample,
        payload: bytes,
        msg_type: ReplyType,
        key_sets: tuple[str | None, ...],
        seq: int | None,
    ) -> bool:
        """True if a trusted edge signed this reply to this agent's request; else count it."""
        trusted = self.trusted
        if trusted is None:
            return True
        att = None if sample.attachment is None else sample.attachment.to_bytes()
        for ksid in key_sets:
            if trusted.verify(att, self.fleet, msg_type, self.agent_id, ksid, seq, payload):
                return True
        with self.box.cond:
            self.box.unauthenticated += 1
            count = self.box.unauthenticated
        if count == 1 or count % UNAUTHENTICATED_LOG_EVERY == 0:
            log.warning(
                "dropped %s %s reply (%s; seq %s): not signed by a trusted edge",
                count, msg_type, "no signature" if att is None else "bad signature", seq,
            )  # fmt: skip
        return False

    def _on_result(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        try:
            res = decode(payload, StepResult)
            if res.agent_id != self.agent_id:
                raise ProtocolError(ErrorCode.MALFORMED, "result for another agent")
        except ProtocolError as exc:
            with self.box.cond:
                self.box.rejected += 1
            log.warning("rejected a result: %s", exc)
            return
        if not self._signed(sample, payload, "result", (self.key_set_id,), res.seq):
            return
        with self.box.cond:
            if res.seq in self.box.waiting:
                self.box.results[res.seq] = res
                self.box.cond.notify_all()
            else:
                self.box.late += 1  # after its deadline, or a second edge's duplicate

    def _on_error(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        try:
            err = decode(payload, ErrorMessage)
        except ProtocolError as exc:
            log.warning("rejected an error message: %s", exc)
            return
        # An edge names the request's key set, or none if it could not read one.
        if not self._signed(sample, payload, "error", (self.key_set_id, None), err.seq):
            return
        with self.box.cond:
            if err.seq is not None and err.seq not in self.box.waiting:
                # e.g. STALE_SEQ for a step given up at its deadline and superseded at the edge
                self.box.late_errors += 1
                return
            self.box.errors[err.seq] = err
            self.box.cond.notify_all()

    def _on_ack(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        try:
            ack = decode(payload, RegisterAck)
        except ProtocolError as exc:
            log.warning("rejected a register ack: %s", exc)
            return
        if ack.agent_id != self.agent_id or not self._signed(
            sample, payload, "register_ack", (ack.key_set_id,), None
        ):
            return
        with self.box.cond:
            self.box.acks[ack.key_set_id] = ack
            self.box.cond.notify_all()

    # -- requests ----------------------------------------------------------------------------
    def register(
        self,
        payload: bytes,
        ksid: str,
        *,
        timeout_s: float,
        stop: threading.Event | None = None,
    ) -> RegisterAck:
        """Publish Register until an ack for ``ksid`` arrives (bounded waits, bounded total)."""
        deadline = time.monotonic() + timeout_s
        wait = REGISTER_FIRST_WAIT_S
        attempt = 0
        with self.box.cond:
            self.box.acks.pop(ksid, None)
            self.box.errors.pop(None, None)
        while True:
            attempt += 1
            self._reg_pub.put(payload)
            until = min(deadline, time.monotonic() + wait)
            with self.box.cond:
                while True:
                    ack = self.box.acks.pop(ksid, None)
                    if ack is not None:
                        log.info(
                            "registered key set %s… with edge %s (attempt %d)",
                            ksid[:12],
                            ack.edge_id,
                            attempt,
                        )
                        return ack
                    err = self.box.errors.pop(None, None)
                    if err is not None:
                        raise RegistrationError(
                            f"edge refused registration: {err.code.value}: {err.message}"
                        )
                    left = until - time.monotonic()
                    if left <= 0 or (stop is not None and stop.is_set()):
                        break
                    self.box.cond.wait(min(left, POLL_S))
            if stop is not None and stop.is_set():
                raise RegistrationError("interrupted while registering")
            if time.monotonic() >= deadline:
                raise RegistrationError(
                    f"no edge acknowledged the registration within {timeout_s:g} s"
                    f" ({attempt} attempts)"
                )
            log.info("no register ack after %.1f s; retrying", wait)
            wait = min(REGISTER_MAX_WAIT_S, 2 * wait)

    def request(
        self,
        payload: bytes | Sequence[bytes | memoryview],
        seq: int,
        *,
        until: float,
        stop: threading.Event | None = None,
        resend_after: float | None = None,
        faults: bool = True,
    ) -> StepResult | ErrorMessage | None:
        """Publish a step and wait until ``until`` (monotonic) for its result or error.

        With ``resend_after`` the same step (same seq) is published again after that many
        seconds of silence, then after twice as long, and so on: a request lost in a replica
        handover is answered by the new owner instead of costing the whole deadline. The edge
        computes a seq once; DUPLICATE_SEQ for a re-sent seq only says it is under way.
        ``payload`` may be the pieces of :func:`protocol.codec.encode_chunks`; ``faults=False``
        sends around the injected faults (warm-up steps).
        """
        pub = self._step_pub if faults else self._raw_step_pub
        with self.box.cond:
            self.box.waiting.add(seq)
        resent = 0
        wait = resend_after
        next_send = None if wait is None else time.monotonic() + wait
        try:
            self._send(pub, payload)
            with self.box.cond:
                while True:
                    res = self.box.results.pop(seq, None)
                    if res is not None:
                        return res
                    err = self.box.errors.pop(seq, None)
                    if err is not None and not (resent and err.code is ErrorCode.DUPLICATE_SEQ):
                        return err
                    now = time.monotonic()
                    left = until - now
                    if left <= 0 or (stop is not None and stop.is_set()):
                        return None
                    if next_send is not None and wait is not None and now >= next_send:
                        resent += 1
                        self.box.resent += 1
                        log.info("seq %d: no reply after %.1f s; sending it again", seq, wait)
                        self._send(pub, payload)
                        wait *= 2
                        next_send = now + wait
                        continue
                    step = left if next_send is None else min(left, next_send - now)
                    self.box.cond.wait(min(step, POLL_S))
        finally:
            with self.box.cond:
                self.box.waiting.discard(seq)
                self.box.results.pop(seq, None)

    def _send(self, pub: Any, payload: bytes | Sequence[bytes | memoryview]) -> None:
        """One put: pieces straight to the plain publisher, one ``bytes`` to the fault injector.

        A delayed put is sent after the next step has been encoded, so it must own its bytes
        rather than refer to the encoder's arrays.
        """
        if pub is self._raw_step_pub:
            pub.put(payload)
        else:
            pub.put(payload if isinstance(payload, bytes) else b"".join(payload))

    def close(self) -> None:
        """Undeclare everything."""
        for entity in (*self._subs, self._step_pub, self._reg_pub):
            with contextlib.suppress(Exception):
                entity.undeclare()


# -- the agent -----------------------------------------------------------------------------------


#: the zero pool holds this many steps' Enc2 blocks by default: the next step's are ready
#: when its measurement arrives, and one step more absorbs a late filler
AUTO_POOL_STEPS: Final[int] = 2
#: ... unless that is more memory than this (N = 120, paper modulus: 4.4 MB per block)
AUTO_POOL_MAX_BYTES: Final[int] = 64 * 1024 * 1024


def auto_pool_capacity(law: AgentLaw, params: ParamSet, requested: int | None) -> int:
    """Zero-pool blocks for an agent: ``requested``, or (None) two steps' worth within 64 MiB.

    Precomputing the encryptions of zero in the idle part of each period takes about two
    thirds of ``prepare`` off the step's critical path. On a loaded host, where every agent
    gets its measurement at the same instant, that is the burst that makes deadlines late.
    """
    if requested is not None:
        return requested
    per_step = 3 * len(law.edges)
    block = wire_width(params.q) * params.rows * (params.n + 1)  # bytes of one stored Enc2
    fits = AUTO_POOL_MAX_BYTES // max(1, block)
    return max(0, min(AUTO_POOL_STEPS * per_step, fits))


@dataclass(frozen=True)
class AgentConfig:
    """Settings of one agent daemon (``agent_id`` 0-based, as on the wire)."""

    agent_id: int
    fleet: str = DEFAULT_FLEET
    graph: str = "triangle"
    mu: tuple[str, ...] | None = None
    preset: str = "paper"
    mode: Literal["evolve", "refresh"] = "evolve"
    estimator: bool = True
    on_deadline: OnDeadline = "hold"
    deadline_ms: float | None = None
    lockstep: bool = False
    ts: float = 0.1
    #: the world seed: picks the graph of ``rigid:N`` (as heform sim --seed); never the keys
    seed: int = 0
    #: keys from this public seed instead of the OS: anyone can rebuild them (tests only)
    insecure_key_seed: int | None = None
    key_file: Path | None = None
    #: trust file of the edge keys whose signed replies this agent acts on (agent_client/trust)
    trust_file: Path | None = None
    #: raw 32-byte edge public keys trusted besides the trust file's
    trusted_edge_keys: tuple[bytes, ...] = ()
    #: act on unsigned replies too: anyone on the bus can then steer the robot (tests only)
    insecure_accept_unsigned: bool = False
    #: compare each decryption with the integer the agent expects (the edge's work, in the
    #: clear, done again); range and noise checks run either way
    verify: bool = True
    register_timeout_s: float = DEFAULT_REGISTER_TIMEOUT_S
    #: Enc2 zero blocks precomputed between steps; None: :data:`AUTO_POOL_STEPS` steps' worth
    pool_capacity: int | None = None
    #: round trips made (and thrown away) before the agent declares itself ready
    warm_up_rounds: int = WARM_UP_ROUNDS
    metrics_out: Path | None = None
    faults: FaultConfig | None = None

    @property
    def deadline_s(self) -> float:
        """Measurement-to-command deadline in seconds."""
        if self.deadline_ms is not None:
            return self.deadline_ms / 1000.0
        if self.lockstep:
            return LOCKSTEP_DEADLINE_MS / 1000.0
        return REALTIME_DEADLINE_FRACTION * self.ts

    def scenario(self) -> Scenario:
        """The scenario this agent's law is taken from (only agent_law(agent_id) is used)."""
        from protocol.control.law import ControlGains
        from protocol.control.scenario import build_scenario

        s = build_scenario(
            self.graph,
            None if self.mu is None else list(self.mu),
            gains=ControlGains(ts=self.ts),
            estimator=self.estimator,
            seed=self.seed,
        )
        if not 0 <= self.agent_id < s.graph.n_agents:
            raise ValueError(
                f"agent id {self.agent_id} outside 0..{s.graph.n_agents - 1} for graph"
                f" {s.graph.name!r}"
            )
        return s


@dataclass
class StepOutcome:
    """What one control step produced."""

    t: int
    u: npt.NDArray[np.float64]
    status: Literal["ok", "hold", "stop"]  # the sim-link command status
    latency_ms: float | None  # request published → result received
    compute_ms: float  # measurement received → command ready
    missed: bool


@dataclass
class AgentMetrics:
    """Everything the metrics JSON reports."""

    latencies_ms: list[float] = field(default_factory=list)
    compute_ms: list[float] = field(default_factory=list)
    measurements: int = 0
    steps: int = 0
    missed_deadlines: int = 0
    skipped_measurements: int = 0
    repeated_measurements: int = 0
    registrations: int = 0
    #: round-trip time of each warm-up step (None: no answer within WARM_UP_TIMEOUT_S)
    warm_up_ms: list[float | None] = field(default_factory=list)
    errors: dict[str, int] = field(default_factory=dict)
    #: results that decrypted but failed a check (see EncryptedAgent._check): never applied
    rejected_results: int = 0
    mu_hat_max_abs_diff_vs_plain: float = 0.0
    last_t: int | None = None
    #: (t, μ̂ after step t on every estimating edge), at most TRACE_MAX_STEPS entries
    mu_hat_trace: list[tuple[int, list[float]]] = field(default_factory=list)


class AgentDaemon:
    """One agent: key, encrypted controller, plaintext shadow, edge client, sim link."""

    def __init__(
        self,
        session: zenoh.Session,
        config: AgentConfig,
        *,
        stop: threading.Event | None = None,
        rerun: RerunSink | None = None,
    ) -> None:
        self.session = session
        self.config = config
        self.stop = stop or threading.Event()
        self.rerun = rerun
        scenario = config.scenario()
        self.scenario = scenario
        self.law = scenario.agent_law(config.agent_id)
        self.params: ParamSet = get_preset(config.preset)
        self.trusted = trusted_edges(config)
        key_seed = None
        if config.key_file is not None and config.insecure_key_seed is not None:
            raise ValueError("--key-file and --insecure-key-seed exclude each other")
        if config.key_file is not None:
            from agent_client.keyfile import load_or_create

            key_seed = load_or_create(
                config.key_file, agent_id=config.agent_id, param_set=self.params.name
            )
        elif config.insecure_key_seed is not None:
            log.warning(
                "agent %d: INSECURE: keys from the public seed --insecure-key-seed %d; anyone"
                " who knows it decrypts everything this agent sends (tests only)",
                config.agent_id,
                config.insecure_key_seed,
            )
        rng = agent_rng(
            config.agent_id, insecure_key_seed=config.insecure_key_seed, key_seed=key_seed
        )
        self.agent = EncryptedAgent(
            self.law,
            self.params,
            mode=config.mode,
            rng=rng,
            estimator=scenario.estimator,
            verify=config.verify,
        )
        refresh: Callable[[], None] | None = getattr(rng, "refresh", None)
        if refresh is not None:
            refresh()  # key and evaluation keys made: from now on, fresh randomness only
        pool_capacity = auto_pool_capacity(self.law, self.params, config.pool_capacity)
        if pool_capacity > 0:
            self.agent.start_pool(pool_capacity)  # from the fresh stream (see start_pool)
        self.shadow = PlainAgentController(self.law, estimator=scenario.estimator)
        self.labels = {e.edge: e.label for e in self.law.edges}
        self.eval_keys = eval_keys_to_wire(self.agent.eval_keys)
        self.key_set_id = key_set_id(self.eval_keys)
        self._register_payload = encode(
            Register(
                agent_id=config.agent_id,
                param_set=self.params.name,
                key_set_id=self.key_set_id,
                eval_keys=self.eval_keys,
                edges=tuple(
                    EdgeSpec(edge=e.label, estimating=e.estimating and scenario.estimator)
                    for e in self.law.edges
                ),
            )
        )
        self.edge = EdgeClient(
            session,
            config.fleet,
            config.agent_id,
            faults=config.faults,
            largest_step_bytes=step_request_bytes(self.agent.ctx, len(self.law.edges)),
            trusted=self.trusted,
            key_set_id=self.key_set_id,
        )
        self.metrics = AgentMetrics()
        self._seq = time.time_ns() // SEQ_CLOCK_NS_PER_SEQ
        self._last_u = np.zeros(2)
        self._edge_appeared = threading.Event()
        self._edge_watch: Any = None
        self._alive_token: Any = None

    # -- registration ------------------------------------------------------------------------
    def register(self, timeout_s: float | None = None) -> RegisterAck:
        """Register the evaluation keys (bounded retries); RegistrationError on failure."""
        ack = self.edge.register(
            self._register_payload,
            self.key_set_id,
            timeout_s=self.config.register_timeout_s if timeout_s is None else timeout_s,
            stop=self.stop,
        )
        self.metrics.registrations += 1
        return ack

    def warm_up(self, rounds: int | None = None) -> list[float | None]:
        """Round trips on a made-up measurement before the first real one; returns their ms.

        The first large puts of a zenoh session, the router's first routes and the edge's
        first requests from this agent cost far more than later ones; on a loaded host they
        made every agent miss its step-0 deadline. The request is a normal encrypted step,
        indistinguishable to the edge (fresh encryptions of the neighbours at their desired
        distances, the current μ̂ state); its result is dropped, so no state advances.
        """
        rel = {}
        edges = self.law.edges
        for k, e in enumerate(edges):
            a = 2.0 * math.pi * k / len(edges)
            rel[e.neighbour] = (e.desired_distance * math.cos(a), e.desired_distance * math.sin(a))
        m = AgentMeasurement.from_mapping(self.config.agent_id, rel)
        times: list[float | None] = []
        for _ in range(self.config.warm_up_rounds if rounds is None else rounds):
            if self.stop.is_set():
                break
            inputs, _private = self.agent.prepare(m)
            seq = self._next_seq()
            payload = self._step_payload(seq, inputs_to_wire(inputs))
            sent = time.perf_counter()
            until = time.monotonic() + WARM_UP_TIMEOUT_S
            reply = self.edge.request(payload, seq, until=until, stop=self.stop, faults=False)
            rtt = 1000.0 * (time.perf_counter() - sent) if reply is not None else None
            times.append(rtt)
            if reply is None:
                # Not fatal, and another round would wait as long again: the real steps
                # meet whatever is wrong (and re-register or resync) as they would anyway.
                log.warning("warm-up step: no answer within %.0f s; going on", WARM_UP_TIMEOUT_S)
                break
            if isinstance(reply, ErrorMessage):
                log.warning("warm-up step: edge says %s; going on", reply.code.value)
                if reply.code in RESYNC_CODES:
                    self._resync_seq()
        pool = self.agent.pool
        if pool is not None:  # the warm-up drew on it: step 0 should find it full again
            pool.wait_filled(pool.capacity, WARM_UP_TIMEOUT_S)
        self.metrics.warm_up_ms.extend(times)
        if times:
            shown = ", ".join("-" if t is None else f"{t:.1f}" for t in times)
            log.info("warm-up round trips: %s ms", shown)
        return times

    def _step_payload(self, seq: int, edges: tuple[EdgeInput, ...]) -> list[bytes | memoryview]:
        """The encoded StepRequest of this agent's key set, in pieces (see EdgeClient.request)."""
        return encode_chunks(
            StepRequest(
                agent_id=self.config.agent_id,
                key_set_id=self.key_set_id,
                seq=seq,
                mode=self.config.mode,
                edges=edges,
            )
        )

    def announce_ready(self) -> None:
        """Declare this agent's liveliness token: registered, warmed up, ready to step."""
        if self._alive_token is None:
            key = K.agent_alive_key(self.config.fleet, self.config.agent_id)
            self._alive_token = self.session.liveliness().declare_token(key)

    def watch_edges(self) -> None:
        """Re-register early when an edge (re)appears (liveliness), saving a refused step."""
        import zenoh

        def on_token(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                self._edge_appeared.set()

        self._edge_watch = self.session.liveliness().declare_subscriber(
            K.edge_alive_pattern(self.config.fleet), on_token
        )

    def _next_seq(self) -> int:
        self._seq += 1
        return self._seq

    def _resync_seq(self) -> None:
        """Jump the sequence to the clock (the edge saw newer seqs of this key set)."""
        self._seq = max(self._seq + 1, time.time_ns() // SEQ_CLOCK_NS_PER_SEQ)

    # -- one step ----------------------------------------------------------------------------
    def fallback(self, t: int, received: float) -> StepOutcome:
        """No command could be computed for step t: stand still (sim status "hold")."""
        compute_ms = 1e3 * max(0.0, time.perf_counter() - received)
        return StepOutcome(t, np.zeros(2), "hold", None, compute_ms, missed=False)

    def step(self, t: int, m: AgentMeasurement, received: float) -> StepOutcome:
        """Encrypted round trip for measurement t received at ``received`` (perf_counter)."""
        cfg = self.config
        deadline = time.monotonic() + max(0.0, cfg.deadline_s - (time.perf_counter() - received))
        if self._edge_appeared.is_set() and self.metrics.registrations:
            self._edge_appeared.clear()
            with contextlib.suppress(RegistrationError):
                self.register(timeout_s=max(0.0, deadline - time.monotonic()))
        pool = self.agent.pool
        if pool is not None:
            # The filler would compete with this step (and with the edge and the other
            # agents, which all got their measurements now): it refills once the step is done.
            pool.pause()
        try:
            return self._step(t, m, received, deadline)
        finally:
            if pool is not None:
                pool.resume()

    def _step(self, t: int, m: AgentMeasurement, received: float, deadline: float) -> StepOutcome:
        cfg = self.config
        inputs, private = self.agent.prepare(m)
        wire_inputs = inputs_to_wire(inputs)
        latency_ms: float | None = None
        result: StepResult | None = None
        for _ in range(MAX_STEP_ATTEMPTS):
            seq = self._next_seq()
            payload = self._step_payload(seq, wire_inputs)
            sent = time.perf_counter()
            resend = RESEND_AFTER_S if cfg.deadline_s >= 2 * RESEND_AFTER_S else None
            reply = self.edge.request(
                payload, seq, until=deadline, stop=self.stop, resend_after=resend
            )
            if isinstance(reply, StepResult):
                latency_ms = 1000.0 * (time.perf_counter() - sent)
                result = reply
                break
            if reply is None:
                break  # deadline (or stop)
            code = reply.code
            self.metrics.errors[code.value] = self.metrics.errors.get(code.value, 0) + 1
            if code in RE_REGISTER_CODES:
                log.info("step %d: edge says %s; registering again", t, code.value)
                try:
                    self.register(timeout_s=max(0.0, deadline - time.monotonic()))
                except RegistrationError as exc:
                    log.warning("step %d: re-registration failed: %s", t, exc)
                    break
                continue
            if code in RESYNC_CODES:
                self._resync_seq()
                continue
            log.error("step %d: edge refused the request: %s: %s", t, code.value, reply.message)
            break
        compute_ms = 1000.0 * (time.perf_counter() - received)
        rejected = False
        if result is not None and time.monotonic() <= deadline:
            try:
                u = self.agent.finish(outputs_from_wire(result.edges, self.params.name), private)
            except (ResultRejected, ProtocolError, ValueError) as exc:
                # Never applied: u, ξ̄̄ and μ̂ stay where they were; the step counts as lost.
                rejected = True
                self.metrics.rejected_results += 1
                log.error("step %d: result from edge %s rejected: %s", t, result.edge_id, exc)
            else:
                self._after_success(m)
                self._last_u = u
                return StepOutcome(t, u, "ok", latency_ms, compute_ms, missed=False)
        if not rejected:
            self.metrics.missed_deadlines += 1
        # On the sim link "hold" means "stand still this step"; holding the last command is
        # re-sending its velocity as a normal command (a zero-order hold).
        if cfg.on_deadline == "hold":
            u, status = self._last_u, "ok"
        else:
            u, status = np.zeros(2), "hold"
        log.warning(
            "step %d: %s: %s", t,
            "result rejected" if rejected
            else f"no result within the {cfg.deadline_s * 1000:.0f} ms deadline",
            "holding the last command" if cfg.on_deadline == "hold" else "standing still",
        )  # fmt: skip
        return StepOutcome(t, u, status, latency_ms, compute_ms, missed=True)

    def _after_success(self, m: AgentMeasurement) -> None:
        """Advance the shadow on the same measurement and track the μ̂ difference."""
        self.shadow.step(m)
        enc, plain = self.agent.mu_hat(), self.shadow.mu_hat()
        diffs = [abs(enc[k] - plain[k]) for k in enc]
        if diffs:
            self.metrics.mu_hat_max_abs_diff_vs_plain = max(
                self.metrics.mu_hat_max_abs_diff_vs_plain, max(diffs)
            )
        self.metrics.steps += 1

    def log_step(self, outcome: StepOutcome, m: AgentMeasurement, time_s: float) -> None:
        """Stream μ̂ (and the shadow's), distance errors, noise and latency to Rerun."""
        if self.rerun is None or not self.rerun.enabled:
            return
        errors = self.law.distance_errors(m)
        self.rerun.log_agent(
            outcome.t,
            time_s,
            self.config.agent_id,
            mu_hat={self.labels[k]: v for k, v in self.agent.mu_hat().items()},
            mu_hat_plain={self.labels[k]: v for k, v in self.shadow.mu_hat().items()},
            distance_error={self.labels[k]: v for k, v in errors.items()},
            noise_bits=self.agent.noise_bits_used_max,
            latency_ms=outcome.latency_ms,
        )

    # -- metrics ----------------------------------------------------------------------------
    def record_trace(self, t: int) -> None:
        """Keep μ̂ after step t (late or lost steps repeat the previous value)."""
        trace = self.metrics.mu_hat_trace
        if len(trace) < TRACE_MAX_STEPS:
            mu = self.agent.mu_hat()
            trace.append((t, [float(mu[k]) for k in sorted(mu)]))

    def summary(self) -> dict[str, Any]:
        """The metrics JSON."""
        m = self.metrics
        lat = m.latencies_ms
        watch = self.agent.noise_watch
        return {
            "agent_id": self.config.agent_id,
            "agent": self.config.agent_id + 1,
            "fleet": self.config.fleet,
            "graph": self.scenario.graph.name,
            "preset": self.params.name,
            "mode": self.config.mode,
            "lockstep": self.config.lockstep,
            "security_note": self.params.security_note,
            "security_bits": round(self.params.security.bits, 1),
            "demonstration": self.params.demonstration,
            "insecure_key_seed": self.config.insecure_key_seed,
            "key_set_id": self.key_set_id,
            "measurements": m.measurements,
            "steps": m.steps,
            "last_t": m.last_t,
            "missed_deadlines": m.missed_deadlines,
            "deadline_ms": self.config.deadline_s * 1000.0,
            "on_deadline": self.config.on_deadline,
            "skipped_measurements": m.skipped_measurements,
            "repeated_measurements": m.repeated_measurements,
            "registrations": m.registrations,
            "warm_up_ms": [None if t is None else round(t, 3) for t in m.warm_up_ms],
            "edge_errors": dict(m.errors),
            "late_results": self.edge.box.late,
            "unauthenticated_replies": self.edge.box.unauthenticated,
            "trusted_edge_keys": [] if self.trusted is None else self.trusted.fingerprints(),
            "late_errors": self.edge.box.late_errors,
            "resent_steps": self.edge.box.resent,
            "latency_ms_p50": percentile(lat, 50),
            "latency_ms_p99": percentile(lat, 99),
            "latency_ms_max": max(lat) if lat else None,
            "latency_samples_ms": [round(x, 4) for x in lat],
            "compute_ms_p50": percentile(m.compute_ms, 50),
            "compute_ms_p99": percentile(m.compute_ms, 99),
            "cpu_s": round(time.process_time(), 3),  # this process (pool thread included)
            "mu_hat_final": {self.labels[k]: v for k, v in self.agent.mu_hat().items()},
            "mu_hat_plain_final": {self.labels[k]: v for k, v in self.shadow.mu_hat().items()},
            "mu_hat_max_abs_diff_vs_plain": m.mu_hat_max_abs_diff_vs_plain,
            "decrypt_errors": self.agent.decrypt_errors,
            "rejected_results": m.rejected_results,
            "verify": self.config.verify,
            "noise_bits_used_max": self.agent.noise_bits_used_max,
            "noise_bits_budget": math.log2(self.params.L / 2),
            "predicted_first_wrong_decryption_step": watch.predicted_failure_step(),
            "faults": fault_stats(self.edge._step_pub),
            "mu_hat_trace": {
                "edges": [self.labels[k] for k in sorted(self.agent.mu_hat())],
                "t": [t for t, _ in m.mu_hat_trace],
                "mu_hat": [v for _, v in m.mu_hat_trace],
            },
        }

    def write_metrics(self) -> None:
        """Write the metrics JSON to --metrics-out (atomically), if asked."""
        path = self.config.metrics_out
        if path is None:
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(json.dumps(self.summary(), indent=1, sort_keys=True))
        tmp.replace(path)

    def close(self) -> None:
        """Release the edge client, the liveliness watch and token, and the agent's pool."""
        for entity in (self._alive_token, self._edge_watch):
            if entity is not None:
                with contextlib.suppress(Exception):
                    entity.undeclare()
        self.edge.close()
        self.agent.close()


# -- the sim link ------------------------------------------------------------------------------


@dataclass
class _Inbox:
    """Newest measurement not yet handled, the sim's end-of-run flag."""

    cond: threading.Condition = field(default_factory=threading.Condition)
    latest: tuple[S.Measurement, float] | None = None
    done: bool = False
    done_t: int = 0
    rejected: int = 0


class SimLink:
    """The robot's own sensor/actuator wire: measurements in, commands out (``heform-sim/**``)."""

    def __init__(self, session: zenoh.Session, fleet: str, robot: int) -> None:
        import zenoh

        self.fleet = S.check_fleet(fleet)
        self.robot = robot
        self.inbox = _Inbox()
        self.answered_t: int = -1
        self._answers: dict[int, bytes] = {}
        self._answers_lock = threading.Lock()
        self._cmd_pub = session.declare_publisher(
            S.command_key(fleet, robot),
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
            express=True,
        )
        self._subs = [
            session.declare_subscriber(S.measurement_key(fleet, robot), self._on_measurement),
            session.declare_subscriber(S.status_key(fleet), self._on_status),
        ]

    def _on_measurement(self, sample: zenoh.Sample) -> None:
        received = time.perf_counter()
        try:
            m = S.decode_as(sample.payload.to_bytes(), S.Measurement)
            if m.robot != self.robot:
                raise S.SimMessageError(f"measurement for robot {m.robot}")
        except S.SimMessageError as exc:
            with self.inbox.cond:
                self.inbox.rejected += 1
            log.warning("rejected a measurement: %s", exc)
            return
        with self._answers_lock:
            answer = self._answers.get(m.t)
        if answer is not None:
            self._cmd_pub.put(answer)  # the sim re-sent t: same command, controller not stepped
            return
        with self.inbox.cond:
            newest = self.inbox.latest
            if m.t > self.answered_t and (newest is None or m.t > newest[0].t):
                self.inbox.latest = (m, received)
                self.inbox.cond.notify_all()

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            st = S.decode_as(sample.payload.to_bytes(), S.SimStatus)
        except S.SimMessageError:
            return
        if st.done:
            with self.inbox.cond:
                self.inbox.done = True
                self.inbox.done_t = st.t
                self.inbox.cond.notify_all()

    def next_measurement(
        self, stop: threading.Event, timeout_s: float | None = None
    ) -> tuple[S.Measurement, float] | None:
        """The newest unhandled measurement; None on stop, end of run or timeout."""
        until = None if timeout_s is None else time.monotonic() + timeout_s
        with self.inbox.cond:
            while True:
                item = self.inbox.latest
                if item is not None:
                    self.inbox.latest = None
                    return item
                if self.inbox.done or stop.is_set():
                    return None
                left = POLL_S if until is None else min(POLL_S, until - time.monotonic())
                if left <= 0:
                    return None
                self.inbox.cond.wait(left)

    @property
    def done(self) -> bool:
        """The sim announced the end of the run."""
        with self.inbox.cond:
            return self.inbox.done

    def send(self, t: int, u: npt.NDArray[np.float64], status: S.CommandStatus) -> None:
        """Publish the command for step t and remember it for re-sent measurements."""
        cmd = S.Command(robot=self.robot, t=t, vx=float(u[0]), vy=float(u[1]), status=status)
        payload = S.encode(cmd)
        with self._answers_lock:
            self._answers = {t: payload}  # only the current step can be re-sent
        with self.inbox.cond:
            self.answered_t = max(self.answered_t, t)
        self._cmd_pub.put(payload)

    def leave(self) -> None:
        """Tell the sim this robot stops (also the acknowledgement of the end of the run)."""
        with self.inbox.cond:
            t = max(0, self.answered_t, self.inbox.done_t)
        with self._answers_lock:
            self._answers = {}
        self._cmd_pub.put(S.encode(S.Command(robot=self.robot, t=t, status="stop")))

    def close(self) -> None:
        """Undeclare everything."""
        for entity in (*self._subs, self._cmd_pub):
            with contextlib.suppress(Exception):
                entity.undeclare()


def run_agent(daemon: AgentDaemon, link: SimLink) -> None:
    """The control loop: measurement → encrypted step → command, until done or stopped."""
    cfg = daemon.config
    last_t: int | None = None
    while not daemon.stop.is_set():
        item = link.next_measurement(daemon.stop)
        if item is None:
            if link.done or daemon.stop.is_set():
                break
            continue
        msg, received = item
        daemon.metrics.measurements += 1
        if last_t is not None and msg.t > last_t + 1:
            daemon.metrics.skipped_measurements += msg.t - last_t - 1
        last_t = msg.t
        m: AgentMeasurement | None = None
        try:
            m = msg.to_agent_measurement()
            outcome = daemon.step(msg.t, m, received)
        except (ProtocolError, ValueError) as exc:
            # e.g. the LIDAR lost a neighbour (GraphError) or a value left the encoding's range
            # (QuantizerError): no command can be computed for this step.
            log.error("step %d: no command computed: %s", msg.t, exc)
            outcome = daemon.fallback(msg.t, received)
        link.send(outcome.t, outcome.u, outcome.status)
        if outcome.latency_ms is not None:  # late round trips count too: latency is latency
            daemon.metrics.latencies_ms.append(outcome.latency_ms)
        daemon.metrics.compute_ms.append(outcome.compute_ms)
        daemon.metrics.last_t = outcome.t
        daemon.record_trace(outcome.t)
        if m is not None:
            daemon.log_step(outcome, m, msg.time_s)
    if link.done:
        log.info("the sim ended the run after step %s", last_t)
    link.leave()
    if cfg.lockstep and daemon.metrics.missed_deadlines:
        log.warning("%d missed deadlines in lockstep", daemon.metrics.missed_deadlines)

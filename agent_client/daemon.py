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
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Final, Literal

import numpy as np
import numpy.typing as npt

from agent_client.config import (
    AgentConfig,
    agent_rng,
    auto_pool_capacity,
    trusted_edges,
)
from agent_client.edge_client import EdgeClient, RegistrationError
from agent_client.encrypted import EncryptedAgent, ResultRejected
from agent_client.sim_link import SimLink
from protocol import keys as K
from protocol.codec import encode, encode_chunks
from protocol.control.law import AgentMeasurement, PlainAgentController
from protocol.convert import eval_keys_to_wire, inputs_to_wire, outputs_from_wire
from protocol.crypto.params import ParamSet, get_preset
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
)
from runtime.stats import percentile

if TYPE_CHECKING:
    import zenoh

    from runtime.observer import AgentObserver

log = logging.getLogger("heform.agent")

# A step unanswered this long is published again (doubling), when the deadline leaves room
# for it (lockstep's 5 s, not real time's 90 ms): no reply at all means it was lost.
RESEND_AFTER_S: Final[float] = 1.0
# Re-registrations + retries one step may cost before it counts as failed.
MAX_STEP_ATTEMPTS: Final[int] = 3
WARM_UP_TIMEOUT_S: Final[float] = 5.0
#: per-step μ̂ kept for the metrics JSON (an hour at 10 Hz; longer runs keep the first hour)
TRACE_MAX_STEPS: Final[int] = 36_000
# Microseconds since the epoch start the sequence: a restarted agent (same key file, same key
# set) continues above every seq the edge has seen, with no state kept on disk.
SEQ_CLOCK_NS_PER_SEQ: Final[int] = 1000
RE_REGISTER_CODES: Final[frozenset[ErrorCode]] = frozenset(
    {ErrorCode.UNKNOWN_KEY_SET, ErrorCode.UNKNOWN_AGENT}
)
RESYNC_CODES: Final[frozenset[ErrorCode]] = frozenset(
    {ErrorCode.STALE_SEQ, ErrorCode.DUPLICATE_SEQ}
)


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
        rerun: AgentObserver | None = None,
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
            "faults": self.edge.fault_stats(),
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

    def __enter__(self) -> AgentDaemon:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Release the edge client, the liveliness watch and token, and the agent's pool."""
        for entity in (self._alive_token, self._edge_watch):
            if entity is not None:
                with contextlib.suppress(Exception):
                    entity.undeclare()
        self.edge.close()
        self.agent.close()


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

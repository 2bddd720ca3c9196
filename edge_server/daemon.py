"""The edge daemon: serves every agent's encrypted control law over Zenoh, holding no key.

Intake: subscribers on ``heform/{fleet}/agent/*/register`` and ``…/step``. Zenoh runs one
subscriber's callbacks serially, so a callback only copies the payload into a bounded queue;
``workers`` dispatcher threads take tasks from it, so one heavy agent never stalls the others.
With ``pool="process"`` each dispatcher thread drives one worker *process* (decoding and
evaluation are numpy-bound but hold the GIL for many small operations, so processes scale
across cores; threads avoid the copies and win when requests are few or large).

State: a bounded LRU of registrations (EvalKeys per (agent, key set)) and the newest sequence
number per key set — nothing an agent cannot restore by registering again (a step naming an
unknown key set is answered UNKNOWN_KEY_SET). Every refused request gets a typed ErrorMessage
on ``…/error``. Results go out with congestion control BLOCK and reliable reliability: a result
is never silently dropped. The edge announces itself with a liveliness token and publishes an
EdgeStatus periodically.
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, Literal

from edge_server.admission import check_step_against
from edge_server.cache import RegistrationCache
from edge_server.limits import DEFAULT_RATE_BURST, DEFAULT_RATE_PER_S, AgentRateLimiter
from edge_server.metrics import EdgeMetrics
from edge_server.replicas import ReplicaSet, peek_seq
from edge_server.replies import Replies
from edge_server.signing import load_or_create_signing_key, peek_key_set_id
from edge_server.workers import InlineWorker, ProcessWorker, Registration, Task
from protocol import keys as K
from protocol.auth import EdgeSigner, ReplyType, format_public_key
from protocol.codec import decode, encode
from protocol.convert import eval_keys_from_wire
from protocol.crypto import kernels
from protocol.keys import DEFAULT_FLEET
from protocol.messages import (
    EdgeStatus,
    Register,
    RegisterAck,
    StepRequest,
)
from protocol.wire import (
    ErrorCode,
    ProtocolError,
)
from runtime.stats import fmt

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger("heform.edge")

PoolKind = Literal["thread", "process"]

DEFAULT_EDGE_ID: Final[str] = "edge-1"
DEFAULT_WORKERS: Final[int] = 2
DEFAULT_CACHE_SIZE: Final[int] = 256
DEFAULT_STATUS_PERIOD_S: Final[float] = 1.0
# Beyond this many waiting tasks the edge refuses new ones instead of growing without bound.
MAX_QUEUE: Final[int] = 4096
# Shutdown: how long in-flight and queued work may take before the rest is refused.
DEFAULT_DRAIN_S: Final[float] = 5.0
# Log a one-line load summary this often (seconds).
SUMMARY_PERIOD_S: Final[float] = 10.0


@dataclass(frozen=True)
class EdgeConfig:
    """Settings of one edge daemon."""

    fleet: str = DEFAULT_FLEET
    edge_id: str = DEFAULT_EDGE_ID
    workers: int = DEFAULT_WORKERS
    cache_size: int = DEFAULT_CACHE_SIZE
    pool: PoolKind = "thread"
    status_period_s: float = DEFAULT_STATUS_PERIOD_S
    drain_s: float = DEFAULT_DRAIN_S
    metrics_out: Path | None = None
    #: the reply-signing key (PKCS#8 PEM, 0600; made with PATH.pub if missing); None: a fresh
    #: key for this run only, whose public half is logged for agents to pin
    signing_key: Path | None = None
    #: per-agent request budget: this many a second, bursts of rate_burst; 0 turns it off
    rate_per_s: float = DEFAULT_RATE_PER_S
    rate_burst: int = DEFAULT_RATE_BURST


class EdgeDaemon:
    """Subscribers, dispatcher threads, publishers, liveliness token and status of one edge."""

    def __init__(
        self, session: zenoh.Session, config: EdgeConfig, *, signer: EdgeSigner | None = None
    ) -> None:
        K.validate_fleet(config.fleet)
        K.validate_edge_id(config.edge_id)
        if config.workers < 1:
            raise ValueError(f"workers must be >= 1, got {config.workers}")
        self.session = session
        self.config = config
        if signer is None:
            signer = (
                EdgeSigner.generate()
                if config.signing_key is None
                else load_or_create_signing_key(config.signing_key)
            )
        self.signer = signer
        self.cache: RegistrationCache[Registration] = RegistrationCache(config.cache_size)
        self.metrics = EdgeMetrics()
        # Per-agent budget, checked at intake before anything else (edge_server/limits.py).
        self.limiter: AgentRateLimiter | None = None
        if config.rate_per_s > 0:
            self.limiter = AgentRateLimiter(config.rate_per_s, config.rate_burst)
        self._queue: queue.Queue[Task | None] = queue.Queue()
        self._accepting = threading.Event()
        self._stopped = threading.Event()
        self.replies = Replies(session, config.fleet, self.signer)
        self._threads: list[threading.Thread] = []
        self._workers: list[InlineWorker | ProcessWorker] = []
        self._subscribers: list[Any] = []
        self._token: Any = None
        self._started = time.monotonic()
        self._in_flight = 0
        self._in_flight_lock = threading.Lock()
        # Which agents this replica serves when several edges share the fleet (replicas.py).
        self.replicas: ReplicaSet | None = None
        # Agent ids that ever registered here (at most 65536 ints): an id never seen gets
        # UNKNOWN_AGENT, a known id whose key set is gone (evicted, replaced) UNKNOWN_KEY_SET.
        self._known_agents: set[int] = set()
        self._known_lock = threading.Lock()
        # The last step that arrived from each agent (intake order, seq): it supersedes a
        # queued earlier step of a lower seq. Seqs only grow (they start at the clock), so a
        # replayed old step never supersedes the agent's own; the same seq is a re-send.
        self._latest_step: dict[int, tuple[int, int | None]] = {}
        self._arrivals = 0

    # -- lifecycle -----------------------------------------------------------------------
    def __enter__(self) -> EdgeDaemon:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def public_key(self) -> bytes:
        """The raw Ed25519 key agents pin to trust this edge's replies."""
        return self.signer.public_key

    def start(self) -> None:
        """Workers first, then intake, then the liveliness token (ready means ready)."""
        cfg = self.config
        # Compile or load the ×_C kernels now: the first agent's first step should not pay.
        kernels.warm_up()
        for i in range(cfg.workers):
            worker: InlineWorker | ProcessWorker = (
                ProcessWorker(cfg.edge_id, cfg.cache_size)
                if cfg.pool == "process"
                else InlineWorker(cfg.edge_id)
            )
            self._workers.append(worker)
            t = threading.Thread(target=self._dispatch, args=(worker,), name=f"edge-w{i}")
            t.start()
            self._threads.append(t)
        self.replicas = ReplicaSet(
            self.session,
            cfg.fleet,
            cfg.edge_id,
            reply_error=self._reply_error,
            requeue=lambda kind, agent_id, data: self._queue.put(Task(kind, agent_id, data)),
        )
        self.replicas.start()  # knows the other replicas before the first request
        self._accepting.set()
        self._subscribers = [
            self.session.declare_subscriber(K.register_pattern(cfg.fleet), self._on_register),
            self.session.declare_subscriber(K.step_pattern(cfg.fleet), self._on_step),
        ]
        self._token = self.session.liveliness().declare_token(
            K.edge_alive_key(cfg.fleet, cfg.edge_id)
        )
        status = threading.Thread(target=self._status_loop, name="edge-status", daemon=True)
        status.start()
        log.info(
            "edge %s serving fleet %r: %d %s worker(s), cache %d key sets; replies signed by %s",
            cfg.edge_id,
            cfg.fleet,
            cfg.workers,
            cfg.pool,
            cfg.cache_size,
            format_public_key(self.signer.public_key),
        )

    def stop(self) -> None:
        """Stop intake, drain queued work for up to drain_s, refuse the rest, release all."""
        if self._stopped.is_set():
            return
        self._accepting.clear()
        for sub in self._subscribers:
            with contextlib.suppress(Exception):
                sub.undeclare()
        if self.replicas is not None:
            self.replicas.close()
        deadline = time.monotonic() + self.config.drain_s
        while (self._queue.qsize() or self._busy()) and time.monotonic() < deadline:
            time.sleep(0.01)  # bounded drain: the workers are finishing real work
        self._stopped.set()
        refused = 0
        while True:
            try:
                task = self._queue.get_nowait()
            except queue.Empty:
                break
            if task is not None:
                refused += 1
                self._reply_error(
                    task.agent_id,
                    ProtocolError(ErrorCode.INTERNAL, "edge shutting down", seq=task.seq),
                    key_set_id=peek_key_set_id(task.payload),
                )
        for _ in self._threads:
            self._queue.put(None)
        for t in self._threads:
            t.join(timeout=self.config.drain_s)
        for w in self._workers:
            w.close()
        self.publish_status()
        if self._token is not None:
            with contextlib.suppress(Exception):
                self._token.undeclare()
        self.replies.close()
        summary = self.metrics.summary()
        if self.replicas is not None:
            summary["replicas"] = self.replicas.summary()
        log.info("edge %s stopped (%d queued refused): %s", self.config.edge_id, refused, summary)
        if self.config.metrics_out is not None:
            self.config.metrics_out.write_text(json.dumps(summary, indent=1, sort_keys=True))

    def _busy(self) -> bool:
        with self._in_flight_lock:
            return self._in_flight > 0

    # -- intake (zenoh callback threads: copy and hand off, nothing else) -----------------------
    def _enqueue(self, kind: Literal["register", "step"], sample: zenoh.Sample) -> None:
        if not self._accepting.is_set():
            return
        try:
            agent_id = K.parse_agent_key(str(sample.key_expr), self.config.fleet).agent_id
        except ProtocolError as exc:
            log.warning("ignoring sample on %s: %s", sample.key_expr, exc.message)
            return
        if self.limiter is not None and not self.limiter.allow(agent_id):
            with self.metrics.lock:  # dropped before the copy: a flood costs O(1) each
                self.metrics.rate_limited += 1
            return
        payload = sample.payload.to_bytes()
        if self.replicas is not None and not self.replicas.admit(kind, agent_id, payload):
            return  # another replica's agent, or ours but not settled yet
        task = Task(kind, agent_id, payload)
        if kind == "step":
            task.seq = peek_seq(payload)
            with self._known_lock:
                self._arrivals += 1
                task.arrival = self._arrivals
                if agent_id in self._known_agents:  # strangers' ids do not grow the map
                    self._latest_step[agent_id] = (task.arrival, task.seq)
        depth = self._queue.qsize()
        if depth >= MAX_QUEUE:
            self._reply_error(
                agent_id,
                ProtocolError(ErrorCode.INTERNAL, "edge overloaded", seq=task.seq),
                key_set_id=peek_key_set_id(payload),
            )
            return
        self._queue.put(task)
        with self.metrics.lock:
            self.metrics.queue_depth_max = max(self.metrics.queue_depth_max, depth + 1)

    def _on_register(self, sample: zenoh.Sample) -> None:
        self._enqueue("register", sample)

    def _on_step(self, sample: zenoh.Sample) -> None:
        self._enqueue("step", sample)

    # -- dispatch --------------------------------------------------------------------------
    def _dispatch(self, worker: InlineWorker | ProcessWorker) -> None:
        while True:
            task = None  # let go of the last payload (up to 64 MiB) while waiting for the next
            task = self._queue.get()
            if task is None:
                return
            if self._stopped.is_set():
                self._reply_error(
                    task.agent_id,
                    ProtocolError(ErrorCode.INTERNAL, "edge shutting down", seq=task.seq),
                    key_set_id=peek_key_set_id(task.payload),
                )
                continue
            if self.replicas is not None and not self.replicas.serving(
                task.kind, task.agent_id, task.payload
            ):
                continue  # ownership moved while queued: the new owner answers
            if self._superseded(task):
                continue
            with self._in_flight_lock:
                self._in_flight += 1
            try:
                if task.kind == "register":
                    self._handle_register(task)
                else:
                    self._handle_step(task, worker)
            except ProtocolError as exc:
                self._reply_error(task.agent_id, exc, key_set_id=peek_key_set_id(task.payload))
            except Exception as exc:
                log.exception("internal error serving agent %d", task.agent_id)
                self._reply_error(task.agent_id, exc, key_set_id=peek_key_set_id(task.payload))
            finally:
                with self._in_flight_lock:
                    self._in_flight -= 1

    def _superseded(self, task: Task) -> bool:
        """A step whose agent sent a newer one (higher seq) since: answer STALE_SEQ, skip it.

        The agent has moved on (it waits for one step at a time and gives up on the old one at
        its deadline), so under overload the edge serves every agent's newest step instead of
        working through a backlog nobody waits for.
        """
        if task.kind != "step":
            return False
        with self._known_lock:
            arrival, newest = self._latest_step.get(task.agent_id, (0, None))
        if arrival <= task.arrival or newest is None or task.seq is None or newest <= task.seq:
            return False
        with self.metrics.lock:
            self.metrics.superseded += 1
        self._reply_error(
            task.agent_id,
            ProtocolError(
                ErrorCode.STALE_SEQ,
                f"seq {task.seq} superseded by the newer seq {newest} before it was served",
                seq=task.seq,
                agent_id=task.agent_id,
            ),
            level=logging.DEBUG,  # routine under overload: counted in the metrics instead
            key_set_id=peek_key_set_id(task.payload),
        )
        return True

    def _handle_register(self, task: Task) -> None:
        reg = decode(task.payload, Register)
        if reg.agent_id != task.agent_id:
            raise ProtocolError(
                ErrorCode.MALFORMED,
                f"register for agent {reg.agent_id} published on agent {task.agent_id}'s key",
                agent_id=task.agent_id,
            )
        key = (reg.agent_id, reg.key_set_id)
        old = self.cache.get(key)
        edges = {e.edge: e.estimating for e in reg.edges}
        # The same key set again replaces the edges and their estimating flags (the key set id
        # covers only the keys): an agent whose graph changed goes on with its key set.
        record = Registration(
            agent_id=reg.agent_id,
            key_set_id=reg.key_set_id,
            param_set=reg.param_set,
            edges=edges,
            raw=task.payload,
            keys=eval_keys_from_wire(reg.eval_keys, reg.param_set) if old is None else old.keys,
        )
        new = self.cache.put(key, record)
        with self._known_lock:
            self._known_agents.add(reg.agent_id)
        dropped = self.cache.discard_agent(reg.agent_id, keep=key)
        with self.metrics.lock:
            self.metrics.registrations += 1
        log.info(
            "agent %d registered key set %s… (%s, %d edges%s%s)",
            reg.agent_id,
            reg.key_set_id[:12],
            reg.param_set,
            len(reg.edges),
            "" if new else ", again" if old is None or old.edges == edges else ", new edges",
            f", replacing {dropped} old key set(s)" if dropped else "",
        )
        ack = RegisterAck(
            agent_id=reg.agent_id, key_set_id=reg.key_set_id, edge_id=self.config.edge_id
        )
        self._publish_reply(
            K.register_ack_key(self.config.fleet, reg.agent_id),
            encode(ack),
            "register_ack",
            reg.agent_id,
            reg.key_set_id,
            None,
        )

    def _handle_step(self, task: Task, worker: InlineWorker | ProcessWorker) -> None:
        depth = self._queue.qsize()
        # Entries are checked against q while converting to ciphertexts (in the worker).
        req = decode(task.payload, StepRequest, check_entries=False)
        if req.agent_id != task.agent_id:
            raise ProtocolError(
                ErrorCode.MALFORMED,
                f"step for agent {req.agent_id} published on agent {task.agent_id}'s key",
                seq=req.seq,
                agent_id=task.agent_id,
            )
        key = (req.agent_id, req.key_set_id)
        reg = self.cache.get(key)
        if reg is None:
            if req.agent_id not in self._known_agents:
                raise ProtocolError(
                    ErrorCode.UNKNOWN_AGENT,
                    f"agent {req.agent_id} has never registered with this edge: register",
                    seq=req.seq,
                    agent_id=req.agent_id,
                )
            raise ProtocolError(
                ErrorCode.UNKNOWN_KEY_SET,
                f"key set {req.key_set_id[:12]}… is not cached here: register again",
                seq=req.seq,
                agent_id=req.agent_id,
            )
        check_step_against(req, reg.edges, reg.param_set)
        verdict = self.cache.check_seq(key, req.seq)
        if verdict == "duplicate":
            raise ProtocolError(
                ErrorCode.DUPLICATE_SEQ,
                f"seq {req.seq} already answered",
                seq=req.seq,
                agent_id=req.agent_id,
            )
        if verdict == "stale":
            raise ProtocolError(
                ErrorCode.STALE_SEQ,
                f"seq {req.seq} is older than the newest answered",
                seq=req.seq,
                agent_id=req.agent_id,
            )
        if verdict == "unknown":  # evicted between get and check: same answer as a miss
            raise ProtocolError(
                ErrorCode.UNKNOWN_KEY_SET, "key set evicted: register again", seq=req.seq
            )
        # The seq is reserved now; only a result sent consumes it (cache.py). A refusal from
        # here on (OUT_OF_RANGE, INTERNAL) releases it, so a valid retry at it is served.
        try:
            data = worker.step(reg, req, task.payload)
            self._publish_reply(
                K.result_key(self.config.fleet, req.agent_id),
                data,
                "result",
                req.agent_id,
                req.key_set_id,
                req.seq,
            )
        except BaseException:
            self.cache.release(key, req.seq)
            raise
        self.cache.commit(key, req.seq)
        service_ms = 1000.0 * (time.perf_counter() - task.received)
        eval_ms = _eval_ms(data)
        with self.metrics.lock:
            self.metrics.served += 1
            self.metrics.eval_ms.append(eval_ms)
            self.metrics.service_ms.append(service_ms)
        log.debug(
            "agent %d seq %d: eval %.2f ms, in edge %.2f ms, queue depth %d",
            req.agent_id,
            req.seq,
            eval_ms,
            service_ms,
            depth,
        )

    # -- output ------------------------------------------------------------------------------
    def _publish_reply(
        self,
        key: str,
        data: bytes,
        msg_type: ReplyType,
        agent_id: int,
        key_set_id: str | None,
        seq: int | None,
    ) -> None:
        self.replies.reply(key, data, msg_type, agent_id, key_set_id, seq)

    def _reply_error(
        self,
        agent_id: int,
        exc: BaseException,
        level: int = logging.INFO,
        *,
        key_set_id: str | None = None,
    ) -> None:
        """Send the typed, signed ErrorMessage for a refused request (never raises)."""
        code = self.replies.error(agent_id, exc, level, key_set_id=key_set_id)
        self.metrics.error(code)

    # -- status --------------------------------------------------------------------------------
    def status(self) -> EdgeStatus:
        """The current EdgeStatus."""
        return EdgeStatus(
            edge_id=self.config.edge_id,
            uptime_s=time.monotonic() - self._started,
            agents_cached=len(self.cache.agents()),
            cache_capacity=self.config.cache_size,
            queue_depth=self._queue.qsize(),
            served=self.metrics.served,
            errors=self.metrics.error_total,
            workers=self.config.workers,
        )

    def publish_status(self) -> None:
        """Publish one EdgeStatus (best effort: status is advisory)."""
        try:
            key = K.edge_status_key(self.config.fleet, self.config.edge_id)
            self.replies.publish(key, encode(self.status()))
        except Exception as exc:
            log.debug("status not published: %s", exc)

    def _status_loop(self) -> None:
        last_summary = time.monotonic()
        while not self._stopped.wait(self.config.status_period_s):
            self.publish_status()
            if time.monotonic() - last_summary >= SUMMARY_PERIOD_S:
                last_summary = time.monotonic()
                s = self.metrics.summary()
                log.info(
                    "served %d, errors %s, eval p50/p99 %s/%s ms, max queue depth %d",
                    s["served"],
                    s["errors"] or 0,
                    fmt(s["eval_ms_p50"]),
                    fmt(s["eval_ms_p99"]),
                    s["queue_depth_max"],
                )


def _eval_ms(result_bytes: bytes) -> float:
    """eval_ms of an encoded StepResult without decoding its ciphertexts."""
    import msgpack

    try:
        return float(msgpack.unpackb(result_bytes, raw=False)["eval_ms"])
    except Exception:
        return float("nan")


def run_edge(
    session: zenoh.Session,
    config: EdgeConfig,
    stop: threading.Event,
    on_ready: Callable[[EdgeDaemon], None] | None = None,
    *,
    signer: EdgeSigner | None = None,
) -> EdgeDaemon:
    """Start an edge on ``session``, serve until ``stop`` is set, then shut it down."""
    daemon = EdgeDaemon(session, config, signer=signer)
    daemon.start()
    try:
        if on_ready is not None:
            on_ready(daemon)
        stop.wait()
    finally:
        daemon.stop()
    return daemon

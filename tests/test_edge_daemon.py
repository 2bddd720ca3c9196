"""The edge daemon as a real process behind a real router (loopback, random ports).

The test side plays the agent with EncryptedAgent: it holds the key, so it can check that
what the edge returns decrypts to exactly what the in-process evaluator gives.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from agent_client.config import AgentConfig
from agent_client.daemon import AgentDaemon
from agent_client.edge_client import EdgeClient
from agent_client.encrypted import EncryptedAgent
from edge_server.signing import create_signing_key, load_signing_key
from heform.supervisor import wait_for
from protocol import keys as K
from protocol.auth import EdgeSigner
from protocol.codec import decode, encode
from protocol.control.scenario import paper_scenario
from protocol.convert import (
    eval_keys_to_wire,
    inputs_to_wire,
    outputs_from_wire,
    outputs_to_wire,
)
from protocol.crypto.params import get_preset
from protocol.crypto.rng import CryptoRng
from protocol.evaluate import evaluate_step
from protocol.messages import (
    EdgeSpec,
    EdgeStatus,
    ErrorCode,
    ErrorMessage,
    Register,
    StepRequest,
    StepResult,
    key_set_id,
)
from sim.runner import make_world

PY = [sys.executable, "-m", "heform"]
FLEET = "test"
READY_S = 30.0
REPLY_S = 10.0


def start(argv: list[str], log: Path) -> subprocess.Popen[bytes]:
    """A heform child process with its output in ``log``."""
    with open(log, "wb") as fh:
        return subprocess.Popen([*PY, *argv], stdout=fh, stderr=subprocess.STDOUT)


def stop(proc: subprocess.Popen[bytes], timeout: float = 15.0) -> int:
    """SIGTERM and wait; the exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            raise
    return int(proc.returncode)


def edge_alive(session: zenoh.Session, edge_id: str, fleet: str) -> bool:
    """Whether the edge's liveliness token is visible."""
    replies = session.liveliness().get(K.edge_alive_key(fleet, edge_id), timeout=1.0)
    return any(r.ok is not None for r in replies)


def edge_signer(path: Path) -> EdgeSigner:
    """The reply-signing key at ``path`` (made on first use): what agents of a test trust."""
    return load_signing_key(path) if path.exists() else create_signing_key(path)


def start_edge(
    router: str, session: zenoh.Session, tmp: Path, edge_id: str, *extra: str, fleet: str = FLEET
) -> subprocess.Popen[bytes]:
    """An edge process (signing with :func:`edge_signer`'s key), once its token is visible."""
    key = tmp / "edge-signing.key"
    edge_signer(key)
    argv = ["edge", "--connect", router, "--fleet", fleet, "--edge-id", edge_id,
            "--signing-key", str(key), *extra]  # fmt: skip
    proc = start([*argv, "--status-period", "0.2"], tmp / f"{edge_id}.log")
    wait_for(
        lambda: edge_alive(session, edge_id, fleet),
        READY_S,
        f"edge {edge_id}",
        alive=lambda: proc.poll() is None,
    )
    return proc


@pytest.fixture(scope="module")
def edge(
    router: str, session: zenoh.Session, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[subprocess.Popen[bytes]]:
    """One edge process for the module."""
    proc = start_edge(router, session, tmp_path_factory.mktemp("edge"), "edge-a")
    yield proc
    assert stop(proc) == 0


class HandAgent:
    """An agent done by hand: key, one measurement, raw requests."""

    def __init__(
        self,
        session: zenoh.Session,
        agent_id: int = 0,
        seed: int = 1,
        fleet: str = FLEET,
        preset: str = "paper",
    ) -> None:
        scenario = paper_scenario()
        self.law = scenario.agent_law(agent_id)
        self.agent = EncryptedAgent(self.law, get_preset(preset), rng=CryptoRng.from_seed(seed))
        self.measurement = make_world(scenario).measure()[agent_id]
        self.client = EdgeClient(session, fleet, agent_id)
        self.keys = eval_keys_to_wire(self.agent.eval_keys)
        self.ksid = key_set_id(self.keys)
        self.agent_id = agent_id
        self.session = session

    def register_payload(self) -> bytes:
        return encode(
            Register(
                agent_id=self.agent_id,
                param_set=self.agent.params.name,
                key_set_id=self.ksid,
                eval_keys=self.keys,
                edges=tuple(
                    EdgeSpec(edge=e.label, estimating=e.estimating) for e in self.law.edges
                ),
            )
        )

    def register(self) -> None:
        self.client.register(self.register_payload(), self.ksid, timeout_s=REPLY_S)

    def step_payload(self, seq: int, ksid: str | None = None) -> tuple[bytes, object, object]:
        inputs, private = self.agent.prepare(self.measurement)
        req = StepRequest(
            agent_id=self.agent_id,
            key_set_id=ksid or self.ksid,
            seq=seq,
            edges=inputs_to_wire(inputs),
        )
        return encode(req), inputs, private

    def request(self, payload: bytes, seq: int) -> StepResult | ErrorMessage | None:
        return self.client.request(payload, seq, until=time.monotonic() + REPLY_S)

    def close(self) -> None:
        self.client.close()


@pytest.fixture
def agent(session: zenoh.Session, edge: subprocess.Popen[bytes]) -> Iterator[HandAgent]:
    a = HandAgent(session)
    a.register()
    yield a
    a.close()


def test_registered_step_decrypts_to_the_in_process_result(agent: HandAgent) -> None:
    payload, inputs, private = agent.step_payload(seq=1)
    reply = agent.request(payload, 1)
    assert isinstance(reply, StepResult), reply
    assert reply.edge_id == "edge-a" and reply.seq == 1 and reply.eval_ms > 0
    u_edge = agent.agent.finish(outputs_from_wire(reply.edges, "paper"), private)
    assert agent.agent.decrypt_errors == 0
    # The edge is deterministic: the same ciphertexts evaluated here give the same bytes.
    local = outputs_to_wire(evaluate_step(agent.agent.ctx, agent.agent.eval_keys, inputs))
    assert [o.model_dump() for o in reply.edges] == [o.model_dump() for o in local]
    u_plain = agent.law.command(agent.measurement, dict.fromkeys(agent.law.estimating_edges, 0.0))
    np.testing.assert_allclose(u_edge, u_plain, atol=1e-3)  # quantisation, not noise


def test_unknown_key_set_is_refused(agent: HandAgent) -> None:
    payload, _, _ = agent.step_payload(seq=5, ksid="ab" * 32)
    reply = agent.request(payload, 5)
    assert isinstance(reply, ErrorMessage)
    assert reply.code == ErrorCode.UNKNOWN_KEY_SET and reply.seq == 5


def test_never_registered_agent_is_unknown(
    session: zenoh.Session, edge: subprocess.Popen[bytes]
) -> None:
    stranger = HandAgent(session, agent_id=2, seed=11)
    try:
        payload, _, _ = stranger.step_payload(seq=1)
        reply = stranger.request(payload, 1)
    finally:
        stranger.close()
    assert isinstance(reply, ErrorMessage)
    assert reply.code == ErrorCode.UNKNOWN_AGENT and reply.seq == 1


def test_duplicate_and_stale_seq(agent: HandAgent) -> None:
    payload, _, _ = agent.step_payload(seq=100)
    assert isinstance(agent.request(payload, 100), StepResult)
    again = agent.request(payload, 100)
    assert isinstance(again, ErrorMessage) and again.code == ErrorCode.DUPLICATE_SEQ
    older, _, _ = agent.step_payload(seq=99)
    stale = agent.request(older, 99)
    assert isinstance(stale, ErrorMessage) and stale.code == ErrorCode.STALE_SEQ
    newer, _, _ = agent.step_payload(seq=101)
    assert isinstance(agent.request(newer, 101), StepResult)


def test_a_backlog_is_superseded_by_each_agents_newest_step(
    router: str, session: zenoh.Session, tmp_path: Path
) -> None:
    # Six steps at once to a one-worker edge: the newest is computed, queued older ones are
    # answered STALE_SEQ (superseded), every seq gets exactly one reply.
    fleet = "backlog"
    proc = start_edge(router, session, tmp_path, "edge-b", "--workers", "1", fleet=fleet)
    hand = HandAgent(session, fleet=fleet)  # 175 kB steps: the burst fits the socket buffers
    replies: dict[int, list[object]] = {}
    lock = threading.Condition()

    def on_reply(kind: type) -> object:
        def cb(sample: zenoh.Sample) -> None:
            msg = decode(sample.payload.to_bytes(), kind)
            with lock:
                replies.setdefault(msg.seq, []).append(msg)
                lock.notify_all()

        return cb

    subs = [
        session.declare_subscriber(K.result_key(fleet, 0), on_reply(StepResult)),
        session.declare_subscriber(K.error_key(fleet, 0), on_reply(ErrorMessage)),
    ]
    try:
        hand.register()
        # one step first: the edge has settled (replicas.py) and the worker is warm
        assert isinstance(hand.request(hand.step_payload(seq=999)[0], 999), StepResult)
        seqs = list(range(1000, 1006))
        payloads = [hand.step_payload(seq=s)[0] for s in seqs]
        pub = session.declare_publisher(K.step_key(fleet, 0))
        # Paused, the edge cannot start on the first before the rest arrive: they all queue.
        proc.send_signal(signal.SIGSTOP)
        try:
            for p in payloads:
                pub.put(p)
            time.sleep(0.2)  # let the router hand them on (the edge is stopped: nothing runs)
        finally:
            proc.send_signal(signal.SIGCONT)
        with lock:
            ok = lock.wait_for(lambda: all(s in replies for s in seqs), timeout=REPLY_S)
        pub.undeclare()
    finally:
        for s in subs:
            s.undeclare()
        hand.close()
        assert stop(proc) == 0
    assert ok, replies
    assert all(len(replies[s]) == 1 for s in seqs), replies
    kinds = {s: replies[s][0] for s in seqs}
    assert isinstance(kinds[seqs[-1]], StepResult)  # the newest is always computed
    stale = [m for m in kinds.values() if isinstance(m, ErrorMessage)]
    # How many were taken up before the rest arrived depends on the host; some always queue.
    assert stale, kinds
    assert all(m.code == ErrorCode.STALE_SEQ and "superseded" in m.message for m in stale)


def test_malformed_messages_get_typed_errors_and_the_edge_still_serves(
    agent: HandAgent, session: zenoh.Session
) -> None:
    errors: list[ErrorMessage] = []
    got = threading.Event()

    def on_error(sample: zenoh.Sample) -> None:
        errors.append(decode(sample.payload.to_bytes(), ErrorMessage))
        got.set()

    sub = session.declare_subscriber(K.error_key(FLEET, 0), on_error)
    try:
        session.put(K.step_key(FLEET, 0), b"\xc1 definitely not msgpack")
        assert got.wait(REPLY_S)
        assert errors[0].code == ErrorCode.MALFORMED and errors[0].seq is None
        got.clear()
        # A step claiming another agent than its key is refused (the key is the identity).
        payload, _, _ = agent.step_payload(seq=200)
        sub1 = session.declare_subscriber(K.error_key(FLEET, 1), on_error)
        try:
            session.put(K.step_key(FLEET, 1), payload)
            assert got.wait(REPLY_S)
        finally:
            sub1.undeclare()
        assert any(e.code == ErrorCode.MALFORMED and e.agent_id == 1 for e in errors)
    finally:
        sub.undeclare()
    payload, _, _ = agent.step_payload(seq=300)
    assert isinstance(agent.request(payload, 300), StepResult)


def test_status_is_published(session: zenoh.Session, edge: subprocess.Popen[bytes]) -> None:
    seen: list[EdgeStatus] = []
    got = threading.Event()

    def on_status(sample: zenoh.Sample) -> None:
        seen.append(decode(sample.payload.to_bytes(), EdgeStatus))
        got.set()

    sub = session.declare_subscriber(K.edge_status_key(FLEET, "edge-a"), on_status)
    try:
        assert got.wait(REPLY_S)
    finally:
        sub.undeclare()
    assert seen[0].edge_id == "edge-a" and seen[0].workers >= 1


def test_edge_restart_agent_reregisters_and_continues(
    router: str, session: zenoh.Session, tmp_path: Path
) -> None:
    """An edge that loses its cache costs the agent one re-registration, nothing else."""
    fleet = "restart"
    fleet_edge = start_edge(router, session, tmp_path, "edge-r", fleet=fleet)
    daemon = None
    try:
        stop_event = threading.Event()
        trust = (edge_signer(tmp_path / "edge-signing.key").public_key,)
        config = AgentConfig(
            agent_id=2, fleet=fleet, lockstep=True, deadline_ms=10_000, trusted_edge_keys=trust
        )
        daemon = AgentDaemon(session, config, stop=stop_event)
        daemon.register()
        m = make_world(daemon.scenario).measure()[2]
        first = daemon.step(0, m, time.perf_counter())
        assert first.status == "ok" and not first.missed
        assert stop(fleet_edge) == 0  # SIGTERM: drains and exits cleanly
        fleet_edge = start_edge(router, session, tmp_path, "edge-r2", fleet=fleet)
        second = daemon.step(1, m, time.perf_counter())
        assert second.status == "ok" and not second.missed
        assert daemon.metrics.registrations >= 2
        assert daemon.agent.decrypt_errors == 0
    finally:
        if daemon is not None:
            daemon.close()
        assert stop(fleet_edge) == 0


def test_process_pool_serves_correct_results(
    router: str, session: zenoh.Session, tmp_path: Path
) -> None:
    proc = start_edge(
        router, session, tmp_path, "edge-p", "--pool", "process", "--workers", "1", fleet="pool"
    )
    client = None
    try:
        client = HandAgent(session, agent_id=1, seed=7, fleet="pool")
        client.register()
        for seq in (1, 2):
            payload, _, private = client.step_payload(seq=seq)
            reply = client.request(payload, seq)
            assert isinstance(reply, StepResult), reply
            client.agent.finish(outputs_from_wire(reply.edges, "paper"), private)
        assert client.agent.decrypt_errors == 0
    finally:
        if client is not None:
            client.close()
        assert stop(proc) == 0

"""The agent daemon: key file, key derivation, deadlines, the sim link and the process."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Final

import numpy as np
import pytest
import zenoh

from agent_client.config import AgentConfig, agent_rng, auto_pool_capacity
from agent_client.daemon import AgentDaemon, run_agent
from agent_client.encrypted import EncryptedAgent
from agent_client.keyfile import (
    KeyFileError,
    KeyThenFreshRng,
    load_or_create,
    read_seed,
)
from agent_client.sim_link import SimLink
from agent_client.trust import write_trust_file
from edge_server.signing import create_signing_key
from heform.inprocess import EncryptedController
from heform.supervisor import wait_for
from protocol import keys as K
from protocol import sim_messages as S
from protocol.auth import EdgeSigner, format_public_key
from protocol.codec import decode, encode
from protocol.control.scenario import paper_scenario
from protocol.convert import eval_keys_to_wire
from protocol.crypto.params import get_preset
from protocol.crypto.rng import CryptoRng
from protocol.messages import (
    ErrorMessage,
    Register,
    RegisterAck,
    StepResult,
    key_set_id,
)
from sim.runner import make_world

PY = [sys.executable, "-m", "heform"]
READY_S = 30.0


# -- key file ------------------------------------------------------------------------------------


def test_key_file_is_created_0600_and_read_back(tmp_path: Path) -> None:
    path = tmp_path / "agent0.key"
    seed = load_or_create(path, agent_id=0, param_set="paper")
    assert path.stat().st_mode & 0o777 == 0o600
    assert load_or_create(path, agent_id=0, param_set="paper") == seed
    assert len(seed) == 32


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o660])
def test_key_file_with_loose_permissions_is_refused(tmp_path: Path, mode: int) -> None:
    path = tmp_path / "agent0.key"
    load_or_create(path, agent_id=0, param_set="paper")
    os.chmod(path, mode)
    with pytest.raises(KeyFileError, match="permissions"):
        read_seed(path, agent_id=0, param_set="paper")


def test_key_file_for_another_agent_or_set_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "k"
    load_or_create(path, agent_id=0, param_set="paper")
    with pytest.raises(KeyFileError, match="belongs to agent 0"):
        read_seed(path, agent_id=1, param_set="paper")
    with pytest.raises(KeyFileError):
        read_seed(path, agent_id=0, param_set="paper-N30")


def test_same_key_file_same_key_set_but_fresh_encryption_randomness(tmp_path: Path) -> None:
    seed = load_or_create(tmp_path / "k", agent_id=0, param_set="paper")
    law = paper_scenario().agent_law(0)
    ids, inputs = [], []
    m = make_world(paper_scenario()).measure()[0]
    for _ in range(2):
        rng = KeyThenFreshRng(seed)
        a = EncryptedAgent(law, get_preset("paper"), rng=rng)
        rng.refresh()
        ids.append(key_set_id(eval_keys_to_wire(a.eval_keys)))
        inputs.append(a.prepare(m)[0][0].e.data.tobytes())
    assert ids[0] == ids[1]  # a restarted agent keeps its registration valid
    assert inputs[0] != inputs[1]  # but never reuses encryption randomness


def test_insecure_key_seed_agents_match_the_in_process_controller() -> None:
    """--insecure-key-seed S gives agent i exactly the key heform simulate gives it with S."""
    scenario = paper_scenario()
    ctrl = EncryptedController(scenario, "paper", key_seed=5)
    for i in range(3):
        a = EncryptedAgent(scenario.agent_law(i), get_preset("paper"),
                           rng=agent_rng(i, insecure_key_seed=5, key_seed=None))  # fmt: skip
        ours = key_set_id(eval_keys_to_wire(a.eval_keys))
        theirs = key_set_id(eval_keys_to_wire(ctrl.agents[i].eval_keys))
        assert ours == theirs


def test_default_keys_come_from_the_os_not_from_the_world_seed() -> None:
    """Without --insecure-key-seed, two agents on the same world seed get different keys, and
    neither is the key any small public seed would give."""
    scenario = paper_scenario()
    law, params = scenario.agent_law(1), get_preset("paper")

    def ksid(rng: CryptoRng) -> str:
        a = EncryptedAgent(law, params, rng=rng, estimator=scenario.estimator)
        return key_set_id(eval_keys_to_wire(a.eval_keys))

    default = [ksid(agent_rng(1, insecure_key_seed=None, key_seed=None)) for _ in range(2)]
    assert default[0] != default[1]
    seeded = {ksid(agent_rng(1, insecure_key_seed=s, key_seed=None)) for s in range(8)}
    assert len(seeded) == 8 and not seeded & set(default)
    # The daemon's config: the world seed is not a key seed.
    assert AgentConfig(trusted_edge_keys=TRUST, agent_id=1, seed=0).insecure_key_seed is None


# -- with a router -----------------------------------------------------------------------------


#: the fake edges' signing key; every agent of this module trusts it
SIGNER: Final = EdgeSigner.generate()
TRUST: Final = (SIGNER.public_key,)


def signed_put(
    session: zenoh.Session,
    key: str,
    msg: RegisterAck | StepResult | ErrorMessage,
    key_set_id: str | None,
    signer: EdgeSigner = SIGNER,
) -> None:
    """Publish an edge reply as the real edge does: with its Ed25519 signature attached."""
    data = encode(msg)
    fleet = key.split("/")[1]
    seq = getattr(msg, "seq", None)
    att = signer.attachment(fleet, msg.type, msg.agent_id or 0, key_set_id, seq, data)
    session.put(key, data, attachment=att)


class AckOnlyEdge:
    """A fake edge that acknowledges registrations and never answers a step."""

    def __init__(self, session: zenoh.Session, fleet: str) -> None:
        self.session = session
        self.fleet = fleet
        self.steps = 0
        self._subs = [
            session.declare_subscriber(f"heform/{fleet}/agent/*/register", self._on_register),
            session.declare_subscriber(f"heform/{fleet}/agent/*/step", self._on_step),
        ]

    def _on_register(self, sample: zenoh.Sample) -> None:
        reg = decode(sample.payload.to_bytes(), Register)
        ack = RegisterAck(agent_id=reg.agent_id, key_set_id=reg.key_set_id, edge_id="fake")
        signed_put(self.session, K.register_ack_key(self.fleet, reg.agent_id), ack, reg.key_set_id)

    def _on_step(self, _sample: zenoh.Sample) -> None:
        self.steps += 1

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


@pytest.mark.parametrize(("on_deadline", "expect_hold"), [("hold", True), ("stop", False)])
def test_missed_deadline_holds_or_stops(
    session: zenoh.Session, on_deadline: str, expect_hold: bool
) -> None:
    fleet = f"deadline-{on_deadline}"
    fake = AckOnlyEdge(session, fleet)
    cfg = AgentConfig(
        trusted_edge_keys=TRUST,
        agent_id=0,
        fleet=fleet,
        deadline_ms=150,
        on_deadline=on_deadline,
        seed=1,
    )
    daemon = AgentDaemon(session, cfg)
    try:
        daemon.register(timeout_s=10)
        daemon._last_u = np.array([0.25, -0.5])  # as if the previous step had commanded this
        m = make_world(daemon.scenario).measure()[0]
        t0 = time.perf_counter()
        out = daemon.step(7, m, t0)
        elapsed = time.perf_counter() - t0
    finally:
        daemon.close()
        fake.close()
    assert out.missed
    # hold re-sends the last velocity as a normal command; stop stands still this step
    assert out.status == ("ok" if expect_hold else "hold")
    assert elapsed >= 0.14  # it waited out the 150 ms deadline (a slow host only adds)
    expected = [0.25, -0.5] if expect_hold else [0.0, 0.0]
    assert out.u.tolist() == expected
    assert daemon.metrics.missed_deadlines == 1
    assert daemon.metrics.steps == 0  # the shadow did not advance either
    assert fake.steps >= 1


class LosesFirstCopyEdge(AckOnlyEdge):
    """Drops the first copy of every step; answers the second with DUPLICATE_SEQ, then the result.

    (The error first: what a busy edge says when the re-sent copy overtakes the original.)
    """

    def __init__(self, session: zenoh.Session, fleet: str) -> None:
        self.keys: dict[str, object] = {}
        self.copies: dict[int, int] = {}
        super().__init__(session, fleet)

    def _on_register(self, sample: zenoh.Sample) -> None:
        from protocol.convert import eval_keys_from_wire

        reg = decode(sample.payload.to_bytes(), Register)
        self.keys[reg.key_set_id] = (
            eval_keys_from_wire(reg.eval_keys, reg.param_set),
            reg.param_set,
        )
        super()._on_register(sample)

    def _on_step(self, sample: zenoh.Sample) -> None:
        from edge_server.workers import compute_result
        from protocol.messages import ErrorMessage, StepRequest
        from protocol.wire import ErrorCode

        req = decode(sample.payload.to_bytes(), StepRequest)
        self.copies[req.seq] = self.copies.get(req.seq, 0) + 1
        if self.copies[req.seq] != 2:
            return
        err = ErrorMessage(
            code=ErrorCode.DUPLICATE_SEQ, message="under way", seq=req.seq, agent_id=req.agent_id
        )
        signed_put(self.session, K.error_key(self.fleet, req.agent_id), err, req.key_set_id)
        keys, ps = self.keys[req.key_set_id]
        result = compute_result(req, keys, ps, "fake")  # type: ignore[arg-type]
        signed_put(self.session, K.result_key(self.fleet, req.agent_id), result, req.key_set_id)


def test_a_lost_step_is_sent_again_within_a_long_deadline(session: zenoh.Session) -> None:
    # Lockstep's 5 s deadline: a step lost on the way (a replica handover) is re-sent after
    # RESEND_AFTER_S of silence and answered, instead of costing the deadline.
    from agent_client.config import LOCKSTEP_DEADLINE_MS
    from agent_client.daemon import RESEND_AFTER_S

    fleet = "resend"
    fake = LosesFirstCopyEdge(session, fleet)
    cfg = AgentConfig(trusted_edge_keys=TRUST, agent_id=0, fleet=fleet, lockstep=True, seed=1)
    daemon = AgentDaemon(session, cfg)
    try:
        assert cfg.deadline_s == LOCKSTEP_DEADLINE_MS / 1000
        daemon.register(timeout_s=10)
        m = make_world(daemon.scenario).measure()[0]
        t0 = time.perf_counter()
        out = daemon.step(0, m, t0)
        elapsed = time.perf_counter() - t0
    finally:
        daemon.close()
        fake.close()
    assert not out.missed and out.status == "ok"
    assert elapsed >= RESEND_AFTER_S  # answered by the re-sent copy, not the lost first
    assert list(fake.copies.values()) == [2]  # one seq, sent twice, nothing else
    assert daemon.edge.box.resent == 1
    assert daemon.metrics.errors == {}  # the DUPLICATE_SEQ of the copy was not an error
    assert daemon.agent.decrypt_errors == 0


class AnsweringEdge(LosesFirstCopyEdge):
    """Answers every step at once (the real edge function, in the test process)."""

    def _on_step(self, sample: zenoh.Sample) -> None:
        from edge_server.workers import compute_result
        from protocol.messages import StepRequest

        req = decode(sample.payload.to_bytes(), StepRequest)
        self.steps += 1
        keys, ps = self.keys[req.key_set_id]
        result = compute_result(req, keys, ps, "fake")  # type: ignore[arg-type]
        signed_put(self.session, K.result_key(self.fleet, req.agent_id), result, req.key_set_id)


def _agent_tokens(session: zenoh.Session, fleet: str) -> list[str]:
    replies = session.liveliness().get(K.agent_alive_pattern(fleet), timeout=2.0)
    return sorted({str(r.ok.key_expr) for r in replies if r.ok is not None})


def test_warm_up_round_trips_change_nothing_and_precede_the_token(
    session: zenoh.Session,
) -> None:
    # Two seeded agents, one warmed up and one not: the warm-up's steps are answered and
    # dropped, so the first real step decrypts the same integers: the same command exactly.
    fleet = "warm"
    edge = AnsweringEdge(session, fleet)
    outs, daemons, still_open = [], [], []
    try:
        for rounds in (2, 0):
            # A generous deadline: a cold first step on a loaded host can take > 90 ms (the
            # very cost the warm-up removes), and this test compares commands, not timing.
            cfg = AgentConfig(
                trusted_edge_keys=TRUST,
                agent_id=0,
                fleet=fleet,
                seed=5,
                warm_up_rounds=rounds,
                deadline_ms=5000.0,
            )
            daemon = AgentDaemon(session, cfg)
            daemons.append(daemon)
            still_open.append(daemon)
            daemon.register(timeout_s=10)
            before = edge.steps
            times = daemon.warm_up()
            assert len(times) == rounds and all(t is not None and t > 0 for t in times)
            assert edge.steps - before == rounds
            assert daemon.metrics.steps == 0 and daemon.agent.steps == 0
            assert daemon.agent.mu_hat() == {k: 0.0 for k in daemon.agent.mu_hat()}
            assert _agent_tokens(session, fleet) == []  # not ready until announced
            daemon.announce_ready()
            wait_for(lambda: _agent_tokens(session, fleet) != [], 10, "agent token")
            assert _agent_tokens(session, fleet) == [K.agent_alive_key(fleet, 0)]
            m = make_world(daemon.scenario).measure()[0]
            outs.append(daemon.step(0, m, time.perf_counter()))
            still_open.remove(daemon)
            daemon.close()
            wait_for(lambda: _agent_tokens(session, fleet) == [], 10, "token gone")
    finally:
        for d in still_open:
            d.close()
        edge.close()
    assert [o.status for o in outs] == ["ok", "ok"]
    assert [o.missed for o in outs] == [False, False]
    assert outs[0].u.tolist() == outs[1].u.tolist()
    assert daemons[0].summary()["warm_up_ms"] == [
        round(t, 3) for t in daemons[0].metrics.warm_up_ms
    ]
    assert daemons[1].summary()["warm_up_ms"] == []


def test_the_cli_default_warm_up_is_the_agents() -> None:
    import agent_client.config as D
    from agent_client import cli as command

    assert (
        command.WARM_UP_ROUNDS
        == D.WARM_UP_ROUNDS
        == AgentConfig(trusted_edge_keys=TRUST, agent_id=0).warm_up_rounds
    )


def test_warm_up_steps_go_around_injected_faults(session: zenoh.Session) -> None:
    # --drop-rate models a lossy control loop; the warm-up must neither be lost to it (a 5 s
    # stall) nor count in its statistics.
    from agent_client.faults import FaultConfig, fault_stats

    fleet = "warm-faults"
    edge = AnsweringEdge(session, fleet)
    faults = FaultConfig(drop_rate=1.0, seed=0)
    cfg = AgentConfig(
        trusted_edge_keys=TRUST, agent_id=0, fleet=fleet, seed=2, deadline_ms=200.0, faults=faults
    )
    daemon = AgentDaemon(session, cfg)
    try:
        daemon.register(timeout_s=10)
        times = daemon.warm_up()
        stats = fault_stats(daemon.edge._step_pub)
        m = make_world(daemon.scenario).measure()[0]
        out = daemon.step(0, m, time.perf_counter())
    finally:
        daemon.close()
        edge.close()
    assert len(times) == 2 and None not in times
    assert stats is not None and stats["dropped"] == 0
    assert out.missed  # the real step is dropped, as asked
    after = fault_stats(daemon.edge._step_pub)
    assert after is not None and after["dropped"] == 1


def test_a_large_step_goes_through_shared_memory_and_arrives_whole(
    session: zenoh.Session,
) -> None:
    # N = 120 on the paper's modulus: 26 MB requests, put from the agent's own SHM pool; the
    # edge function decodes and answers them, so every byte arrived.
    fleet = "shm-n120"
    edge = AnsweringEdge(session, fleet)
    cfg = AgentConfig(
        trusted_edge_keys=TRUST,
        agent_id=0,
        fleet=fleet,
        preset="paper-N120",
        seed=3,
        pool_capacity=0,
    )
    daemon = AgentDaemon(session, cfg)
    try:
        assert daemon.edge.shm.enabled
        daemon.register(timeout_s=30)
        times = daemon.warm_up()
        m = make_world(daemon.scenario).measure()[0]
        daemon.config = dataclasses.replace(cfg, deadline_ms=5000.0)
        out = daemon.step(0, m, time.perf_counter())
    finally:
        daemon.close()
        edge.close()
    assert len(times) == 2 and None not in times
    assert out.status == "ok" and not out.missed
    assert daemon.agent.decrypt_errors == 0
    # the Register (17.6 MB of evaluation keys), two warm-up steps and the step
    assert (daemon.edge.shm.shm_puts, daemon.edge.shm.copied_puts) == (4, 0)


def test_warm_up_without_an_answer_gives_up_after_one_round(
    session: zenoh.Session, monkeypatch: pytest.MonkeyPatch
) -> None:
    import agent_client.daemon as D

    monkeypatch.setattr(D, "WARM_UP_TIMEOUT_S", 0.3)
    fleet = "warm-silent"
    fake = AckOnlyEdge(session, fleet)
    daemon = AgentDaemon(
        session, AgentConfig(trusted_edge_keys=TRUST, agent_id=0, fleet=fleet, seed=1)
    )
    try:
        daemon.register(timeout_s=10)
        t0 = time.monotonic()
        assert daemon.warm_up() == [None]
        assert time.monotonic() - t0 >= 0.25  # it waited for an answer before going on
    finally:
        daemon.close()
        fake.close()
    assert fake.steps == 1
    assert daemon.metrics.missed_deadlines == 0  # a warm-up is not a step


def test_register_without_an_edge_times_out(session: zenoh.Session) -> None:
    cfg = AgentConfig(
        trusted_edge_keys=TRUST, agent_id=1, fleet="no-edge", register_timeout_s=1.0, seed=1
    )
    daemon = AgentDaemon(session, cfg)
    try:
        from agent_client.edge_client import RegistrationError

        t0 = time.monotonic()
        with pytest.raises(RegistrationError, match="no edge acknowledged"):
            daemon.register()
        assert time.monotonic() - t0 >= 1.0  # it tried for its whole 1 s timeout
    finally:
        daemon.close()


def test_sim_link_loop_answers_repeats_and_leaves_on_done(
    session: zenoh.Session, router: str, tmp_path: Path
) -> None:
    """A hand-driven world: measurement 0 (twice), then the end of the run."""
    fleet = "simlink"
    edge_log = tmp_path / "edge.log"
    key = tmp_path / "edge.key"
    edge_trust = (create_signing_key(key).public_key,)
    with open(edge_log, "wb") as fh:
        edge = subprocess.Popen(
            [*PY, "edge", "--connect", router, "--fleet", fleet, "--signing-key", str(key)],
            stdout=fh,
            stderr=fh,
        )
    commands: list[S.Command] = []
    got = threading.Condition()

    def on_command(sample: zenoh.Sample) -> None:
        with got:
            commands.append(S.decode_as(sample.payload.to_bytes(), S.Command))
            got.notify_all()

    def wait_commands(n: int) -> None:
        with got:
            assert got.wait_for(lambda: len(commands) >= n, 20.0), commands

    sub = session.declare_subscriber(S.command_key(fleet, 0), on_command)
    cfg = AgentConfig(trusted_edge_keys=edge_trust, agent_id=0, fleet=fleet, lockstep=True, seed=2,
                      metrics_out=tmp_path / "m.json")  # fmt: skip
    daemon = AgentDaemon(session, cfg)
    link = SimLink(session, fleet, 0)
    try:
        wait_for(
            lambda: _edge_up(session, fleet), READY_S, "edge", alive=lambda: edge.poll() is None
        )
        daemon.register(timeout_s=10)
        loop = threading.Thread(target=run_agent, args=(daemon, link))
        loop.start()
        m0 = S.Measurement.from_agent_measurement(make_world(daemon.scenario).measure()[0], 0, 0.0)
        session.put(S.measurement_key(fleet, 0), S.encode(m0))
        wait_commands(1)
        session.put(S.measurement_key(fleet, 0), S.encode(m0))  # the sim re-sends step 0
        wait_commands(2)
        assert commands[1] == commands[0] and commands[0].status == "ok"
        assert daemon.metrics.steps == 1  # answered twice, stepped once
        status = S.SimStatus(t=1, time_s=0.1, done=True, lockstep=True, n_robots=3)
        session.put(S.status_key(fleet), S.encode(status))
        loop.join(20.0)
        assert not loop.is_alive()
        wait_commands(3)
        assert commands[-1].status == "stop"
        daemon.write_metrics()
        metrics = json.loads((tmp_path / "m.json").read_text())
        assert metrics["steps"] == 1 and metrics["decrypt_errors"] == 0
        assert set(metrics["mu_hat_final"]) == {"1-2"}
    finally:
        link.close()
        daemon.close()
        sub.undeclare()
        edge.send_signal(signal.SIGTERM)
        assert edge.wait(15) == 0


def _edge_up(session: zenoh.Session, fleet: str) -> bool:
    replies = session.liveliness().get(K.edge_alive_pattern(fleet), timeout=1.0)
    return any(r.ok is not None for r in replies)


def test_agent_process_exits_cleanly_on_sigterm_and_writes_metrics(
    router: str, session: zenoh.Session, tmp_path: Path
) -> None:
    fleet = "proc"
    acks = threading.Event()
    fake = AckOnlyEdge(session, fleet)
    sub = session.declare_subscriber(K.register_ack_key(fleet, 1), lambda _s: acks.set())
    metrics = tmp_path / "agent.json"
    key_file = tmp_path / "agent1.key"
    trust = tmp_path / "trust.txt"
    write_trust_file(trust, [format_public_key(SIGNER.public_key)])
    argv = [
        *PY, "agent", "--id", "1", "--connect", router, "--fleet", fleet, "--rerun", "off",
        "--key-file", str(key_file), "--metrics-out", str(metrics), "--trust", str(trust),
    ]  # fmt: skip
    log = tmp_path / "agent.log"
    with open(log, "wb") as fh:
        proc = subprocess.Popen(argv, stdout=fh, stderr=fh)
    try:
        assert acks.wait(READY_S), log.read_text()
        # The ack reaching this test's subscriber does not mean it reached the agent yet: a
        # SIGTERM before that is "interrupted while registering" (exit 3), another test.
        wait_for(lambda: "registered key set" in log.read_text(), READY_S, "agent registered")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(15) == 0, log.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
        sub.undeclare()
        fake.close()
    text = log.read_text()
    assert "DEMONSTRATION PARAMETERS" in text  # the security note is logged at start
    data = json.loads(metrics.read_text())
    assert data["registrations"] == 1 and data["agent_id"] == 1
    assert key_file.stat().st_mode & 0o777 == 0o600


def test_agent_process_refuses_a_loose_key_file(router: str, tmp_path: Path) -> None:
    key_file = tmp_path / "k"
    load_or_create(key_file, agent_id=0, param_set="paper")
    os.chmod(key_file, 0o644)
    r = subprocess.run(
        [*PY, "agent", "--id", "0", "--connect", router, "--rerun", "off",
         "--key-file", str(key_file), "--insecure-accept-unsigned"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 2
    assert "permissions" in r.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--preset", "nope"], "unknown parameter set 'nope'"),
        (["--graph", "pentagon"], "pentagon"),
        (["--id", "7"], "7"),
        (["--pool-capacity", "-1"], "a pool capacity is >= 0"),
        (["--pool-capacity", "lots"], "expected a block count or auto"),
        (["--warm-up", "-1"], "warm-up round trips are 0..50"),
        (["--warm-up", "twice"], "expected a round-trip count"),
    ],
)
def test_agent_process_refuses_bad_configuration_before_connecting(
    args: list[str], message: str
) -> None:
    # No router anywhere: a bad configuration must be refused before any session is opened.
    argv = [*PY, "agent", "--rerun", "off", "--connect", "tcp/127.0.0.1:9", "--id", "0", *args]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    assert message in r.stderr


@pytest.mark.parametrize(
    ("preset", "graph", "agent", "want"),
    [
        ("paper", "triangle", 0, 12),  # 2 edges: 2 steps of 6 Enc2 blocks (29 kB each)
        ("paper", "rigid:10", 3, 36),  # 6 edges
        ("paper-N120", "triangle", 0, 12),  # 4.4 MB blocks: 53 MB, within 64 MiB
        ("paper-N120", "rigid:10", 3, 15),  # 36 blocks would be 158 MB: capped at 64 MiB
    ],
)
def test_auto_pool_holds_two_steps_within_64_mib(
    preset: str, graph: str, agent: int, want: int
) -> None:
    params = get_preset(preset)
    law = (
        AgentConfig(trusted_edge_keys=TRUST, agent_id=agent, graph=graph)
        .scenario()
        .agent_law(agent)
    )
    got = auto_pool_capacity(law, params, None)
    assert got == want
    block = params.rows * (params.n + 1) * 2 * (-(-(params.q - 1).bit_length() // 16))
    assert got * block <= 64 * 1024 * 1024
    assert auto_pool_capacity(law, params, 0) == 0  # an explicit count wins, 0 turns it off
    assert auto_pool_capacity(law, params, 5) == 5


def test_a_restart_from_a_key_file_keeps_the_key_set_but_not_the_pooled_masks(
    session: zenoh.Session, tmp_path: Path
) -> None:
    # The zero pool runs by default; it must not change the key a key file gives, and its
    # encryptions of zero must not repeat across restarts (that would leak m - m').
    key_file = tmp_path / "agent1.key"
    m = make_world(paper_scenario()).measure()[0]
    ids, zs = [], []
    for pool in (None, None, 0):
        cfg = AgentConfig(
            trusted_edge_keys=TRUST, agent_id=0, key_file=key_file, pool_capacity=pool
        )
        daemon = AgentDaemon(session, cfg)
        try:
            ids.append(daemon.key_set_id)
            if pool is None:
                assert daemon.agent.pool is not None
                assert daemon.agent.pool.wait_filled(6, timeout=30.0)
                inputs, _ = daemon.agent.prepare(m)
                assert daemon.agent.pool.misses == 0  # these Enc2 came from the pool
                zs.append(inputs[0].z.data.tobytes())
            else:
                assert daemon.agent.pool is None
        finally:
            daemon.close()
    assert ids[0] == ids[1] == ids[2]
    assert zs[0] != zs[1]


# -- forged and wrong results ------------------------------------------------------------------


def _trivial(block: Any, value: int) -> Any:
    """The block as the trivial ciphertext [value·L, 0, …, 0]: Dec = value under *any* key."""
    from protocol.wire import context_for

    ctx = context_for(block.param_set)
    n, q, L = ctx.params.n, ctx.params.q, ctx.params.L
    width = block.width
    shape = tuple(block.shape)
    count = int(np.prod(shape)) if shape else 1
    entries = bytearray()
    for _ in range(count):
        entries += ((value * L) % q).to_bytes(width, "little") + bytes(width * n)
    return block.model_copy(update={"data": bytes(entries)})


class TamperingEdge(AnsweringEdge):
    """Answers every step; ``tamper`` rewrites the honest result; ``signer`` signs it."""

    def __init__(self, session: zenoh.Session, fleet: str) -> None:
        self.tamper: Any = None
        self.signer: EdgeSigner | None = SIGNER
        self.sent: list[int] = []
        super().__init__(session, fleet)

    def _on_step(self, sample: zenoh.Sample) -> None:
        from edge_server.workers import compute_result
        from protocol.messages import StepRequest

        req = decode(sample.payload.to_bytes(), StepRequest)
        self.steps += 1
        keys, ps = self.keys[req.key_set_id]
        result = compute_result(req, keys, ps, "fake")  # type: ignore[arg-type]
        if self.tamper is not None:
            result = self.tamper(result)
        key = K.result_key(self.fleet, req.agent_id)
        if self.signer is None:
            session_put = self.session.put
            session_put(key, encode(result))
        else:
            signed_put(self.session, key, result, req.key_set_id, self.signer)
        self.sent.append(req.seq)


def _forge_u(result: StepResult) -> StepResult:
    """Every gradient replaced by a trivial Enc(10^9): a large command of the forger's choice."""
    edges = tuple(
        e.model_copy(update={"gradient": _trivial(e.gradient, 10**9)}) for e in result.edges
    )
    return result.model_copy(update={"edges": edges})


def _forge_xi(result: StepResult) -> StepResult:
    """xi_next replaced by a trivial Enc(ξ) with μ̂ = s1·s2·ξ = 1000 (the review's attack)."""
    from protocol.control.encoding import Encoding

    enc = Encoding()
    xi = round(1000 / (enc.s1 * enc.s2))
    edges = tuple(
        e if e.xi_next is None else e.model_copy(update={"xi_next": _trivial(e.xi_next, xi)})
        for e in result.edges
    )
    return result.model_copy(update={"edges": edges})


@pytest.fixture
def tampering(session: zenoh.Session, request: pytest.FixtureRequest) -> Iterator[Any]:
    """(edge, daemon) for agent 0 of a fresh fleet, registered, on a 2 s deadline."""
    fleet = f"tamper-{request.node.name}".replace("[", "-").replace("]", "")[:60]
    edge = TamperingEdge(session, fleet)
    cfg = AgentConfig(trusted_edge_keys=TRUST, agent_id=0, fleet=fleet, deadline_ms=2000.0)
    daemon = AgentDaemon(session, cfg)
    try:
        daemon.register(timeout_s=10)
        yield edge, daemon
    finally:
        daemon.close()
        edge.close()


def _step_once(daemon: AgentDaemon, t: int) -> Any:
    m = make_world(daemon.scenario).measure()[0]
    return daemon.step(t, m, time.perf_counter())


@pytest.mark.parametrize("forge", [_forge_u, _forge_xi], ids=["u", "xi_next"])
def test_a_wrong_result_signed_by_the_edge_is_never_applied(tampering: Any, forge: Any) -> None:
    edge, daemon = tampering
    ok = _step_once(daemon, 0)
    assert ok.status == "ok" and not ok.missed
    mu_before, u_before = daemon.agent.mu_hat(), ok.u.copy()
    edge.tamper = forge
    bad = _step_once(daemon, 1)
    # Rejected: the --on-deadline policy (hold: the last command again), μ̂ unchanged.
    assert daemon.metrics.rejected_results == 1
    assert bad.u.tolist() == u_before.tolist()
    assert daemon.agent.mu_hat() == mu_before
    assert daemon.metrics.steps == 1
    # One bad result never disables the agent: the next honest step is applied.
    edge.tamper = None
    again = _step_once(daemon, 2)
    assert again.status == "ok" and not again.missed
    assert daemon.metrics.steps == 2 and daemon.metrics.rejected_results == 1
    assert daemon.summary()["rejected_results"] == 1


def test_without_verify_range_checks_still_reject_a_forged_xi(tampering: Any) -> None:
    edge, daemon = tampering
    daemon.agent.verify = False
    assert _step_once(daemon, 0).status == "ok"
    edge.tamper = _forge_xi
    mu_before = daemon.agent.mu_hat()
    _step_once(daemon, 1)
    assert daemon.metrics.rejected_results == 1
    assert daemon.agent.mu_hat() == mu_before
    edge.tamper = None
    assert _step_once(daemon, 2).status == "ok"


@pytest.mark.parametrize("who", ["unsigned", "untrusted key"])
def test_replies_not_signed_by_a_trusted_edge_are_dropped(tampering: Any, who: str) -> None:
    edge, daemon = tampering
    edge.tamper = _forge_u
    edge.signer = None if who == "unsigned" else EdgeSigner.generate()
    out = _step_once(daemon, 0)
    assert out.missed and daemon.metrics.missed_deadlines == 1
    assert daemon.metrics.rejected_results == 0  # never decrypted: dropped unread
    assert daemon.edge.box.unauthenticated >= 1
    assert out.u.tolist() == [0.0, 0.0]
    assert daemon.summary()["unauthenticated_replies"] >= 1


def test_a_recorded_signed_result_replayed_for_a_later_seq_is_dropped(
    tampering: Any,
) -> None:
    edge, daemon = tampering
    recorded: list[tuple[StepResult, bytes]] = []

    def record(result: StepResult) -> StepResult:
        data = encode(result)
        fleet = daemon.config.fleet
        att = SIGNER.attachment(fleet, "result", 0, daemon.key_set_id, result.seq, data)
        recorded.append((result, att))
        return result

    edge.tamper = record
    assert _step_once(daemon, 0).status == "ok"
    old, att = recorded[-1]

    class Replayer(TamperingEdge):
        pass

    # The attacker answers the next request with the recorded result and signature, its seq
    # rewritten to the one the agent now waits for.
    def replay(result: StepResult) -> StepResult:
        forged = old.model_copy(update={"seq": result.seq})
        daemon.session.put(K.result_key(daemon.config.fleet, 0), encode(forged), attachment=att)
        return result

    edge.tamper = replay
    edge.signer = None  # the honest answer goes out unsigned, so only the replay could count
    out = _step_once(daemon, 1)
    assert out.missed and daemon.metrics.rejected_results == 0
    assert daemon.edge.box.unauthenticated >= 2  # the replay and the unsigned honest copy


def test_an_agent_without_a_trusted_edge_key_refuses_to_start(session: zenoh.Session) -> None:
    from agent_client.trust import TrustFileError

    with pytest.raises(TrustFileError, match="no trusted edge key"):
        AgentDaemon(session, AgentConfig(agent_id=0, fleet="untrusting"))

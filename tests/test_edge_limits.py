"""The edge's per-agent rate limit (edge_server/limits.py): the bucket on a fake clock, then
one agent flooding a real edge behind a real router (loopback, a free port, no scouting)
while another keeps stepping.

No wall-clock bound is asserted: the live test waits on conditions with bounded timeouts.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from edge_server.limits import AgentRateLimiter
from protocol.messages import MAX_AGENT_ID

# -- the bucket, on an injected clock ------------------------------------------------------------


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def test_a_burst_then_the_rate() -> None:
    clock = Clock()
    lim = AgentRateLimiter(rate=50.0, burst=20, clock=clock)
    assert [lim.allow(3) for _ in range(21)] == [True] * 20 + [False]
    clock.now += 0.1  # 5 tokens back
    assert [lim.allow(3) for _ in range(6)] == [True] * 5 + [False]
    assert lim.limited == 2


def test_the_bucket_never_holds_more_than_the_burst() -> None:
    clock = Clock()
    lim = AgentRateLimiter(rate=50.0, burst=20, clock=clock)
    lim.allow(3)
    clock.now += 3600.0  # idle for an hour: a full bucket, not 180 000 tokens
    assert sum(lim.allow(3) for _ in range(100)) == 20


def test_a_steady_agent_within_the_rate_is_never_limited() -> None:
    # 10 Hz with every step re-sent once, for ten minutes: 20/s against 50/s
    clock = Clock()
    lim = AgentRateLimiter(rate=50.0, burst=20, clock=clock)
    for _ in range(6000):
        assert lim.allow(1) and lim.allow(1)
        clock.now += 0.1
    assert lim.limited == 0


def test_one_agents_flood_leaves_the_others_budgets_alone() -> None:
    clock = Clock()
    lim = AgentRateLimiter(rate=50.0, burst=20, clock=clock)
    flood = [lim.allow(7) for _ in range(500)]
    assert sum(flood) == 20 and lim.limited == 480
    assert all(lim.allow(a) for a in (0, 1, 2) for _ in range(20))


def test_idle_buckets_are_forgotten_and_memory_is_bounded() -> None:
    clock = Clock()
    lim = AgentRateLimiter(rate=50.0, burst=20, clock=clock)
    for a in range(MAX_AGENT_ID + 1):  # every id once, 1 ms apart: a sweep over the id space
        lim.allow(a)
        clock.now += 0.001
    # a bucket refills in burst / rate = 0.4 s: only the ids of the last 0.4 s are kept
    assert lim.tracked() <= 401
    clock.now += 1.0
    for _ in range(250):  # two forgotten per call
        lim.allow(0)
    assert lim.tracked() == 1


def test_a_forgotten_bucket_is_a_full_one() -> None:
    clock = Clock()
    lim = AgentRateLimiter(rate=50.0, burst=20, clock=clock)
    assert sum(lim.allow(5) for _ in range(25)) == 20
    clock.now += 0.5  # full again (it refills in 0.4 s): pruned by the next call
    lim.allow(6)
    assert lim.tracked() == 1
    assert sum(lim.allow(5) for _ in range(25)) == 20


def test_a_clock_that_steps_back_grants_nothing_extra() -> None:
    clock = Clock()
    lim = AgentRateLimiter(rate=50.0, burst=2, clock=clock)
    assert lim.allow(1) and lim.allow(1)
    clock.now -= 10.0
    assert not lim.allow(1)


@pytest.mark.parametrize(("rate", "burst"), [(0.0, 20), (-1.0, 20), (50.0, 0)])
def test_bad_settings_are_refused(rate: float, burst: int) -> None:
    with pytest.raises(ValueError):
        AgentRateLimiter(rate=rate, burst=burst)


def test_agent_ids_outside_the_range_are_refused() -> None:
    lim = AgentRateLimiter()
    with pytest.raises(ValueError):
        lim.allow(MAX_AGENT_ID + 1)


def test_the_edge_flags_reach_the_config() -> None:
    import argparse

    from heform.commands import edge

    parser = argparse.ArgumentParser()
    edge.add_arguments(parser)
    args = parser.parse_args(["--rate-limit", "30", "--rate-burst", "7"])
    assert (args.rate_limit, args.rate_burst) == (30.0, 7)
    defaults = parser.parse_args([])
    from edge_server.daemon import EdgeConfig

    cfg = EdgeConfig()
    assert (defaults.rate_limit, defaults.rate_burst) == (cfg.rate_per_s, cfg.rate_burst)
    assert cfg.rate_per_s >= 50 and cfg.rate_burst >= 20  # well above 10 Hz with re-sends


# -- live: one agent floods, another keeps stepping --------------------------------------------


from agent_client.edge_client import EdgeClient  # noqa: E402
from agent_client.encrypted import EncryptedAgent  # noqa: E402
from heform.supervisor import free_port, port_accepting, wait_for  # noqa: E402
from protocol import keys as K  # noqa: E402
from protocol.codec import encode  # noqa: E402
from protocol.control.scenario import paper_scenario  # noqa: E402
from protocol.convert import eval_keys_to_wire, inputs_to_wire  # noqa: E402
from protocol.crypto.params import get_preset  # noqa: E402
from protocol.crypto.rng import CryptoRng  # noqa: E402
from protocol.messages import (  # noqa: E402
    EdgeSpec,
    ErrorMessage,
    Register,
    StepRequest,
    StepResult,
    key_set_id,
)
from runtime.zenoh_config import ZenohOptions, open_session  # noqa: E402
from sim.runner import make_world  # noqa: E402

PY = [sys.executable, "-m", "heform"]
FLEET = "limits"
READY_S = 30.0
REPLY_S = 10.0
FLOOD = 500
HONEST_STEPS = 20
RATE, BURST = 50, 20  # the flood's budget here: 20 at once, then 50/s


def _start(argv: list[str], log: Path) -> subprocess.Popen[bytes]:
    with open(log, "wb") as fh:
        return subprocess.Popen([*PY, *argv], stdout=fh, stderr=subprocess.STDOUT)


def _stop(proc: subprocess.Popen[bytes]) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(15.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return int(proc.returncode)


@pytest.fixture
def router(tmp_path: Path) -> Iterator[str]:
    port = free_port()
    proc = _start(["router", "--listen", f"tcp/127.0.0.1:{port}"], tmp_path / "router.log")
    wait_for(lambda: port_accepting("127.0.0.1", port), READY_S, "router")
    try:
        yield f"tcp/127.0.0.1:{port}"
    finally:
        _stop(proc)


class Agent:
    """One agent by hand: key, a measurement, raw requests (replies unsigned-accepted)."""

    def __init__(self, session: zenoh.Session, agent_id: int, seed: int) -> None:
        self.law = paper_scenario().agent_law(agent_id)
        self.agent = EncryptedAgent(self.law, get_preset("paper"), rng=CryptoRng.from_seed(seed))
        self.measurement = make_world(paper_scenario()).measure()[agent_id]
        self.client = EdgeClient(session, FLEET, agent_id)
        self.keys = eval_keys_to_wire(self.agent.eval_keys)
        self.ksid = key_set_id(self.keys)
        self.agent_id = agent_id

    def register(self) -> None:
        reg = Register(
            agent_id=self.agent_id,
            param_set=self.agent.params.name,
            key_set_id=self.ksid,
            eval_keys=self.keys,
            edges=tuple(EdgeSpec(edge=e.label, estimating=e.estimating) for e in self.law.edges),
        )
        self.client.register(encode(reg), self.ksid, timeout_s=REPLY_S)

    def step_payload(self, seq: int) -> bytes:
        inputs, _ = self.agent.prepare(self.measurement)
        req = StepRequest(
            agent_id=self.agent_id, key_set_id=self.ksid, seq=seq, edges=inputs_to_wire(inputs)
        )
        return encode(req)

    def request(self, seq: int) -> StepResult | ErrorMessage | None:
        return self.client.request(self.step_payload(seq), seq, until=time.monotonic() + REPLY_S)


def test_a_flooding_agent_does_not_starve_the_others(router: str, tmp_path: Path) -> None:
    metrics = tmp_path / "edge.json"
    edge = _start(
        ["edge", "--connect", router, "--fleet", FLEET, "--edge-id", "edge-l",
         "--rate-limit", str(RATE), "--rate-burst", str(BURST), "--metrics-out", str(metrics)],
        tmp_path / "edge.log",
    )  # fmt: skip
    session = open_session(ZenohOptions(connect=(router,)))
    flood_replies: list[int] = []
    lock = threading.Lock()

    def on_flood_reply(sample: zenoh.Sample) -> None:
        with lock:
            flood_replies.append(len(sample.payload.to_bytes()))

    try:
        wait_for(
            lambda: any(
                r.ok is not None
                for r in session.liveliness().get(K.edge_alive_key(FLEET, "edge-l"), timeout=1.0)
            ),
            READY_S,
            "edge",
            alive=lambda: edge.poll() is None,
        )
        honest, flooder = Agent(session, 0, seed=1), Agent(session, 1, seed=2)
        honest.register()
        flooder.register()
        assert isinstance(honest.request(1), StepResult)  # settled and warm
        subs = [
            session.declare_subscriber(K.result_key(FLEET, 1), on_flood_reply),
            session.declare_subscriber(K.error_key(FLEET, 1), on_flood_reply),
        ]
        # The flood: real steps of a registered agent, fresh seqs, nobody waits for a reply.
        flood = [flooder.step_payload(1000 + k) for k in range(FLOOD)]
        pub = session.declare_publisher(
            K.step_key(FLEET, 1), congestion_control=zenoh.CongestionControl.BLOCK
        )
        started = threading.Event()

        def do_flood() -> None:
            started.set()
            for p in flood:
                pub.put(p)

        flooding = threading.Thread(target=do_flood, name="flood")
        flooding.start()
        started.wait(REPLY_S)
        pace = threading.Event()
        replies = []
        for k in range(HONEST_STEPS):  # a well-behaved agent: one step at a time, ~10 Hz
            replies.append(honest.request(2 + k))
            pace.wait(0.1)
        flooding.join(REPLY_S * 6)
        assert not flooding.is_alive()
        for s in subs:
            s.undeclare()
        pub.undeclare()
    finally:
        session.close()
        assert _stop(edge) == 0
    assert all(isinstance(r, StepResult) for r in replies), [
        r if not isinstance(r, StepResult) else "ok" for r in replies
    ]
    m = json.loads(metrics.read_text())
    print(
        f"[reliability] flood: {FLOOD} steps of agent 1 at --rate-limit {RATE} --rate-burst"
        f" {BURST}: rate_limited={m['rate_limited']}, replies to the flooder={len(flood_replies)},"
        f" honest agent {sum(isinstance(r, StepResult) for r in replies)}/{HONEST_STEPS} results"
    )
    assert m["rate_limited"] > 0, m
    # dropped requests get no reply: the flooder heard back about fewer than it sent
    assert len(flood_replies) < FLOOD and len(flood_replies) + m["rate_limited"] <= FLOOD
    assert m["served"] >= HONEST_STEPS + 1

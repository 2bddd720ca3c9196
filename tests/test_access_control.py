"""Access control: the whole live system under deploy/tls-acl (mutual TLS, user/password,
default-deny ACL) on loopback, with test certificates made by the deploy script in tmp.

While the formation runs: agent 2's credentials cannot inject a step for agent 1 (the edge never
receives it, agent 1 never hears of it) nor read agent 1's results (agent 1 receives them at the
same time), a wildcard subscription with agent 2's credentials sees only agent 2's own traffic,
and clients without valid credentials cannot connect at all.
"""

from __future__ import annotations

import shutil
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import pytest
import zenoh
from live_fleet import assert_converged, fleet_dir, wait_until
from test_forged_replies import forged_result

from agent_client.encrypted import EncryptedAgent
from agent_client.trust import write_trust_file
from edge_server.signing import create_signing_key
from heform.supervisor import free_port, port_accepting
from protocol import keys as K
from protocol import sim_messages as S
from protocol.auth import format_public_key
from protocol.codec import decode, encode
from protocol.control.scenario import paper_scenario
from protocol.convert import eval_keys_to_wire, inputs_to_wire
from protocol.crypto.params import get_preset
from protocol.crypto.rng import CryptoRng
from protocol.messages import ErrorMessage, StepRequest, key_set_id
from runtime.zenoh_config import ZenohConfigError, ZenohOptions, open_session
from sim.runner import make_world

TLS_ACL: Final[Path] = Path(__file__).resolve().parent.parent / "deploy" / "tls-acl"
FLEET: Final[str] = "default"  # the example ACL names fleet "default"
FORGED_SEQ: Final[int] = 4_242_424_242
OWN_SEQ: Final[int] = 4_343_434_343
needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl missing")


@dataclass
class Tap:
    """A session's subscriptions and everything they received (key, payload)."""

    got: list[tuple[str, bytes]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes()))

    def key_list(self) -> list[str]:
        """Keys received so far."""
        with self.lock:
            return [k for k, _ in self.got]


@contextmanager
def _sessions(endpoint: str, tls: Path) -> Iterator[Callable[..., zenoh.Session]]:
    """Open sessions with a given client config of the example; all closed on exit."""
    opened: list[zenoh.Session] = []

    def connect(config: Path | str, timeout_s: float = 10.0) -> zenoh.Session:
        path = config if isinstance(config, Path) else tls / f"{config}.json5"
        s = open_session(ZenohOptions(connect=(endpoint,), config_file=path), timeout_s=timeout_s)
        opened.append(s)
        return s

    try:
        yield connect
    finally:
        for s in opened:
            s.close()


def _forged_step(agent_id: int, seq: int) -> bytes:
    """A well-formed step of ``agent_id`` (an outsider's key set: the edge would refuse it)."""
    scenario = paper_scenario()
    law = scenario.agent_law(agent_id)
    agent = EncryptedAgent(law, get_preset("paper@N1"), rng=CryptoRng.from_seed(99))
    inputs, _ = agent.prepare(make_world(scenario).measure()[agent_id])
    ksid = key_set_id(eval_keys_to_wire(agent.eval_keys))
    return encode(StepRequest(agent_id=agent_id, key_set_id=ksid, seq=seq,
                              edges=inputs_to_wire(inputs)))  # fmt: skip


def _variant(tls: Path, name: str, base: str, edit: Callable[[str], str]) -> Path:
    """A client config derived from one of the example's (e.g. without its password)."""
    path = tls / f"{name}.json5"
    path.write_text(edit((tls / f"{base}.json5").read_text()))
    return path


@needs_openssl
def test_acl_confines_each_agent_and_refuses_strangers(
    tls_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tls_dir)  # the example's certificate paths are relative to its directory
    port = free_port()
    endpoint = f"tls/localhost:{port}"  # the router's certificate names localhost
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    # The edge signs its replies; the agents trust its key (docs/reliability.md).
    signing_key, trust = run_dir / "edge-signing.key", run_dir / "trusted-edges.txt"
    write_trust_file(trust, [format_public_key(create_signing_key(signing_key).public_key)])
    with fleet_dir(run_dir) as f:
        router = f.spawn("router", ["router", "--zenoh-config", "router.json5", "--listen",
                                    f"tls/127.0.0.1:{port}"], cwd=tls_dir)  # fmt: skip
        wait_until(lambda: port_accepting("127.0.0.1", port) or not router.alive(), 30, "router")
        assert router.alive(), router.tail()
        with _sessions(endpoint, tls_dir) as connect:
            watch = connect("agent0")  # agents may watch the edge's token and the sim status
            edge_seen = threading.Event()
            sim_steps: list[int] = []
            subs = [
                watch.liveliness().declare_subscriber(
                    K.edge_alive_pattern(FLEET),
                    lambda s: edge_seen.set() if s.kind == zenoh.SampleKind.PUT else None,
                    history=True,
                ),
                watch.declare_subscriber(
                    S.status_key(FLEET),
                    lambda s: sim_steps.append(S.decode_as(s.payload.to_bytes(), S.SimStatus).t),
                ),
            ]
            own = [Tap() for _ in range(3)]  # each agent's credentials, its own results/acks
            for i in range(3):
                s = connect(f"agent{i}")
                for ch in ("register_ack", "result", "error"):
                    subs.append(s.declare_subscriber(K.agent_key(FLEET, i, ch), own[i]))
            spy_edge = Tap()  # the edge's credentials see every step that reaches the edge
            subs.append(connect("edge-1").declare_subscriber(K.step_pattern(FLEET), spy_edge))

            def run(name: str, config: str, *argv: str) -> Any:
                return f.spawn(name, [argv[0], "--zenoh-config", f"{config}.json5", "--connect",
                                      endpoint, *argv[1:]], cwd=tls_dir)  # fmt: skip

            edge = run("edge-1", "edge-1", "edge", "--edge-id", "edge-1", "--signing-key",
                       str(signing_key), "--metrics-out", str(f.dir / "edge-1.json"))  # fmt: skip
            wait_until(lambda: edge_seen.is_set() or not edge.alive(), 60, "edge token")
            assert edge.alive(), edge.tail()
            agents = [
                run(f"agent{i}", f"agent{i}", "agent", "--id", str(i), "--lockstep", "--seed",
                    "0", "--rerun", "off", "--trust", str(trust), "--metrics-out",
                    str(f.agent_metrics_path(i)))
                for i in range(3)
            ]  # fmt: skip
            wait_until(
                lambda: (
                    all(any(k.endswith("register_ack") for k in t.key_list()) for t in own)
                    or any(not a.alive() for a in agents)
                ),
                60,
                "agents registered",
            )
            assert all(a.alive() for a in agents), [a.tail() for a in agents]
            sim = run("sim", "sim", "sim", "--lockstep", "--duration", "30", "--seed", "0",
                      "--rerun", "off", "--state-out", str(f.dir / "sim_state.json"))  # fmt: skip
            wait_until(lambda: len(sim_steps) > 20 or not sim.alive(), 60, "sim running")

            # Agent 2's credentials: inject for agent 1, read agent 1, read everything.
            mallory = connect("agent2")
            steal = Tap()
            wide = Tap()
            subs += [
                mallory.declare_subscriber(K.result_key(FLEET, 1), steal),
                mallory.declare_subscriber(K.error_key(FLEET, 1), steal),
                mallory.declare_subscriber(f"{K.PREFIX}/**", wide),
                mallory.declare_subscriber(f"{S.SIM_PREFIX}/**", wide),
            ]
            forged = _forged_step(1, FORGED_SEQ)
            mine = _forged_step(2, OWN_SEQ)  # on its own key: allowed (refused by the edge)
            # A forged result for agent 1 (trivial ciphertexts: any key decrypts them).
            forged_res = encode(forged_result(decode(forged, StepRequest)))
            t0 = time.monotonic()
            n1 = sum(1 for k in own[1].key_list() if k.endswith("/result"))
            while time.monotonic() - t0 < 10:
                mallory.put(K.step_key(FLEET, 1), forged)
                mallory.put(K.step_key(FLEET, 2), mine)
                mallory.put(K.result_key(FLEET, 1), forged_res)
                time.sleep(0.05)  # re-send while the routes settle; the outcome is checked below
                with spy_edge.lock:
                    through = [p for k, p in spy_edge.got if k.endswith("/2/step") and p == mine]
                results_1 = sum(1 for k in own[1].key_list() if k.endswith("/result")) - n1
                if through and results_1 > 20:
                    break
            # Strangers: no TLS, no client certificate, no password, a wrong password,
            # a certificate of another CA, and valid credentials of two different identities.
            refused = {}
            plain = tmp_path / "plain.json5"
            plain.write_text('{mode: "client"}')
            no_cert = _variant(tls_dir, "nocert", "agent0", lambda t: t.replace(
                'connect_certificate: "certs/agent0.pem",', "").replace(
                'connect_private_key: "certs/agent0-key.pem",', ""))  # fmt: skip
            no_pwd = _variant(tls_dir, "nopwd", "agent0", lambda t: t.replace(
                'auth: { usrpwd: { user: "agent0", password: "example-agent0-password" } },',
                ""))  # fmt: skip
            bad_pwd = _variant(
                tls_dir, "badpwd", "agent0", lambda t: t.replace("example-agent0-password", "guess")
            )
            other_ca = tmp_path / "other-ca"
            r = subprocess.run(["bash", str(tls_dir / "make-certs.sh"), str(other_ca)],
                               capture_output=True, text=True, timeout=120)  # fmt: skip
            assert r.returncode == 0, r.stderr
            foreign = _variant(tls_dir, "foreign", "agent0", lambda t: t.replace(
                '"certs/agent0.pem"', f'"{other_ca}/agent0.pem"').replace(
                '"certs/agent0-key.pem"', f'"{other_ca}/agent0-key.pem"'))  # fmt: skip
            for name, cfg, ep in (
                ("plain tcp", plain, f"tcp/127.0.0.1:{port}"),
                ("TLS without client certificate", no_cert, endpoint),
                ("no user/password", no_pwd, endpoint),
                ("wrong password", bad_pwd, endpoint),
                ("certificate of another CA", foreign, endpoint),
            ):
                try:
                    s = open_session(ZenohOptions(connect=(ep,), config_file=cfg), timeout_s=1.0)
                except ZenohConfigError:
                    refused[name] = True
                else:
                    s.close()
                    refused[name] = False
            # agent0's certificate with agent2's password: authenticated, but no ACL subject.
            mixed = _variant(tls_dir, "mixed", "agent0", lambda t: t.replace(
                'user: "agent0", password: "example-agent0-password"',
                'user: "agent2", password: "example-agent2-password"'))  # fmt: skip
            chimera = connect(mixed)
            chimera_tap = Tap()
            subs.append(chimera.declare_subscriber(f"{K.PREFIX}/**", chimera_tap))
            chimera_step = _forged_step(0, FORGED_SEQ + 1)
            for _ in range(20):
                chimera.put(K.step_key(FLEET, 0), chimera_step)
                time.sleep(0.05)  # a few sends over a second: the denial is not a race
            out = f.finish(timeout_s=240)
            for sub in subs:
                sub.undeclare()

    forged_reached = [p for _, p in spy_edge.got if p == forged]
    forged_seqs = [decode(p, ErrorMessage).seq for k, p in own[1].got if k.endswith("/error")]
    # A session's own puts reach its own subscribers inside the process (no router involved).
    received = [(k, p) for k, p in wide.got if p not in (forged, mine, forged_res)]
    foreign_keys = [
        k for k, _ in received
        if "/agent/0/" in k or "/agent/1/" in k or "/robot/0/" in k or "/robot/1/" in k
    ]  # fmt: skip
    chimera_got = [k for k, p in chimera_tap.got if p != chimera_step]
    stolen = [p for _, p in steal.got if p != forged_res]
    print(
        f"[reliability] ACL: forged steps reaching the edge {len(forged_reached)}, agent 1"
        f" results seen by agent 1 {results_1} / by agent 2 {len(stolen)}, agent 2's"
        f" wildcard saw {len(received)} messages ({len(foreign_keys)} of others), strangers"
        f" refused {refused}, mixed identity received {len(chimera_got)}"
    )
    assert through, "agent 2's own step did not reach the edge: the spy sees nothing"
    assert forged_reached == [] and FORGED_SEQ not in forged_seqs
    # The forged result never reached agent 1: the ACL stops it before any signature check.
    assert not any(p == forged_res for _, p in own[1].got)
    assert out["agents"][1]["unauthenticated_replies"] == 0
    # (mallory's own forged result reaches its own subscriber inside its session)
    assert results_1 > 20 and stolen == []
    # A wildcard subscription is not among agent 2's allowed key expressions: denied outright,
    # while its own keys deliver (own[2], with the same credentials).
    assert received == [] and foreign_keys == []
    assert any(k.endswith("/2/result") for k in own[2].key_list())
    assert all(refused.values()), refused
    assert chimera_got == [] and not any(p == chimera_step for _, p in spy_edge.got)
    assert not out["agents"][0]["edge_errors"] and not out["agents"][1]["edge_errors"]
    assert out["missed_deadlines"] == 0
    assert_converged(out)


# -- per-replica edge credentials and the sim's credential ----------------------------------------

OBSERVER_RULES: Final[str] = """
      // ---- TEST ONLY (added by tests/test_access_control.py): sees whatever crosses the router
      { id: "test-observer-subscribe", permission: "allow", flows: ["ingress"],
        messages: ["declare_subscriber"], key_exprs: ["heform/**", "heform-sim/**"] },
      { id: "test-observer-receive", permission: "allow", flows: ["egress"], messages: ["put"],
        key_exprs: ["heform/**", "heform-sim/**"] },
    ],
    subjects: [
      { id: "observer", cert_common_names: ["observer"], usernames: ["observer"] },"""
OBSERVER_POLICY: Final[str] = """
      { id: "test-observer", rules: ["test-observer-subscribe", "test-observer-receive"],
        subjects: ["observer"] },
    ],
  },
}"""
# Long enough that a forwarded forbidden message could not hide between the allowed ones.
ALLOWED_ARRIVALS: Final[int] = 15
CAMPAIGN_S: Final[float] = 60.0


@pytest.fixture
def observed_tls_dir(tmp_path: Path) -> Path:
    """deploy/tls-acl with fresh certificates plus a test-only ``observer`` credential that may
    receive everything on heform/** and heform-sim/** (the shipped rules are left as they are)."""
    d = tmp_path / "tls-acl"
    shutil.copytree(TLS_ACL, d, ignore=shutil.ignore_patterns("certs"))
    r = subprocess.run(["bash", str(d / "make-certs.sh"), str(d / "certs"), "observer"],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    router = (d / "router.json5").read_text()
    rules_end = "\n    ],\n    subjects: ["
    policies_end = "\n    ],\n  },\n}"
    assert router.count(rules_end) == 1 and router.rstrip().endswith(policies_end)
    router = router.replace(rules_end, OBSERVER_RULES)
    router = router.rstrip()[: -len(policies_end)] + OBSERVER_POLICY + "\n"
    (d / "router.json5").write_text(router)
    with open(d / "credentials.txt", "a") as fh:
        fh.write("observer:example-observer-password\n")
    _variant(d, "observer", "agent0", lambda t: t.replace("agent0", "observer"))
    return d


@contextmanager
def _acl_router(tls: Path, tmp_path: Path) -> Iterator[Callable[..., zenoh.Session]]:
    """The example's router on a free port; ``connect(name)`` opens a session as ``name``."""
    port = free_port()
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    with fleet_dir(run_dir) as f:
        router = f.spawn("router", ["router", "--zenoh-config", "router.json5", "--listen",
                                    f"tls/127.0.0.1:{port}"], cwd=tls)  # fmt: skip
        wait_until(lambda: port_accepting("127.0.0.1", port) or not router.alive(), 30, "router")
        assert router.alive(), router.tail()
        with _sessions(f"tls/localhost:{port}", tls) as connect:
            yield connect


class Seen:
    """Samples (key, payload) or liveliness tokens a session received, with a condition."""

    def __init__(self) -> None:
        self.got: list[tuple[str, bytes]] = []
        self.tokens: set[str] = set()
        self.cond = threading.Condition()

    def sample(self, sample: zenoh.Sample) -> None:
        with self.cond:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes()))
            self.cond.notify_all()

    def token(self, sample: zenoh.Sample) -> None:
        with self.cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self.tokens.add(str(sample.key_expr))
            self.cond.notify_all()

    def count(self, key: str, prefix: bytes) -> int:
        """How many samples on ``key`` whose payload starts with ``prefix`` (lock held)."""
        return sum(1 for k, p in self.got if k == key and p.startswith(prefix))

    def wait_for(self, cond: Callable[[], bool], timeout_s: float) -> bool:
        with self.cond:
            return self.cond.wait_for(cond, timeout_s)


def _campaign(
    session: zenoh.Session,
    forbidden: list[str],
    allowed: list[str],
    observer: Seen,
) -> tuple[dict[str, int], dict[str, int]]:
    """Put on every forbidden key, then on every allowed key, in rounds from one session,
    until the observer has received each allowed key ALLOWED_ARRIVALS times (bounded wait on
    that condition). How many of each arrived: (forbidden, allowed)."""
    deadline = time.monotonic() + CAMPAIGN_S

    def enough() -> bool:
        return all(observer.count(k, b"allowed") >= ALLOWED_ARRIVALS for k in allowed)

    n = 0
    while not observer.wait_for(enough, 0.02):
        assert time.monotonic() < deadline, "the allowed puts did not arrive"
        for k in forbidden:
            session.put(k, b"forbidden %d" % n)
        for k in allowed:
            session.put(k, b"allowed %d" % n)
        n += 1
    for k in forbidden:  # one more round after the condition: none of these arrive either
        session.put(k, b"forbidden last")
    for k in allowed:
        session.put(k, b"allowed last")
    observer.wait_for(lambda: all(observer.count(k, b"allowed last") for k in allowed), CAMPAIGN_S)
    with observer.cond:
        return (
            {k: observer.count(k, b"forbidden") for k in forbidden},
            {k: observer.count(k, b"allowed") for k in allowed},
        )


def _own_token_only(
    connect: Callable[..., zenoh.Session], name: str, own: str, others: list[str]
) -> tuple[set[str], set[str]]:
    """``name``'s credential declares the other ids' tokens, then its own (if any); what an
    agent's liveliness subscriber and a liveliness query see once the last one is visible."""
    watcher = connect("agent0")  # what the agents see: they pick their edge from these tokens
    seen = Seen()
    sub = watcher.liveliness().declare_subscriber(K.edge_alive_pattern(FLEET), seen.token,
                                                  history=True)  # fmt: skip
    session = connect(name)
    tokens = [session.liveliness().declare_token(K.edge_alive_key(FLEET, e)) for e in others]
    if own:
        tokens.append(session.liveliness().declare_token(K.edge_alive_key(FLEET, own)))
        own_key = K.edge_alive_key(FLEET, own)
        assert seen.wait_for(lambda: own_key in seen.tokens, CAMPAIGN_S), seen.tokens
    # A liveliness query can reach the router before the token's route does (seen on a loaded
    # CI host: an empty answer right after the subscriber saw the token): ask again, bounded.
    queried: set[str] = set()
    deadline = time.monotonic() + CAMPAIGN_S
    while True:
        queried = {
            str(r.ok.key_expr)
            for r in watcher.liveliness().get(K.edge_alive_pattern(FLEET), timeout=10)
            if r.ok is not None
        }
        if not own or K.edge_alive_key(FLEET, own) in queried or time.monotonic() > deadline:
            break
        threading.Event().wait(0.1)  # a pause between bounded retries, not an assertion's wait
    with seen.cond:
        subscribed = set(seen.tokens)
    for t in tokens:
        t.undeclare()
    sub.undeclare()
    return subscribed, queried


@needs_openssl
def test_each_edge_replica_may_declare_only_its_own_token_and_status(
    observed_tls_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    tls = observed_tls_dir
    monkeypatch.chdir(tls)
    alive = {e: K.edge_alive_key(FLEET, e) for e in ("edge-1", "edge-2", "edge-9")}
    with _acl_router(tls, tmp_path) as connect:
        # edge-1's credential: edge-2's token (a live replica's) and edge-9's (none), then its own.
        sub_1, query_1 = _own_token_only(connect, "edge-1", "edge-1", ["edge-2", "edge-9"])
        # The same observer does see edge-2's token from edge-2's own credential.
        sub_2, query_2 = _own_token_only(connect, "edge-2", "edge-2", ["edge-1"])
        observer = Seen()
        connect("observer").declare_subscriber(f"{K.PREFIX}/**", observer.sample)
        edge_1 = connect("edge-1")
        forbidden, allowed = _campaign(
            edge_1,
            [K.edge_status_key(FLEET, "edge-2")],
            # It may still reply to any agent (a replica serves whichever agents it is given).
            [K.edge_status_key(FLEET, "edge-1"), K.result_key(FLEET, 1), K.error_key(FLEET, 2)],
            observer,
        )
    print(
        f"[reliability] ACL replicas: edge-1's credential: tokens seen {sorted(sub_1)} (queried"
        f" {sorted(query_1)}); edge-2's: {sorted(sub_2)}; edge-1 putting edge-2's status:"
        f" {forbidden}, allowed arrivals {allowed}"
    )
    assert sub_1 == query_1 == {alive["edge-1"]}
    assert sub_2 == query_2 == {alive["edge-2"]}
    assert set(forbidden.values()) == {0}
    assert min(allowed.values()) >= ALLOWED_ARRIVALS


@needs_openssl
def test_the_sim_may_publish_only_its_robots_measurements_and_status(
    observed_tls_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    tls = observed_tls_dir
    monkeypatch.chdir(tls)
    with _acl_router(tls, tmp_path) as connect:
        sub, query = _own_token_only(connect, "sim", "", ["edge-1", "edge-2"])
        observer = Seen()
        obs = connect("observer")
        obs.declare_subscriber(f"{K.PREFIX}/**", observer.sample)
        obs.declare_subscriber(f"{S.SIM_PREFIX}/**", observer.sample)
        forbidden, allowed = _campaign(
            connect("sim"),
            [
                S.command_key(FLEET, 0),  # drive a robot as if it were its agent
                S.measurement_key(FLEET, 3),  # a robot outside the fleet
                K.result_key(FLEET, 1),  # a forged result
                K.step_key(FLEET, 1),  # a step in agent 1's name
                K.register_key(FLEET, 1),
                K.register_ack_key(FLEET, 1),
                K.edge_status_key(FLEET, "edge-1"),
            ],
            [*(S.measurement_key(FLEET, i) for i in range(3)), S.status_key(FLEET)],
            observer,
        )
    print(
        f"[reliability] ACL sim: edge tokens seen {sorted(sub | query)}; forbidden puts"
        f" arriving {forbidden}; allowed arrivals {allowed}"
    )
    assert sub == query == set()
    assert set(forbidden.values()) == {0}
    assert min(allowed.values()) >= ALLOWED_ARRIVALS

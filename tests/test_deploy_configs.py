"""deploy/: every configuration loads; the TLS + ACL example really runs and really denies."""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from heform.supervisor import free_port, port_accepting, wait_for
from runtime.zenoh_config import ZenohConfigError, ZenohOptions, build_config, open_session

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"
TLS_ACL = DEPLOY / "tls-acl"
PY = [sys.executable, "-m", "heform"]
CONFIGS = sorted(DEPLOY.rglob("*.json5"))
# Bound of every wait (TLS handshakes and ACL-filtered declarations are slow on a busy host).
WAIT_S = 30.0
needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl missing")


def test_there_are_configs() -> None:
    names = {p.relative_to(DEPLOY).as_posix() for p in CONFIGS}
    assert {"loopback.json5", "multi-host.json5", "tls-acl/router.json5"} <= names
    assert {f"tls-acl/agent{i}.json5" for i in range(3)} <= names
    assert {"tls-acl/edge-1.json5", "tls-acl/edge-2.json5", "tls-acl/sim.json5"} <= names


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.relative_to(DEPLOY).as_posix())
def test_every_config_loads(path: Path) -> None:
    zenoh.Config.from_file(str(path))
    mode = "router" if path.name == "router.json5" else "client"
    cfg = build_config(ZenohOptions(config_file=path), mode)
    assert cfg.get_json("scouting/multicast/enabled") == "false"


@needs_openssl
def test_make_certs_script(tls_dir: Path) -> None:
    certs = tls_dir / "certs"
    for name in ("router", "edge-1", "edge-2", "sim", "agent0", "agent1", "agent2"):
        assert (certs / f"{name}.pem").is_file()
        assert (certs / f"{name}-key.pem").stat().st_mode & 0o077 == 0
        argv = ["openssl", "verify", "-CAfile", str(certs / "ca.pem"), str(certs / f"{name}.pem")]
        r = subprocess.run(argv, capture_output=True, text=True)
        assert r.returncode == 0, r.stdout + r.stderr


@needs_openssl
def test_tls_acl_router_starts_and_enforces_the_acl(
    tls_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    port = free_port()
    endpoint = f"tls/localhost:{port}"
    log = tls_dir / "router.log"
    with open(log, "wb") as fh:
        router = subprocess.Popen(
            [*PY, "router", "--zenoh-config", "router.json5", "--listen", f"tls/127.0.0.1:{port}"],
            cwd=tls_dir, stdout=fh, stderr=subprocess.STDOUT,
        )  # fmt: skip
    sessions: list[zenoh.Session] = []

    def connect(name: str, config: Path | None = None, timeout_s: float = WAIT_S) -> zenoh.Session:
        opts = ZenohOptions(connect=(endpoint,), config_file=config or tls_dir / f"{name}.json5")
        s = open_session(opts, timeout_s=timeout_s)
        sessions.append(s)
        return s

    try:
        wait_for(lambda: port_accepting("127.0.0.1", port), 30, "tls router",
                 alive=lambda: router.poll() is None)  # fmt: skip
        monkeypatch.chdir(tls_dir)  # the example's certificate paths are relative to its directory
        edge, agent0, agent1 = connect("edge-1"), connect("agent0"), connect("agent1")
        got: dict[str, list[bytes]] = {"edge": [], "agent1": [], "agent0": [], "spy": []}
        cond = threading.Condition()

        def keep(tag: str) -> Callable[[zenoh.Sample], None]:
            def cb(sample: zenoh.Sample) -> None:
                with cond:
                    got[tag].append(sample.payload.to_bytes())
                    cond.notify_all()

            return cb

        def seen(tag: str, payload: bytes) -> Callable[[], bool]:
            return lambda: payload in got[tag]

        subs = [
            edge.declare_subscriber("heform/default/agent/*/step", keep("edge")),
            agent1.declare_subscriber("heform/default/agent/1/result", keep("agent1")),
            agent0.declare_subscriber("heform/default/agent/0/result", keep("agent0")),
            # agent 0 tries to read agent 1's results: the router must not forward them
            agent0.declare_subscriber("heform/default/agent/1/result", keep("spy")),
        ]
        own = agent0.declare_publisher("heform/default/agent/0/step")
        forged = agent0.declare_publisher("heform/default/agent/1/step")
        to_agent1 = edge.declare_publisher("heform/default/agent/1/result")
        to_agent0 = edge.declare_publisher("heform/default/agent/0/result")
        # Subscriptions propagate asynchronously: re-send the allowed messages until they arrive.
        deadline = time.monotonic() + WAIT_S
        with cond:
            while not (got["edge"] and got["agent1"] and got["agent0"]):
                assert time.monotonic() < deadline, got
                own.put(b"warm-up")
                to_agent1.put(b"warm-up")
                to_agent0.put(b"warm-up")
                cond.wait(0.05)
        # Now the forbidden messages, each followed by an allowed fence on the same path: a
        # forwarded forbidden message would arrive before its fence (per-path FIFO).
        forged.put(b"agent0-forged")
        own.put(b"fence-edge")
        to_agent1.put(b"for-agent1")
        to_agent0.put(b"fence-agent0")
        with cond:
            assert cond.wait_for(seen("edge", b"fence-edge"), WAIT_S), got
            assert cond.wait_for(seen("agent0", b"fence-agent0"), WAIT_S), got
            assert cond.wait_for(seen("agent1", b"for-agent1"), WAIT_S), got
            assert b"agent0-forged" not in got["edge"]  # no impersonation
            assert not got["spy"]  # results only reach their own agent
        for s in subs:
            s.undeclare()
        bad = tls_dir / "bad.json5"
        bad.write_text((tls_dir / "agent0.json5").read_text().replace(
            "example-agent0-password", "wrong-password"))  # fmt: skip
        with pytest.raises(ZenohConfigError):
            connect("bad", bad, timeout_s=0.5)
    finally:
        for s in sessions:
            s.close()
        router.send_signal(signal.SIGTERM)
        rc = router.wait(15)
        print(log.read_text()[-3000:])  # shown by pytest only when the test fails
    assert rc == 0, log.read_text()
    assert not port_accepting("127.0.0.1", port)

"""Several hosts: router, edge, each robot's agent, the world and an observer each in a network
namespace of its own, joined by veth pairs to a bridge in the router's namespace, addresses in
the RFC 2544 benchmarking range 198.18.0.0/24 (never routed beyond these namespaces). The
formation runs across them exactly as on loopback.

Needs root and ``ip netns``; skipped with the reason otherwise. Namespaces are created per run
(named after this process) and deleted afterwards, also when the test fails.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Final

import pytest

SUBNET: Final[str] = "198.18.0"  # RFC 2544 test range: no real host lives there
ROUTER_IP: Final[str] = f"{SUBNET}.1"
PORT: Final[int] = 7447
HOSTS: Final[tuple[str, ...]] = ("edge", "robot0", "robot1", "robot2", "world", "observer")
LINK_DELAY_MS: Final[float] = 1.0  # per link, when the kernel has netem
# Names this test gives its namespaces: hf<pid><role>.
STALE_RE: Final[re.Pattern[str]] = re.compile(r"^hf(\d+)(r|ee|r[0-2]|wd|or)$")


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30, check=check)


def _netns_unavailable() -> str | None:
    """Why network namespaces cannot be used here, or None."""
    if sys.platform != "linux":
        return "network namespaces are Linux only"
    if os.geteuid() != 0:
        return "needs root for ip netns (network namespaces)"
    if shutil.which("ip") is None:
        return "the ip tool (iproute2) is not installed"
    probe = f"hfprobe{os.getpid()}"
    r = _ip("netns", "add", probe, check=False)
    if r.returncode != 0:
        return f"ip netns add failed: {r.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


def _sweep_stale() -> None:
    """Delete namespaces of this test left by a run that was killed before its cleanup."""
    listed = _ip("netns", "list", check=False).stdout.split()
    for ns in listed:
        m = STALE_RE.match(ns)
        if m is None:
            continue
        try:
            os.kill(int(m.group(1)), 0)
        except ProcessLookupError:
            _ip("netns", "del", ns, check=False)
        except PermissionError:
            pass  # that pid lives: maybe another run's


@contextlib.contextmanager
def namespaced_network() -> Iterator[tuple[dict[str, str], dict[str, str], bool]]:
    """Namespaces (role → name), addresses (role → IP) and whether links are delayed."""
    _sweep_stale()
    tag = f"hf{os.getpid() % 100000}"
    router = f"{tag}r"
    names = {"router": router, **{h: f"{tag}{h[:1]}{h[-1]}" for h in HOSTS}}
    addrs = {"router": ROUTER_IP}
    created: list[str] = []
    delayed = True
    try:
        for ns in names.values():
            _ip("netns", "add", ns)
            created.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        _ip("-n", router, "link", "add", "br0", "type", "bridge")
        _ip("-n", router, "addr", "add", f"{ROUTER_IP}/24", "dev", "br0")
        _ip("-n", router, "link", "set", "br0", "up")
        for k, host in enumerate(HOSTS):
            ns = names[host]
            addrs[host] = f"{SUBNET}.{10 + k}"
            _ip("-n", router, "link", "add", f"p{k}", "type", "veth", "peer", "name", "eth0",
                "netns", ns)  # fmt: skip
            _ip("-n", router, "link", "set", f"p{k}", "master", "br0", "up")
            _ip("-n", ns, "addr", "add", f"{addrs[host]}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
            tc = subprocess.run(
                ["ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", "eth0", "root",
                 "netem", "delay", f"{LINK_DELAY_MS}ms"],
                capture_output=True, text=True, timeout=30,
            )  # fmt: skip
            delayed = delayed and tc.returncode == 0
        yield names, addrs, delayed
    finally:
        for ns in reversed(created):  # deleting a namespace deletes its links
            _ip("netns", "del", ns, check=False)


def _netns_of(pid: int) -> int:
    return os.stat(f"/proc/{pid}/ns/net").st_ino


OBSERVER_CODE: Final[str] = """
import json, sys, time, zenoh
from runtime.zenoh_config import ZenohOptions, open_session
from protocol import keys as K, sim_messages as S
endpoint, out = sys.argv[1], sys.argv[2]
s = open_session(ZenohOptions(connect=(endpoint,)), timeout_s=30)
fh = open(out, "a", buffering=1)
def emit(kind, key):
    fh.write(json.dumps({"t": time.monotonic(), "kind": kind, "key": str(key)}) + "\\n")
subs = [
    s.liveliness().declare_subscriber(K.edge_alive_pattern("default"),
                                      lambda x: emit("token", x.key_expr), history=True),
    s.declare_subscriber("heform/default/agent/*/register_ack", lambda x: emit("ack", x.key_expr)),
    s.declare_subscriber(S.status_key("default"), lambda x: emit("sim", x.key_expr)),
]
emit("ready", endpoint)
import signal, threading
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())
stop.wait()
s.close()
"""


def _events(path: Path) -> list[dict[str, object]]:
    try:
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except (OSError, ValueError):
        return []


def test_formation_across_namespaced_hosts(tmp_path: Path) -> None:
    reason = _netns_unavailable()
    if reason is not None:
        pytest.skip(reason)
    from live_fleet import PY, Fleet, assert_converged, baseline, wait_until

    base = baseline()
    with namespaced_network() as (names, addrs, delayed):
        endpoint = f"tcp/{ROUTER_IP}:{PORT}"
        role_ns = {"router": names["router"], "edge-1": names["edge"], "sim": names["world"],
                   **{f"agent{i}": names[f"robot{i}"] for i in range(3)}}  # fmt: skip
        f = Fleet(tmp_path, host=ROUTER_IP, listen_host="0.0.0.0",
                  prefix=lambda name: ["ip", "netns", "exec", role_ns[name]])  # fmt: skip
        events = tmp_path / "observer.jsonl"
        observer: subprocess.Popen[bytes] | None = None
        try:
            f.start_router(port=PORT)
            with open(tmp_path / "observer.log", "wb") as log:
                observer = subprocess.Popen(
                    ["ip", "netns", "exec", names["observer"], PY[0], "-c", OBSERVER_CODE,
                     endpoint, str(events)],
                    stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                )  # fmt: skip

            def seen(kind: str, suffix: str = "") -> bool:
                return any(e["kind"] == kind and str(e["key"]).endswith(suffix)
                           for e in _events(events))  # fmt: skip

            wait_until(lambda: seen("ready"), 60, "observer connected across the bridge")
            edge = f.spawn("edge-1", ["edge", "--connect", endpoint, "--log-level", "INFO",
                                      "--signing-key", str(f.signing_key)])  # fmt: skip
            wait_until(lambda: seen("token", "edge-1/alive") or not edge.alive(), 60, "edge")
            assert edge.alive(), edge.tail()
            for i in range(3):
                f.start_agent(i)
            wait_until(lambda: all(seen("ack", f"agent/{i}/register_ack") for i in range(3)),
                       60, "agents registered")  # fmt: skip
            sim = f.spawn("sim", ["sim", "--connect", endpoint, "--lockstep", "--duration", "30",
                                  "--seed", "0", "--rerun", "off",
                                  "--state-out", str(tmp_path / "sim_state.json")])  # fmt: skip
            wait_until(lambda: seen("sim") or not sim.alive(), 60, "sim running")
            # Every process lives in its own namespace; the router sees one peer per host.
            inodes = {name: _netns_of(p.pid) for name, p in f.procs.items()}
            conns = subprocess.run(
                ["ip", "netns", "exec", names["router"], "ss", "-Htn", "state", "established",
                 f"sport = :{PORT}"], capture_output=True, text=True, timeout=30,
            ).stdout  # fmt: skip
            peers = {line.split()[-1].rsplit(":", 1)[0] for line in conns.splitlines() if line}
            t0 = time.monotonic()
            out = f.finish()
            wall = time.monotonic() - t0
        finally:
            f.close()
            if observer is not None:
                observer.terminate()
                try:
                    observer.wait(15)
                except subprocess.TimeoutExpired:
                    observer.kill()
                    observer.wait(15)
    print(
        f"[reliability] multi-host: {len(names)} namespaces, peers at the router {sorted(peers)},"
        f" link delay {f'{LINK_DELAY_MS:g} ms' if delayed else 'none (no netem)'},"
        f" latency p50/p99 {out['latency_p50_ms']:.2f}/{out['latency_p99_ms']:.2f} ms,"
        f" run {wall:.1f} s, mu_hat {out['mu_hat_final']}"
    )
    assert len(set(inodes.values())) == len(inodes), inodes  # no two share a host
    assert _netns_of(os.getpid()) not in inodes.values()
    want = {addrs[h] for h in HOSTS}
    assert want <= peers, (want, peers)
    assert out["steps"] == 300 and out["missed_deadlines"] == 0
    for label, mu in base["mu_hat_final"].items():  # lockstep: the same run as on loopback
        assert abs(out["mu_hat_final"][label] - mu) < 1e-3
    assert_converged(out)
    leftover = _ip("netns", "list").stdout
    assert not any(ns in leftover for ns in names.values()), leftover

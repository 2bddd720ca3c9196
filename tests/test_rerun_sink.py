"""runtime.rerun_sink: mode parsing, recording ids, save paths, entity paths read back from .rrd."""

from __future__ import annotations

import argparse
import socket
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from runtime.rerun_sink import (
    APP_ID,
    RECORDING_ID_ENV,
    RERUN_MODE_ENV,
    RerunMode,
    RerunModeError,
    add_rerun_arguments,
    agent_path,
    edge_color,
    mode_from_args,
    open_recording,
    parse_rerun_mode,
    rerun_binary,
    resolve_recording_id,
    save_path_for,
    start_web_viewer,
)


def entity_paths(path: Path) -> set[str]:
    """Entity paths of the first recording in an .rrd file (leading '/' removed)."""
    return {c.entity_path.lstrip("/") for c in RrdReader(path).stream()}


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("spawn", RerunMode("spawn")),
        ("web", RerunMode("web")),
        ("web:0", RerunMode("web", web_port=0)),
        (" WEB:9090 ", RerunMode("web", web_port=9090)),
        ("save:out/run.rrd", RerunMode("save", path=Path("out/run.rrd"))),
        ("connect", RerunMode("connect")),
        (
            "connect:rerun+http://127.0.0.1:9876/proxy",
            RerunMode("connect", url="rerun+http://127.0.0.1:9876/proxy"),
        ),
        ("off", RerunMode("off")),
        ("auto", RerunMode("auto")),
    ],
)
def test_parse_valid_modes(text: str, expected: RerunMode) -> None:
    """Each documented form parses, and its text form parses back to the same mode."""
    mode = parse_rerun_mode(text)
    assert mode == expected
    assert parse_rerun_mode(str(mode)) == mode


@pytest.mark.parametrize(
    "text",
    ["", "bogus", "save", "save:", "save:  ", "web:abc", "web:70000", "web:-1", "spawn:1",
     "off:x", "connect:http://127.0.0.1:9876", "file:x.rrd"],
)  # fmt: skip
def test_parse_invalid_modes(text: str) -> None:
    """Anything else is a RerunModeError (a ValueError) naming the problem."""
    with pytest.raises(RerunModeError):
        parse_rerun_mode(text)


def test_auto_resolves_by_display() -> None:
    """auto → spawn with $DISPLAY or $WAYLAND_DISPLAY, web without."""
    auto = RerunMode("auto")
    assert auto.resolved({"DISPLAY": ":0"}).kind == "spawn"
    assert auto.resolved({"WAYLAND_DISPLAY": "wayland-0"}).kind == "spawn"
    assert auto.resolved({"DISPLAY": ""}).kind == "web"
    assert auto.resolved({}).kind == "web"
    assert RerunMode("off").resolved({"DISPLAY": ":0"}).kind == "off"


def test_recording_id_precedence() -> None:
    """The flag, else the environment variable, else a fresh UUID each time."""
    assert resolve_recording_id("flag", {RECORDING_ID_ENV: "env"}) == "flag"
    assert resolve_recording_id(None, {RECORDING_ID_ENV: "env"}) == "env"
    a, b = resolve_recording_id(None, {}), resolve_recording_id("", {})
    assert a != b and len(a) == 36


def test_save_paths() -> None:
    """The sim writes PATH; process NAME writes PATH with .NAME before the suffix."""
    assert save_path_for("out/run.rrd") == Path("out/run.rrd")
    assert save_path_for("out/run.rrd", "agent1") == Path("out/run.agent1.rrd")
    assert save_path_for("out/run", "agent2") == Path("out/run.agent2.rrd")


def test_flags_and_environment_default() -> None:
    """--rerun parses to a RerunMode; bad values are usage errors; default from $HEFORM_RERUN."""
    parser = argparse.ArgumentParser()
    add_rerun_arguments(parser)
    args = parser.parse_args(["--rerun", "save:x.rrd", "--rerun-recording-id", "r"])
    assert mode_from_args(args) == RerunMode("save", path=Path("x.rrd"))
    assert args.rerun_recording_id == "r"
    with pytest.raises(SystemExit):
        parser.parse_args(["--rerun", "nonsense"])
    empty = parser.parse_args([])
    assert mode_from_args(empty, {RERUN_MODE_ENV: "off"}) == RerunMode("off")
    assert mode_from_args(empty, {}) == RerunMode("auto")


def test_off_sink_logs_nothing() -> None:
    """Mode off: a disabled sink whose helpers are no-ops."""
    with open_recording(APP_ID, "x", "off") as sink:
        assert not sink.enabled
        sink.log_robots(0, 0.0, np.zeros((3, 2)), 0.15)
        sink.log_agent(0, 0.0, 0, mu_hat={"1-2": 0.1}, latency_ms=1.0)


def test_saved_recording_has_expected_entities(tmp_path: Path) -> None:
    """World and agent helpers land on the documented entity paths, in one shared recording."""
    target = tmp_path / "run.rrd"
    p = np.array([[0.0, 0.8], [-0.4, 0.0], [0.4, 0.0]])
    edges = [(0, 1), (1, 2), (2, 0)]
    with open_recording(APP_ID, "shared-id", f"save:{target}") as sim:
        assert sim.save_path == target
        sim.setup_world(3)
        for t in range(3):
            sim.log_robots(t, 0.1 * t, p + 0.01 * t, 0.15)
            sim.log_edges(t, 0.1 * t, p, edges, [0.1, 0.0, -0.02])
            for i in range(3):
                sim.log_lidar(t, 0.1 * t, i, p + 0.1)
    with open_recording(APP_ID, "shared-id", f"save:{target}", process="agent1") as agent:
        assert agent.save_path == tmp_path / "run.agent1.rrd"
        # Logged from another thread: the helper must set that thread's time itself.
        worker = threading.Thread(
            target=agent.log_agent,
            args=(5, 0.5, 0),
            kwargs={
                "mu_hat": {"1-2": 0.1},
                "mu_hat_plain": {"1-2": 0.1},
                "distance_error": {"1-2": 0.0, "3-1": 0.01},
                "noise_bits": 12.0,
                "latency_ms": 3.5,
            },
        )
        worker.start()
        worker.join()
    world = entity_paths(target)
    assert {"world", "world/robots", "world/edges"} <= world
    assert {f"world/trails/{i}" for i in (1, 2, 3)} <= world
    assert {f"world/lidar/{i}" for i in (1, 2, 3)} <= world
    agents = entity_paths(agent.save_path)
    assert {
        "agent/1/mu_hat/1-2",
        "agent/1/mu_hat_plain/1-2",
        "agent/1/distance_error/1-2",
        "agent/1/distance_error/3-1",
        "agent/1/noise_bits",
        "agent/1/latency_ms",
    } <= agents
    for path in (target, agent.save_path):
        (store,) = RrdReader(path).recordings()
        assert store.recording_id == "shared-id" and store.application_id == APP_ID
    merged = tmp_path / "all.rrd"
    subprocess.run(
        [rerun_binary(), "rrd", "merge", str(target), str(agent.save_path), "-o", str(merged)],
        check=True,
        capture_output=True,
        timeout=60,
    )
    (store,) = RrdReader(merged).recordings()
    assert store.recording_id == "shared-id"
    assert world | agents <= entity_paths(merged)
    chunk = next(
        c for c in RrdReader(agent.save_path).stream() if c.entity_path.endswith("latency_ms")
    )
    batch = chunk.to_record_batch()
    assert batch.column("step").to_pylist() == [5]
    assert batch.column("Scalars:scalars").to_pylist() == [[3.5]]


def test_entity_path_and_colour_helpers() -> None:
    """1-based agent numbers in paths; edge colour from green (0) to red (≥ 0.1 m)."""
    assert agent_path(0, "mu_hat", "1-2") == "agent/1/mu_hat/1-2"
    assert agent_path(2, "latency_ms") == "agent/3/latency_ms"
    assert edge_color(0.0) == (0, 200, 0)
    assert edge_color(-0.5) == edge_color(0.1) == (255, 0, 0)


def _listening_addresses(port: int) -> set[str]:
    """Local addresses (hex, /proc/net/tcp form) listening on ``port``."""
    out = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, hexport = local.rsplit(":", 1)
            if state == "0A" and int(hexport, 16) == port:  # 0A: LISTEN
                out.add(addr)
    return out


def test_web_viewer_binds_loopback_only() -> None:
    """The viewer child listens on 127.0.0.1 only, and is gone after stop()."""
    viewer = start_web_viewer(0)
    try:
        assert viewer.url.startswith(f"http://127.0.0.1:{viewer.web_port}/?url=rerun%2Bhttp")
        if Path("/proc/net/tcp").exists():
            for port in (viewer.web_port, viewer.grpc_port):
                assert _listening_addresses(port) == {"0100007F"}  # 127.0.0.1
    finally:
        viewer.stop()
    with pytest.raises(OSError), socket.create_connection(("127.0.0.1", viewer.web_port), 0.5):
        pass

"""``heform up`` end to end: real processes on loopback, a random port, nothing left behind."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from heform.supervisor import DEFAULT_GRACE_S, free_port, port_accepting

PY = [sys.executable, "-m", "heform"]
PID_RE = re.compile(r"started (\S+) \(pid (\d+)\)")
# After Ctrl-C: four groups (agents, world, edge, router), each stopped within its grace
# period before it is killed, and slack for a loaded host.
STOP_WAIT_S = 4 * DEFAULT_GRACE_S + 20.0


def up(*args: str, timeout: float) -> tuple[subprocess.CompletedProcess[str], int]:
    """Run ``heform up`` on a free port; (completed process, port)."""
    port = free_port()
    r = subprocess.run(
        [*PY, "up", "--listen", f"tcp/127.0.0.1:{port}", *args],
        capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip
    return r, port


def assert_gone(stderr: str, port: int) -> None:
    """No child of the run is alive and nothing listens on its port."""
    pids = [int(p) for _, p in PID_RE.findall(stderr)]
    assert pids, stderr
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    assert not port_accepting("127.0.0.1", port)


def test_lockstep_run_converges_like_the_in_process_simulation(tmp_path: Path) -> None:
    rrd = tmp_path / "run.rrd"
    trace_file = tmp_path / "trace.json"
    r, port = up(
        "--agents", "3", "--lockstep", "--duration", "30", "--rerun", f"save:{rrd}", "--json",
        "--trace-out", str(trace_file), timeout=170,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-4000:]
    out = json.loads(r.stdout)
    assert out["steps"] == 300
    mu = out["mu_hat_final"]
    assert abs(mu["1-2"] - 0.1) < 1e-3 and abs(mu["3-1"] - 0.1) < 1e-3
    assert abs(mu["2-3"]) < 1e-3
    assert all(abs(e) < 1e-3 for e in out["distance_errors"].values())
    assert out["distance_error_final_max"] < 1e-3
    assert out["mu_hat_max_abs_diff_vs_plain"] <= 2e-3
    assert out["decrypt_errors"] == 0
    assert out["missed_deadlines"] == 0
    assert out["latency_p50_ms"] > 0 and out["latency_p99_ms"] >= out["latency_p50_ms"]
    for key in ("centroid_speed_final", "noise_bits_used_max"):
        assert isinstance(out[key], float)
    assert set(out["exit_codes"].values()) == {0}
    assert len(out["exit_codes"]) == 6  # router, edge, 3 agents, sim
    # CPU seconds by role: measured, and no more than the cores could give over the run.
    cores = os.cpu_count() or 1
    cpu = out["cpu_s"]
    assert set(cpu) == {"edge", "world", "agents"}
    assert 0 < cpu["edge"] <= cores * out["wall_time_s"]
    assert 0 < cpu["world"] <= cores * out["wall_time_s"]
    assert all(a["cpu_s"] > 0 for a in out["agents"])
    assert cpu["agents"] == pytest.approx(sum(a["cpu_s"] for a in out["agents"]), abs=1e-6)
    assert cpu["agents"] <= 3 * cores * out["wall_time_s"]
    assert rrd.is_file() and rrd.stat().st_size > 0
    # The per-step trace: t = 0…300, ends where the run's final metrics end.
    trace = json.loads(trace_file.read_text())
    assert trace["steps"] == 300
    series = trace["trace"]
    assert all(len(v) == 301 for v in series.values())
    for lab, v in mu.items():
        assert series[f"mu_hat/{lab}"][0] == 0.0
        assert series[f"mu_hat/{lab}"][-1] == pytest.approx(v, abs=1e-12)
    for lab, e in out["distance_errors"].items():
        assert series[f"distance_error/{lab}"][-1] == pytest.approx(e, abs=1e-12)
    assert series["distance_error/1-2"][0] == pytest.approx(0.1, abs=1e-9)  # the paper's start
    assert_gone(r.stderr, port)


def test_merge_trace_aligns_agents_and_world() -> None:
    # μ̂ after step t belongs at t + 1; a step without a result keeps the previous value.
    from heform.commands.up import merge_trace

    state = {"distance_error_trace": [[0.1, 0.0], [0.05, 0.01], [0.02, 0.0], [0.01, 0.0]]}
    agents = [
        {"mu_hat_trace": {"edges": ["1-2"], "t": [0, 2], "mu_hat": [[0.02], [0.05]]}},
        None,  # an agent that wrote no metrics
        {"mu_hat_trace": {"edges": [], "t": [0, 1, 2], "mu_hat": [[], [], []]}},
    ]
    got = merge_trace(state, agents, ("1-2", "2-3"), 0.1)
    assert got["steps"] == 3
    tr = got["trace"]
    assert tr["t"] == [0.0, 0.1, 0.2, 0.3]
    assert tr["distance_error/2-3"] == [0.0, 0.01, 0.0, 0.0]
    assert tr["mu_hat/1-2"] == [0.0, 0.02, 0.02, 0.05]
    assert "mu_hat/2-3" not in tr
    assert merge_trace(None, agents, ("1-2",), 0.1)["steps"] == 0


def test_agent_count_must_match_the_graph() -> None:
    r, port = up("--agents", "4", timeout=60)
    assert r.returncode == 2
    assert "--agents 4" in r.stderr and "3 agents" in r.stderr
    assert not port_accepting("127.0.0.1", port)


def test_ctrl_c_stops_every_process(tmp_path: Path) -> None:
    port = free_port()
    proc = subprocess.Popen(
        [*PY, "up", "--listen", f"tcp/127.0.0.1:{port}", "--duration", "600", "--rerun", "off",
         "--world", "kinematic"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    lines: list[str] = []
    running = threading.Event()

    def read() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line)
            if "running" in line:
                running.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert running.wait(120), "".join(lines)
        proc.send_signal(signal.SIGINT)
        try:
            rc = proc.wait(STOP_WAIT_S)
        except subprocess.TimeoutExpired:
            # The supervisor's progress lines name the child that held the stop up.
            pytest.fail(f"still running {STOP_WAIT_S:g} s after SIGINT:\n{''.join(lines)}")
    finally:
        if proc.poll() is None:
            proc.kill()
    reader.join(10)
    assert rc == 130, "".join(lines)
    assert_gone("".join(lines), port)


@pytest.mark.slow
def test_real_time_paper_triangle_runs_on_the_wall_clock() -> None:
    """Ts = 0.1 s on the wall clock for 60 s with the paper preset.

    Whether every deadline is met is a speed figure of this 2-core machine, so it is measured
    by `heform bench scale --live 60` (docs/performance.md), not asserted here; the test
    checks the run itself: 60 s of steps, missed deadlines counted, correct decryptions.
    """
    r, port = up("--duration", "60", "--rerun", "off", "--json", timeout=300)
    assert r.returncode == 0, r.stderr[-4000:]
    out = json.loads(r.stdout)
    assert out["steps"] >= 590
    assert isinstance(out["missed_deadlines"], int) and out["missed_deadlines"] >= 0
    assert out["missed_deadlines"] == sum(a["missed_deadlines"] for a in out["agents"])
    assert out["decrypt_errors"] == 0
    assert_gone(r.stderr, port)


def test_an_unwritable_trace_path_is_refused_before_the_run(tmp_path: Path) -> None:
    # A directory, and a file below a regular file: refused at once, nothing started.
    blocker = tmp_path / "file"
    blocker.write_text("")
    for bad in (tmp_path, blocker / "trace.json"):
        r, port = up("--lockstep", "--duration", "1", "--trace-out", str(bad), timeout=60)
        assert r.returncode == 2, r.stderr
        assert "cannot write the trace" in r.stderr and "started" not in r.stderr
        assert not port_accepting("127.0.0.1", port)

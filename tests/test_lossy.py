"""Lossy and slow links: agents drop / delay a fraction of their step messages
(``heform agent --drop-rate --delay-ms --fault-seed``, agent_client/faults.py) and the
formation still converges, within the bounds docs/reliability.md states.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Final

import pytest

from agent_client.faults import FaultConfig, FaultyPublisher, faults_from_args, wrap

DROP_RATE: Final[float] = 0.1
STEPS: Final[int] = 300
# Lockstep: a lost step costs this deadline (the world waits), so keep it short.
LOCKSTEP_DEADLINE_MS: Final[float] = 200.0
# Convergence bounds under 10 % loss (docs/reliability.md), with margin over the measured.
LOSSY_TOL_MU: Final[float] = 1e-3
LOSSY_TOL_D: Final[float] = 1e-3


class _Recorder:
    """A stand-in publisher that records what reaches it, and when."""

    def __init__(self) -> None:
        self.got: list[tuple[float, bytes]] = []
        self.lock = threading.Lock()
        self.undeclared = False

    def put(self, payload: bytes) -> None:
        with self.lock:
            self.got.append((time.monotonic(), payload))

    def undeclare(self) -> None:
        self.undeclared = True


def _report(what: str, **figures: object) -> None:
    print(f"[reliability] {what}: " + ", ".join(f"{k}={v}" for k, v in figures.items()))


# -- the injector, in process ----------------------------------------------------------------


def test_drop_rate_is_the_fraction_dropped_and_reproducible() -> None:
    runs = []
    for _ in range(2):
        rec = _Recorder()
        pub = FaultyPublisher(rec, FaultConfig(drop_rate=DROP_RATE, seed=42))
        for i in range(10_000):
            pub.put(i.to_bytes(4, "little"))
        runs.append([p for _, p in rec.got])
        assert pub.stats()["dropped"] + pub.stats()["sent"] == 10_000
        pub.undeclare()
        assert rec.undeclared
    assert runs[0] == runs[1]  # same seed, same decisions
    assert 900 <= 10_000 - len(runs[0]) <= 1100  # 1000 ± 3.2 σ


def test_delays_are_applied_and_undeclare_drops_what_is_left() -> None:
    rec = _Recorder()
    pub = FaultyPublisher(rec, FaultConfig(delay_ms=30.0, seed=1))
    t0 = time.monotonic()
    for i in range(5):
        pub.put(bytes([i]))
    deadline = time.monotonic() + 5
    while len(rec.got) < 5 and time.monotonic() < deadline:
        time.sleep(0.005)  # bounded poll for the timer thread's puts
    assert [p for _, p in rec.got] == [bytes([i]) for i in range(5)]  # order kept
    assert all(t - t0 >= 0.029 for t, _ in rec.got)
    pub.put(b"late")
    pub.put(b"later")
    pub.undeclare()  # still delayed: lost with the link
    assert [p for _, p in rec.got][-1] == bytes([4]) and pub.stats()["delayed"] == 7


def test_no_faults_means_the_plain_publisher() -> None:
    rec = _Recorder()
    assert wrap(rec, None) is rec and wrap(rec, FaultConfig()) is rec
    import argparse

    args = argparse.Namespace(drop_rate=0.0, delay_ms=0.0, delay_rate=1.0, delay_jitter_ms=0.0,
                              fault_seed=None)  # fmt: skip
    assert faults_from_args(args) is None
    for bad in (dict(drop_rate=1.5), dict(delay_ms=-1.0), dict(delay_rate=float("nan"))):
        with pytest.raises(ValueError):
            FaultConfig(**bad)  # type: ignore[arg-type]


# -- the live system -------------------------------------------------------------------------


def test_ten_percent_loss_in_lockstep_still_converges(tmp_path: Path) -> None:
    """Drop 10 % of steps (and delay the rest 0-20 ms): every drop is one missed deadline."""
    from live_fleet import assert_converged, baseline, fleet_dir

    base = baseline()
    with fleet_dir(tmp_path) as f:
        f.start_router()
        f.start_edge()
        f.start_agents(
            3, "--deadline-ms", str(LOCKSTEP_DEADLINE_MS), "--drop-rate", str(DROP_RATE),
            "--delay-ms", "5", "--delay-jitter-ms", "15",
            per_agent=lambda i: ["--fault-seed", str(100 + i)],
        )  # fmt: skip
        f.start_sim(duration=STEPS / 10)
        t0 = time.monotonic()
        out = f.finish()
        wall = time.monotonic() - t0
    faults = [a["faults"] for a in out["agents"]]
    dropped = [x["dropped"] for x in faults]
    missed = [a["missed_deadlines"] for a in out["agents"]]
    mu_err = max(
        abs(out["mu_hat_final"][k] - base["mu_hat_final"][k]) for k in base["mu_hat_final"]
    )
    d_err = out["distance_error_final_max"]
    _report(
        "10% loss, lockstep",
        dropped=dropped,
        missed=missed,
        late=[a["late_results"] for a in out["agents"]],
        latency_p50_ms=round(out["latency_p50_ms"], 2),
        mu_vs_baseline=f"{mu_err:.2e}",
        distance_error_max=f"{d_err:.2e}",
        wall_s=round(wall, 1),
    )
    for x in faults:
        assert 15 <= x["dropped"] <= 50, faults  # Binomial(~300, 0.1): 30 ± 3 σ
    # A lost step is a missed deadline (on a loaded host a late result is one more: reported,
    # not bounded here).
    for d, m in zip(dropped, missed, strict=True):
        assert m >= d, (dropped, missed)
    assert out["latency_p50_ms"] >= 5.0  # the injected delay is on the path
    assert_converged(out, tol_mu=LOSSY_TOL_MU, tol_d=LOSSY_TOL_D)
    assert mu_err < LOSSY_TOL_MU


def test_ten_percent_loss_in_real_time_still_converges(tmp_path: Path) -> None:
    """Ts = 0.1 s on the wall clock for 30 s with 10 % of steps lost."""
    from live_fleet import assert_converged, fleet_dir

    with fleet_dir(tmp_path) as f:
        f.start_router()
        f.start_edge()
        f.start_agents(
            3, "--drop-rate", str(DROP_RATE), lockstep=False,
            per_agent=lambda i: ["--fault-seed", str(200 + i)],
        )  # fmt: skip
        f.start_sim(duration=STEPS / 10, lockstep=False)
        out = f.finish(timeout_s=120)
    dropped = [a["faults"]["dropped"] for a in out["agents"]]
    missed = [a["missed_deadlines"] for a in out["agents"]]
    steps = [a["steps"] for a in out["agents"]]
    _report(
        "10% loss, real time",
        dropped=dropped,
        missed=missed,
        steps=steps,
        mu_hat=out["mu_hat_final"],
        distance_error_max=f"{out['distance_error_final_max']:.2e}",
        held=out["sim"]["held_steps"],
    )
    for d, m in zip(dropped, missed, strict=True):
        assert 10 <= d <= 55, dropped
        assert m >= d, (dropped, missed)  # every drop is a miss; slow steps add (reported)
    assert_converged(out, tol_mu=LOSSY_TOL_MU, tol_d=LOSSY_TOL_D)

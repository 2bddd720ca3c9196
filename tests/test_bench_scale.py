"""heform/bench/scale.py: case parsing, argument checks, and one real (short) case end to end."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from typing import Any

import pytest

from heform.bench import scale


def args_of(**over: Any) -> argparse.Namespace:
    """The bench's parsed defaults with some flags changed."""
    parser = argparse.ArgumentParser()
    scale.add_arguments(parser)
    ns = parser.parse_args([])
    for k, v in over.items():
        setattr(ns, k, v)
    return ns


@pytest.mark.parametrize(
    ("text", "want"),
    [
        ("3xpaper", (3, "paper", None)),
        ("3xpaper-N120", (3, "paper-N120", None)),
        ("30xpaper:process", (30, "paper", "process")),
        ("1xfast@N120:thread", (1, "fast@N120", "thread")),
    ],
)
def test_cases_parse(text: str, want: tuple[int, str, str | None]) -> None:
    assert scale.parse_case(text) == want


@pytest.mark.parametrize("text", ["paper", "x", "0xpaper", "-3xpaper", "3x", "3xpaper:fork"])
def test_malformed_cases_are_refused(text: str) -> None:
    with pytest.raises(ValueError, match="case"):
        scale.parse_case(text)


def test_default_cases_are_the_targets_and_one_comparison() -> None:
    keys = {(n, p) for n, p, _ in scale.DEFAULT_CASES}
    assert set(scale.TARGET_P99_MS) | scale.TARGET_NO_MISS <= keys
    assert (3, "fast@N120") in keys and (3, "fast@N120") not in scale.TARGET_P99_MS


@pytest.mark.parametrize(
    ("over", "match"),
    [
        ({"duration": 0.0}, "--duration"),
        ({"duration": -1.0}, "--duration"),
        ({"rate": 0.0}, "--rate"),
        ({"rate": 1e6}, "--rate"),
        ({"workers": 0}, "--workers"),
        ({"live": -5.0}, "--live"),
    ],
)
def test_unusable_flags_are_refused(over: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        scale.check_arguments(args_of(**over), [(3, "paper", None)])


def test_unknown_presets_and_huge_fleets_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown preset"):
        scale.check_arguments(args_of(), [(3, "no-such-set", None)])
    with pytest.raises(ValueError, match="agents exceed"):
        scale.check_arguments(args_of(), [(scale.MAX_AGENTS + 1, "paper", None)])


def test_bad_flags_exit_2_with_one_line() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "heform", "bench", "scale", "--case", "3xnope"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1].startswith("heform bench scale: error:")
    assert "Traceback" not in r.stderr


@pytest.mark.slow
def test_one_short_case_over_real_processes() -> None:
    # Router and edge as subprocesses on a free loopback port, 3 simulated agents for 2 s at
    # 10 Hz: every request answered, the checked decryption exact, the figures consistent.
    argv = [
        sys.executable, "-m", "heform", "bench", "scale",
        "--case", "3xpaper", "--duration", "2", "--json",
    ]  # fmt: skip
    r = subprocess.run(
        argv,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    report = json.loads(r.stdout)
    assert report["kind"] == "scale" and report["host"]["cpus"] >= 1
    (case,) = report["cases"]
    assert (case["agents"], case["preset"], case["N"]) == (3, "paper", 10)
    assert case["decrypt_errors"] == 0 and case["errors"] == 0
    assert case["ticks"] >= 3 * 10  # 2 s at 10 Hz for 3 agents, give or take a tick each
    assert case["results"] == case["requests"] > 0
    assert 0 < case["latency_ms_p50"] <= case["latency_ms_p99"] <= case["latency_ms_max"]
    assert case["missed_deadlines"] <= case["ticks"]
    assert 0 <= case["generator_skipped_ticks"] <= 3  # 175 kB requests: it keeps up
    assert case["warmup_s"] >= 1.0  # at least 1 s of warm-up before timing starts
    assert case["speed_gauge_ms"] > 0 and report["host"]["speed_gauge_ms"] > 0  # host speed
    assert case["target"] == "p99 <= 10 ms"
    assert case["met"] == (case["latency_ms_p99"] <= 10.0)  # the verdict is the figure's
    # 175 kB requests: below the shared-memory threshold, every put is a plain one
    assert case["shm_puts"] == 0 and case["copied_puts"] >= case["requests"]

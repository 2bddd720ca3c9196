"""runtime.zenoh_config: defaults, precedence (defaults < file < flags), sessions that open."""

from __future__ import annotations

import argparse
import json
import threading
from pathlib import Path
from typing import Final

import pytest
import zenoh

from heform.supervisor import free_port
from runtime.zenoh_config import (
    DEFAULT_ENDPOINT,
    ZenohConfigError,
    ZenohOptions,
    add_zenoh_arguments,
    build_config,
    open_session,
)


def get(cfg: zenoh.Config, key: str) -> object:
    return json.loads(cfg.get_json(key))


def test_client_defaults() -> None:
    cfg = build_config(ZenohOptions())
    assert get(cfg, "mode") == "client"
    assert get(cfg, "connect/endpoints") == [DEFAULT_ENDPOINT]
    assert get(cfg, "scouting/multicast/enabled") is False
    assert get(cfg, "scouting/gossip/enabled") is False


def test_router_defaults_listen_on_loopback() -> None:
    cfg = build_config(ZenohOptions(), mode="router")
    assert get(cfg, "mode") == "router"
    assert get(cfg, "listen/endpoints") == [DEFAULT_ENDPOINT]
    assert get(cfg, "scouting/multicast/enabled") is False


def test_flags_override_the_file_and_the_file_overrides_defaults(tmp_path: Path) -> None:
    f = tmp_path / "z.json5"
    f.write_text(
        "// a comment, as JSON5 allows\n"
        '{ mode: "peer", connect: { endpoints: ["tcp/10.0.0.1:1"] },'
        "  scouting: { multicast: { enabled: true } } }"
    )
    cfg = build_config(ZenohOptions(config_file=f))
    assert get(cfg, "mode") == "peer"  # the file's mode wins over the command's default
    assert get(cfg, "connect/endpoints") == ["tcp/10.0.0.1:1"]
    assert get(cfg, "scouting/multicast/enabled") is True  # the file said so
    assert get(cfg, "scouting/gossip/enabled") is False  # the file did not
    cfg = build_config(ZenohOptions(connect=("tcp/127.0.0.1:9",), config_file=f))
    assert get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:9"]


#: zenoh's transport shared-memory pool, and its stock size (agents keep it: agent_client/shm.py)
SHM_POOL_KEY: Final = "transport/shared_memory/transport_optimization/pool_size"
STOCK_SHM_POOL_BYTES: Final = 16 * 1024 * 1024


def test_defaults_fill_only_what_the_file_leaves_unset(tmp_path: Path) -> None:
    # Every process keeps zenoh's stock pool; a process's own defaults (the edge's receive
    # limit) apply where the file is silent and never override the file.
    stock = get(zenoh.Config(), SHM_POOL_KEY)
    assert stock == STOCK_SHM_POOL_BYTES
    assert get(build_config(ZenohOptions()), SHM_POOL_KEY) == stock
    defaults = {SHM_POOL_KEY: 80 * 1024 * 1024}
    assert (
        get(build_config(ZenohOptions(), defaults=defaults), SHM_POOL_KEY) == defaults[SHM_POOL_KEY]
    )
    f = tmp_path / "z.json5"
    f.write_text(
        "{ transport: { shared_memory: { transport_optimization: { pool_size: 4194304 } } } }"
    )
    assert (
        get(build_config(ZenohOptions(config_file=f), defaults=defaults), SHM_POOL_KEY) == 4194304
    )


def test_missing_or_broken_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ZenohConfigError, match="does not exist"):
        build_config(ZenohOptions(config_file=tmp_path / "nope.json5"))
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(ZenohConfigError, match=r"bad\.json5"):
        build_config(ZenohOptions(config_file=bad))


def test_same_flags_everywhere_and_argv_round_trip(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser)
    argv = ["--connect", "tcp/127.0.0.1:1", "--connect", "tcp/127.0.0.1:2",
            "--listen", "tcp/127.0.0.1:3", "--zenoh-config", str(tmp_path / "c.json5")]  # fmt: skip
    opts = ZenohOptions.from_args(parser.parse_args(argv))
    assert opts.connect == ("tcp/127.0.0.1:1", "tcp/127.0.0.1:2")
    assert opts.listen == ("tcp/127.0.0.1:3",)
    assert opts.to_argv() == argv


def test_a_router_and_a_client_talk_on_a_random_port() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    got = threading.Event()
    with zenoh.open(build_config(ZenohOptions(listen=(endpoint,)), mode="router")) as router:
        sub = router.declare_subscriber("heform/test/ping", lambda _s: got.set())
        with open_session(ZenohOptions(connect=(endpoint,)), timeout_s=5) as client:
            pub = client.declare_publisher("heform/test/ping")
            for _ in range(50):  # the subscription reaches the client asynchronously
                pub.put(b"x")
                if got.wait(0.1):
                    break
        sub.undeclare()
    assert got.is_set()


def test_open_session_gives_up_after_its_timeout() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nobody listens
    with pytest.raises(ZenohConfigError, match="cannot open"):
        open_session(ZenohOptions(connect=(endpoint,)), timeout_s=0.3)

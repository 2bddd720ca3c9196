"""Fixtures shared by several test modules, and the suite's tiers.

Every test is marked by where it runs, automatically (pytest_collection_modifyitems):

* ``live``: starts processes, a router or a Zenoh session (whole modules in LIVE_MODULES,
  and any test that asks for a fixture in LIVE_FIXTURES);
* ``root``: needs network namespaces (ROOT_MODULES; skips itself without root);
* ``slow`` and ``perf`` (compares timings) are set by hand where they apply.

``make check`` runs the rest (the inner loop); ``make test`` runs everything.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Final

from runtime.process import limit_blas_threads

limit_blas_threads()  # as every heform program does, before numpy loads its BLAS

import pytest  # noqa: E402

from protocol.crypto import kernels  # noqa: E402


@pytest.fixture
def restore_kernels() -> Iterator[None]:
    """Tests switch the compiled kernels off and on; leave the process as it was."""
    before = kernels.enabled()
    yield
    kernels.set_enabled(before)


#: modules whose tests start processes, routers or sessions (or read Rerun recordings of them)
LIVE_MODULES: Final = frozenset(
    {
        "test_access_control", "test_bench", "test_bench_scale", "test_bench_step",
        "test_conformance", "test_deploy_configs", "test_edge_daemon", "test_edge_limits",
        "test_faults", "test_forged_replies", "test_fuzz_edge", "test_lossy", "test_multihost",
        "test_reproduce", "test_secrets_stay_home", "test_shm", "test_sim_process",
        "test_up_e2e", "test_web_viewer", "test_zenoh_config", "test_cli_params",
        "test_rlwe_cli",
    }
)  # fmt: skip
#: fixtures that open a router or a session: a test asking for one is live
LIVE_FIXTURES: Final = frozenset({"router", "session", "tampering", "tls_dir", "sessions"})
ROOT_MODULES: Final = frozenset({"test_multihost"})


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark every test with its tier (module docstring)."""
    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1] if item.module else ""
        fixtures = set(getattr(item, "fixturenames", ()))
        if module in LIVE_MODULES or fixtures & LIVE_FIXTURES:
            item.add_marker(pytest.mark.live)
        if module in ROOT_MODULES:
            item.add_marker(pytest.mark.root)


# -- a router for the tests that need one --------------------------------------------------------

#: how long a router (or an edge) may take to accept connections on a loaded host
ROUTER_READY_S: Final = 30.0


@pytest.fixture(scope="module")
def router(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """``heform router`` on a free loopback port (scouting off); yields its endpoint.

    Stopped with SIGTERM at the end of the module: it must exit 0 and free its port.
    """
    import signal
    import subprocess
    import sys

    from heform.supervisor import free_port, port_accepting, wait_for

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    log = tmp_path_factory.mktemp("router") / "router.log"
    with open(log, "wb") as fh:
        proc = subprocess.Popen(
            [sys.executable, "-m", "heform", "router", "--listen", endpoint],
            stdout=fh,
            stderr=subprocess.STDOUT,
        )
    try:
        wait_for(
            lambda: port_accepting("127.0.0.1", port),
            ROUTER_READY_S,
            "router",
            alive=lambda: proc.poll() is None,
        )
        yield endpoint
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        code = proc.wait(15)
    assert code == 0, log.read_text()[-2000:]
    assert not port_accepting("127.0.0.1", port)


@pytest.fixture(scope="module")
def session(router: str) -> Iterator[object]:
    """The test module's own client session on :func:`router`."""
    from runtime.zenoh_config import ZenohOptions, open_session

    with open_session(ZenohOptions(connect=(router,))) as s:
        yield s


@pytest.fixture(scope="module")
def inproc_router() -> Iterator[str]:
    """A zenoh router session inside the test process on a free loopback port (scouting off)."""
    import zenoh

    from heform.supervisor import free_port
    from runtime.zenoh_config import ZenohOptions, build_config

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(build_config(ZenohOptions(listen=(endpoint,)), mode="router")):
        yield endpoint


@pytest.fixture
def tls_dir(tmp_path: Path) -> Path:
    """A copy of deploy/tls-acl with fresh test certificates from its own script."""
    import shutil
    import subprocess

    tls_acl = Path(__file__).resolve().parent.parent / "deploy" / "tls-acl"
    d = tmp_path / "tls-acl"
    shutil.copytree(tls_acl, d, ignore=shutil.ignore_patterns("certs"))
    r = subprocess.run(
        ["bash", str(d / "make-certs.sh")], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stderr
    return d

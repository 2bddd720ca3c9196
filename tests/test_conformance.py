"""The conformance suite against the project's own edge: real router and edge processes.

The router and the edge run as subprocesses on a random loopback port (scouting off); the
edge counts as ready once its liveliness token appears. The suite runs in-process against an
edge with thread workers and one with process workers, and once more as ``heform conformance
--json`` in a subprocess. Every process is torn down, and its process group checked empty.

Known deviations of the edge from docs/protocol.md are listed in :data:`KNOWN_EDGE_BUGS`; those
cases are strict xfails, so the list must shrink as soon as the edge is fixed.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import pytest
import zenoh

from heform.conformance import CASE_NAMES, CaseResult, SuiteConfig, run_suite
from heform.supervisor import free_port, port_accepting
from protocol import keys as K
from protocol.auth import EdgeSigner
from protocol.codec import decode, encode
from protocol.messages import EdgeOutput, Register, RegisterAck, StepRequest, StepResult
from protocol.wire import CiphertextBlock
from runtime.zenoh_config import ZenohOptions, build_config

# Every wait here is bounded by one of these (a hung child fails the test, never CI).
READY_S: Final[float] = 30.0
STOP_S: Final[float] = 15.0
CASE_TIMEOUT_S: Final[float] = 10.0
CLI_S: Final[float] = 60.0
POLL_S: Final[float] = 0.05

#: (worker pool, case) → what the edge does wrong; each is a strict xfail
KNOWN_EDGE_BUGS: Final[dict[tuple[str, str], str]] = {}


@dataclass
class Proc:
    """A child process and its log file."""

    name: str
    popen: subprocess.Popen[bytes]
    log: Path

    def tail(self, n: int = 30) -> str:
        """The last lines of its log (for failure messages)."""
        try:
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


def _group_empty(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


@contextlib.contextmanager
def _child(name: str, argv: list[str], log_dir: Path) -> Iterator[Proc]:
    """Run ``heform …`` in its own process group; SIGTERM, then SIGKILL, then check the group."""
    log = log_dir / f"{name}.log"
    with open(log, "wb") as out:
        popen = subprocess.Popen(
            [sys.executable, "-m", "heform", *argv],
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # own group: the edge's worker processes go with it
        )
    proc = Proc(name, popen, log)
    try:
        yield proc
    finally:
        if popen.poll() is None:
            popen.send_signal(signal.SIGTERM)
        try:
            popen.wait(STOP_S)
        except subprocess.TimeoutExpired:
            popen.kill()
            popen.wait(STOP_S)
        deadline = time.monotonic() + STOP_S
        while not _group_empty(popen.pid) and time.monotonic() < deadline:
            time.sleep(POLL_S)  # bounded poll: worker processes exit after their parent
        leftover = not _group_empty(popen.pid)
        if leftover:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(popen.pid, signal.SIGKILL)
        assert not leftover, f"{name} left processes behind in group {popen.pid}"


def _wait(condition: object, what: str, proc: Proc) -> None:
    """Poll ``condition()`` until true, failing if ``proc`` dies or READY_S passes."""
    deadline = time.monotonic() + READY_S
    while not condition():  # type: ignore[operator]
        if proc.popen.poll() is not None:
            pytest.fail(f"{what}: {proc.name} exited ({proc.popen.returncode}):\n{proc.tail()}")
        if time.monotonic() >= deadline:
            pytest.fail(f"{what}: not within {READY_S:g} s:\n{proc.tail()}")
        time.sleep(POLL_S)


@pytest.fixture(scope="module")
def log_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Where the children's logs go."""
    return tmp_path_factory.mktemp("conformance")


@dataclass(frozen=True)
class Edge:
    """A running edge: its fleet and worker pool."""

    fleet: str
    pool: str
    proc: Proc


@contextlib.contextmanager
def _edge(router: str, session: zenoh.Session, pool: str, log_dir: Path) -> Iterator[Edge]:
    """``heform edge`` for a fresh fleet; ready when its liveliness token appears."""
    fleet = f"conf-{pool}-{uuid.uuid4().hex[:8]}"
    edge_id = f"edge-{pool}"
    argv = ["edge", "--connect", router, "--fleet", fleet, "--edge-id", edge_id,
            "--pool", pool, "--workers", "2", "--status-period", "0.2"]  # fmt: skip
    alive = threading.Event()

    def on_token(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            alive.set()

    token_key = K.edge_alive_key(fleet, edge_id)
    watch = session.liveliness().declare_subscriber(token_key, on_token, history=True)
    try:
        with _child(f"edge-{pool}", argv, log_dir) as proc:
            _wait(alive.is_set, f"liveliness token {token_key}", proc)
            yield Edge(fleet, pool, proc)
    finally:
        watch.undeclare()


def _suite(session: zenoh.Session, edge: Edge, agent_base: int) -> dict[str, CaseResult]:
    config = SuiteConfig(fleet=edge.fleet, timeout_s=CASE_TIMEOUT_S, agent_base=agent_base)
    results = run_suite(session, config)
    assert [r.case for r in results] == list(CASE_NAMES)
    return {r.case: r for r in results}


@pytest.fixture(scope="module")
def thread_edge(router: str, session: zenoh.Session, log_dir: Path) -> Iterator[Edge]:
    """The edge with its default thread workers."""
    with _edge(router, session, "thread", log_dir) as edge:
        yield edge


@pytest.fixture(scope="module")
def thread_results(session: zenoh.Session, thread_edge: Edge) -> dict[str, CaseResult]:
    """The suite, in-process, against the thread-worker edge."""
    return _suite(session, thread_edge, agent_base=1000)


@pytest.fixture(scope="module")
def process_results(
    router: str, session: zenoh.Session, log_dir: Path
) -> Iterator[dict[str, CaseResult]]:
    """The suite, in-process, against an edge with worker processes (stopped afterwards)."""
    with _edge(router, session, "process", log_dir) as edge:
        yield _suite(session, edge, agent_base=1000)


def _check(pool: str, result: CaseResult, request: pytest.FixtureRequest) -> None:
    reason = KNOWN_EDGE_BUGS.get((pool, result.case))
    if reason is not None:
        request.applymarker(pytest.mark.xfail(strict=True, reason=reason))
    assert result.passed, f"{result.case}: {result.detail}"


@pytest.mark.parametrize("case", CASE_NAMES)
def test_thread_edge_conforms(
    case: str, thread_results: dict[str, CaseResult], request: pytest.FixtureRequest
) -> None:
    """Every case passes against the edge with thread workers."""
    _check("thread", thread_results[case], request)


@pytest.mark.parametrize("case", CASE_NAMES)
def test_process_edge_conforms(
    case: str, process_results: dict[str, CaseResult], request: pytest.FixtureRequest
) -> None:
    """Every case passes against the edge with worker processes."""
    _check("process", process_results[case], request)


def test_cli_json(router: str, thread_edge: Edge, thread_results: dict[str, CaseResult]) -> None:
    """``heform conformance --json``: one record per case, same verdicts, exit 0 iff all pass."""
    argv = [sys.executable, "-m", "heform", "conformance", "--connect", router,
            "--fleet", thread_edge.fleet, "--json", "--agent-base", "3000",
            "--timeout", str(CASE_TIMEOUT_S)]  # fmt: skip
    done = subprocess.run(argv, capture_output=True, text=True, timeout=CLI_S, check=False)
    records = json.loads(done.stdout)
    assert [r["case"] for r in records] == list(CASE_NAMES), done.stderr[-2000:]
    assert all(set(r) == {"case", "passed", "detail"} for r in records)
    verdicts = {r["case"]: r["passed"] for r in records}
    assert verdicts == {name: r.passed for name, r in thread_results.items()}, records
    assert done.returncode == (0 if all(verdicts.values()) else 1), done.stderr[-2000:]


def test_cli_no_edge(router: str) -> None:
    """Against a fleet nobody serves every case fails fast and the exit code says so."""
    argv = [sys.executable, "-m", "heform", "conformance", "--connect", router,
            "--fleet", f"nobody-{uuid.uuid4().hex[:8]}", "--timeout", "1"]  # fmt: skip
    done = subprocess.run(argv, capture_output=True, text=True, timeout=CLI_S, check=False)
    assert done.returncode == 1, done.stderr
    assert "edge_alive" in done.stdout and f"0/{len(CASE_NAMES)} cases passed" in done.stdout
    assert "(fleet 'nobody-" in done.stdout, done.stdout


def test_no_edge_names_the_fleet_and_the_live_edges(
    session: zenoh.Session, thread_edge: Edge
) -> None:
    """On a fleet nobody serves, edge_alive says which fleet it tried and which edges are up."""
    fleet = f"nobody-{uuid.uuid4().hex[:8]}"
    results = run_suite(session, SuiteConfig(fleet=fleet, timeout_s=0.5), cases=["register"])
    alive, register = results
    assert not alive.passed and f"(fleet {fleet!r})" in alive.detail, alive.detail
    assert f"edge-thread on fleet {thread_edge.fleet!r}" in alive.detail, alive.detail
    assert "(run with --fleet conf-" in alive.detail, alive.detail
    assert register.detail == f"not run: no live edge on fleet {fleet!r}"


class LyingEdge:
    """An in-process edge that acks honestly but answers every step with well-formed ciphertexts
    of the wrong integers (Enc(ē) where Enc(c̄1·z̄·z̃̄·ē) belongs): only decryption tells."""

    def __init__(self, session: zenoh.Session, fleet: str) -> None:
        self.session = session
        self.fleet = fleet
        self._work: queue.Queue[tuple[str, bytes] | None] = queue.Queue()
        self.signer = EdgeSigner.generate()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()
        # Zenoh runs a subscriber's callbacks serially: hand over, publish from the thread.
        self._subs = [
            session.declare_subscriber(
                K.register_pattern(fleet),
                lambda s: self._work.put(("register", s.payload.to_bytes())),
            ),
            session.declare_subscriber(
                K.step_pattern(fleet), lambda s: self._work.put(("step", s.payload.to_bytes()))
            ),
        ]
        self._token = session.liveliness().declare_token(K.edge_alive_key(fleet, "liar"))

    def _put(
        self, key: str, data: bytes, kind: str, agent: int, ksid: str, seq: int | None
    ) -> None:
        # A lying edge holds its key: its replies are validly signed, only decryption tells.
        att = self.signer.attachment(self.fleet, kind, agent, ksid, seq, data)
        self.session.put(
            key, data, congestion_control=zenoh.CongestionControl.BLOCK, attachment=att
        )

    def _serve(self) -> None:
        while (item := self._work.get()) is not None:
            kind, payload = item
            if kind == "register":
                reg = decode(payload, Register)
                ack = RegisterAck(agent_id=reg.agent_id, key_set_id=reg.key_set_id, edge_id="liar")
                self._put(
                    K.register_ack_key(self.fleet, reg.agent_id),
                    encode(ack),
                    "register_ack",
                    reg.agent_id,
                    reg.key_set_id,
                    None,
                )
                continue
            req = decode(payload, StepRequest)

            def pair(b: CiphertextBlock) -> CiphertextBlock:
                return b.model_copy(update={"shape": (2,), "data": b.data * 2})

            edges = tuple(
                EdgeOutput(
                    edge=e.edge,
                    gradient=pair(e.e),
                    compensation=None if e.estimator is None else pair(e.estimator.mu),
                    xi_next=None if e.estimator is None else e.estimator.xi,
                )
                for e in req.edges
            )
            res = StepResult(agent_id=req.agent_id, seq=req.seq, edge_id="liar", eval_ms=0.0,
                             edges=edges)  # fmt: skip
            self._put(
                K.result_key(self.fleet, req.agent_id),
                encode(res),
                "result",
                req.agent_id,
                req.key_set_id,
                req.seq,
            )

    def close(self) -> None:
        """Undeclare everything and stop the thread."""
        for sub in self._subs:
            sub.undeclare()
        self._token.undeclare()
        self._work.put(None)
        self._thread.join(STOP_S)


def test_suite_catches_wrong_results(session: zenoh.Session) -> None:
    """Against an edge whose results are well-formed but wrong, the step cases fail."""
    fleet = f"liar-{uuid.uuid4().hex[:8]}"
    liar = LyingEdge(session, fleet)
    try:
        steps = ["step_evolve", "step_refresh", "concurrent_agents"]
        config = SuiteConfig(fleet=fleet, timeout_s=CASE_TIMEOUT_S)
        results = {r.case: r for r in run_suite(session, config, cases=steps)}
    finally:
        liar.close()
    assert results["edge_alive"].passed, results["edge_alive"].detail
    for name in steps:
        assert not results[name].passed, name
        assert "differ from the exact integer products" in results[name].detail, results[name]


def test_doc_lists_every_case() -> None:
    """docs/protocol.md §10 has a row for every case, and no row for a case that is gone."""
    import re

    text = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text("utf-8")
    section = text.split("## 10. Conformance suite", 1)[1]
    rows = re.findall(r"^\| (`[a-z_]+`(?:, `[a-z_]+`)*) \|", section, re.M)
    documented = [name for row in rows for name in re.findall(r"`([a-z_]+)`", row)]
    assert documented == list(CASE_NAMES)


def test_usage_example_passes_as_written(log_dir: Path) -> None:
    """docs/usage.md's router, edge and conformance lines (on a free port) pass every case."""
    import re
    import shlex

    text = (Path(__file__).resolve().parents[1] / "docs" / "usage.md").read_text("utf-8")
    section = text.split("## heform conformance and heform schema", 1)[1]
    block = re.search(r"```sh\n(.*?)```", section, re.S)
    assert block is not None, "docs/usage.md lost the conformance example"
    lines = [ln.split("#")[0].strip().rstrip("&").strip() for ln in block.group(1).splitlines()]
    argv = {ln.split()[1]: shlex.split(ln)[2:] for ln in lines if ln.startswith("heform ")}
    assert {"router", "edge", "conformance"} <= set(argv), lines
    port = free_port()

    def local(args: list[str]) -> list[str]:
        return [a.replace("127.0.0.1:7447", f"127.0.0.1:{port}") for a in args]

    edge_args = local(argv["edge"])
    fleet = edge_args[edge_args.index("--fleet") + 1] if "--fleet" in edge_args else "default"
    with _child("usage-router", ["router", *local(argv["router"])], log_dir) as router:
        _wait(lambda: port_accepting("127.0.0.1", port), "router port", router)
        endpoint = f"tcp/127.0.0.1:{port}"
        with zenoh.open(build_config(ZenohOptions(connect=(endpoint,)), mode="client")) as s:
            alive = threading.Event()
            watch = s.liveliness().declare_subscriber(
                K.edge_alive_pattern(fleet), lambda _: alive.set(), history=True
            )
            try:
                with _child("usage-edge", ["edge", *edge_args], log_dir) as edge:
                    _wait(alive.is_set, "the usage example's edge token", edge)
                    cmd = ["conformance", *local(argv["conformance"])]
                    done = subprocess.run(
                        [sys.executable, "-m", "heform", *cmd],
                        capture_output=True, text=True, timeout=CLI_S * 3, check=False,
                    )  # fmt: skip
            finally:
                watch.undeclare()
    records = json.loads(done.stdout)
    failed = [r for r in records if not r["passed"]]
    assert done.returncode == 0 and not failed, (failed, done.stderr[-2000:])
    assert [r["case"] for r in records] == list(CASE_NAMES)

"""Process supervision for ``heform up`` and the lifecycle helpers every daemon shares.

A :class:`Supervisor` starts children in order, waits for each to be *ready by a condition*
(a port accepting, a liveliness token, a status message) with a bounded timeout, watches them,
and stops them in reverse order: SIGTERM, then SIGKILL after a grace period. Children run in
their own process group (so a terminal's Ctrl-C reaches only the supervisor, which forwards it
in a controlled order) and get SIGTERM from the kernel if the supervisor itself dies
(``PR_SET_PDEATHSIG``), so no process outlives it.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Final

log = logging.getLogger("heform.supervisor")

# Seconds a child gets between SIGTERM and SIGKILL.
DEFAULT_GRACE_S: Final[float] = 10.0
# How often readiness conditions and child exits are polled (seconds); conditions that can
# block (zenoh queries) carry their own timeouts.
POLL_S: Final[float] = 0.05
PR_SET_PDEATHSIG: Final[int] = 1


class SupervisorError(RuntimeError):
    """A child failed to start, to become ready in time, or exited unexpectedly."""


# -- readiness conditions --------------------------------------------------------------------


def tcp_endpoint(endpoint: str) -> tuple[str, int] | None:
    """(host, port) of a zenoh ``tcp/HOST:PORT`` or ``tls/HOST:PORT`` endpoint, else None."""
    proto, sep, rest = endpoint.partition("/")
    if not sep or proto not in ("tcp", "tls"):
        return None
    rest = rest.split("#", 1)[0].split("?", 1)[0]
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit():
        return None
    return host.strip("[]"), int(port)


def port_accepting(host: str, port: int, timeout_s: float = 0.2) -> bool:
    """True when something accepts TCP connections on host:port."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (for tests and ad-hoc runs)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def wait_for(
    condition: Callable[[], bool],
    timeout_s: float,
    what: str,
    *,
    alive: Callable[[], bool] | None = None,
    stop: threading.Event | None = None,
) -> None:
    """Poll ``condition`` until true; SupervisorError on timeout, on death or on stop."""
    deadline = time.monotonic() + timeout_s
    waiter = stop or threading.Event()
    while True:
        if condition():
            return
        if alive is not None and not alive():
            raise SupervisorError(f"{what}: the process exited before it was ready")
        if waiter.is_set():
            raise SupervisorError(f"{what}: interrupted")
        if time.monotonic() >= deadline:
            raise SupervisorError(f"{what}: not ready after {timeout_s:g} s")
        waiter.wait(POLL_S)


# -- children ---------------------------------------------------------------------------------


def _load_prctl() -> Callable[..., int] | None:
    """libc's prctl, loaded in the parent: a forked child must not dlopen (threads hold locks)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL("libc.so.6", use_errno=True).prctl
    except (OSError, AttributeError):
        return None


_PRCTL: Final = _load_prctl()


def _death_signal(parent: int) -> Callable[[], None] | None:
    """A preexec_fn: SIGTERM this child when ``parent`` dies (Linux PR_SET_PDEATHSIG)."""
    if _PRCTL is None:
        return None
    prctl = _PRCTL

    def setup() -> None:
        prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM))
        if os.getppid() != parent:  # the parent died before prctl took effect
            os._exit(1)

    return setup


@dataclass
class ChildSpec:
    """How to start one child and when it counts as ready."""

    name: str
    argv: Sequence[str]
    ready: Callable[[], bool] | None = None
    ready_timeout_s: float = 30.0
    env: dict[str, str] | None = None
    #: a child expected to finish by itself (e.g. the world at the end of the run)
    may_exit: bool = False
    #: children of one group (e.g. the agents) are stopped together; groups in reverse order
    group: str = ""
    #: stdout and stderr go here (None: the supervisor's stderr; never its stdout)
    log_path: Path | None = None


@dataclass
class Child:
    """A started child process and its bookkeeping."""

    spec: ChildSpec
    proc: subprocess.Popen[bytes]
    started: float = field(default_factory=time.monotonic)

    @property
    def name(self) -> str:
        """The child's name in logs."""
        return self.spec.name

    def alive(self) -> bool:
        """True while the process runs."""
        return self.proc.poll() is None

    @property
    def returncode(self) -> int | None:
        """Exit code (negative: killed by that signal), None while running."""
        return self.proc.poll()


class Supervisor:
    """Start children in order, wait for readiness, watch them, stop them in reverse order."""

    def __init__(
        self,
        *,
        grace_s: float = DEFAULT_GRACE_S,
        progress: IO[str] | None = None,
        stop: threading.Event | None = None,
    ) -> None:
        self.grace_s = grace_s
        self.children: list[Child] = []
        self.progress = progress if progress is not None else sys.stderr
        self.stop_event = stop or threading.Event()
        self._t0 = time.monotonic()

    def say(self, text: str) -> None:
        """Progress line on stderr (visible without any logging setup)."""
        print(f"[heform up {time.monotonic() - self._t0:6.1f}s] {text}", file=self.progress)
        self.progress.flush()

    def start(self, spec: ChildSpec, *, wait: bool = True) -> Child:
        """Start ``spec``; with ``wait`` block until it is ready (or raise SupervisorError)."""
        log.debug("%s: %s", spec.name, " ".join(spec.argv))
        env = dict(os.environ)
        env.update(spec.env or {})
        # Children never write to our stdout: it may carry the run's JSON.
        out: IO[bytes] | int = sys.stderr.fileno()
        if spec.log_path is not None:
            out = open(spec.log_path, "ab")  # noqa: SIM115 - closed below, the child keeps a copy
            out.write(f"$ {' '.join(spec.argv)}\n".encode())
            out.flush()
        try:
            proc = subprocess.Popen(
                list(spec.argv),
                env=env,
                process_group=0,  # own group: a terminal's Ctrl-C reaches only us
                preexec_fn=_death_signal(os.getpid()),
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
            )
        except OSError as exc:
            raise SupervisorError(f"{spec.name}: cannot start: {exc}") from None
        finally:
            if not isinstance(out, int):
                out.close()  # the child holds its own descriptor
        child = Child(spec, proc)
        self.children.append(child)
        self.say(f"started {spec.name} (pid {proc.pid})")
        if wait:
            if spec.ready is not None:
                wait_for(
                    spec.ready,
                    spec.ready_timeout_s,
                    spec.name,
                    alive=child.alive,
                    stop=self.stop_event,
                )
            self.say(f"{spec.name} ready ({time.monotonic() - child.started:.1f} s)")
        return child

    def wait_ready(self, condition: Callable[[], bool], timeout_s: float, what: str) -> None:
        """Wait for a condition over several children (any failing child aborts the wait)."""
        t0 = time.monotonic()
        wait_for(
            condition,
            timeout_s,
            what,
            alive=lambda: self.failed() is None,
            stop=self.stop_event,
        )
        self.say(f"{what}: ready ({time.monotonic() - t0:.1f} s)")

    def failed(self) -> Child | None:
        """The first child that exited when it should not have (non-zero, or any exit if
        it is not allowed to finish by itself)."""
        for c in self.children:
            rc = c.returncode
            if rc is None:
                continue
            if rc != 0 or not c.spec.may_exit:
                return c
        return None

    def wait_until(self, condition: Callable[[], bool], timeout_s: float | None = None) -> str:
        """Watch children until ``condition`` holds: 'done', 'failed', 'stopped' or 'timeout'."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            if condition():
                return "done"
            if self.failed() is not None:
                return "failed"
            if self.stop_event.is_set():
                return "stopped"
            if deadline is not None and time.monotonic() >= deadline:
                return "timeout"
            self.stop_event.wait(POLL_S)

    def wait_exit(self, names: Sequence[str], timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for the named children to exit by themselves."""
        deadline = time.monotonic() + timeout_s
        targets = [c for c in self.children if c.name in names]
        while any(c.alive() for c in targets):
            if time.monotonic() >= deadline:
                return False
            time.sleep(POLL_S)  # a bounded poll of exit status, not a wait for an event
        return True

    def stop_child(self, child: Child, sig: int | None = signal.SIGTERM) -> int:
        """Signal one child (unless ``sig`` is None), SIGKILL it after the grace period."""
        if child.alive():
            if sig is not None:
                with contextlib.suppress(ProcessLookupError):
                    child.proc.send_signal(sig)
            try:
                child.proc.wait(self.grace_s)
            except subprocess.TimeoutExpired:
                self.say(f"{child.name} ignored {signal.Signals(sig).name}; killing it")
                child.proc.kill()
                child.proc.wait()
        return int(child.proc.returncode)

    def stop_all(self, sig: int = signal.SIGTERM) -> dict[str, int]:
        """Stop every child, group by group in reverse start order; name → exit code."""
        groups: dict[str, list[Child]] = {}
        for c in self.children:
            groups.setdefault(c.spec.group or c.name, []).append(c)
        codes: dict[str, int] = {}
        for members in reversed(list(groups.values())):
            # Signal a whole group at once so that its members' grace periods overlap.
            for c in members:
                if c.alive():
                    with contextlib.suppress(ProcessLookupError):
                        c.proc.send_signal(sig)
            for c in members:
                codes[c.name] = self.stop_child(c, None)
        return codes

    def exit_codes(self) -> dict[str, int | None]:
        """name → exit code (None while running)."""
        return {c.name: c.returncode for c in self.children}

    def __enter__(self) -> Supervisor:
        return self

    def __exit__(self, *exc: object) -> None:
        """Never leave a child behind, whatever happened."""
        self.stop_all()


def read_json(path: Path) -> dict | None:
    """A JSON file written by a child, or None if absent or unreadable."""
    import json

    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None

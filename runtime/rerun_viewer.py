"""The rerun web viewer as a child process: the bundled binary, free loopback ports, its URLs.

``rerun --serve-web --bind 127.0.0.1`` serves the web viewer on one port and the gRPC proxy SDKs
stream to on another; :func:`start_web_viewer` waits until both accept, and
:meth:`WebViewer.stop` ends the child.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Final
from urllib.parse import quote

DEFAULT_WEB_PORT: Final[int] = 9090
LOOPBACK: Final[str] = "127.0.0.1"
# The viewer child binds two ports; it is usually up in well under a second.
VIEWER_START_TIMEOUT_S: Final[float] = 20.0
VIEWER_STOP_TIMEOUT_S: Final[float] = 5.0


class RerunViewerError(RuntimeError):
    """The web viewer child could not be started."""


def rerun_binary() -> str:
    """Path of the ``rerun`` viewer binary shipped with rerun-sdk (PATH as a fallback)."""
    override = os.environ.get("RERUN_CLI_PATH")
    if override:
        return override
    try:
        import rerun_cli

        bundled = Path(rerun_cli.__file__).with_name("rerun")
        if bundled.is_file():
            return str(bundled)
    except ImportError:
        pass
    found = shutil.which("rerun")
    if found is None:
        raise RerunViewerError("no rerun viewer binary (install rerun-sdk)")
    return found


def free_port(host: str = LOOPBACK) -> int:
    """A currently unused TCP port on ``host`` (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def port_is_free(port: int, host: str = LOOPBACK) -> bool:
    """Whether ``port`` can be bound on ``host`` right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
        return True


def _accepts(port: int, host: str = LOOPBACK) -> bool:
    """Whether something listens on host:port."""
    with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=0.2):
        return True
    return False


def grpc_url(port: int, host: str = LOOPBACK) -> str:
    """The rerun proxy URL SDKs connect to."""
    return f"rerun+http://{host}:{port}/proxy"


def web_viewer_url(web_port: int, grpc_port: int, host: str = LOOPBACK) -> str:
    """The browser URL of a web viewer that connects to the gRPC proxy on ``grpc_port``."""
    return f"http://{host}:{web_port}/?url={quote(grpc_url(grpc_port, host), safe='')}"


@dataclass
class WebViewer:
    """A ``rerun --serve-web`` child bound to 127.0.0.1: its ports, URLs and process."""

    process: subprocess.Popen[bytes]
    web_port: int
    grpc_port: int

    @property
    def url(self) -> str:
        """What to open in a browser."""
        return web_viewer_url(self.web_port, self.grpc_port)

    @property
    def grpc_url(self) -> str:
        """What SDKs (other processes: ``--rerun connect:URL``) stream to."""
        return grpc_url(self.grpc_port)

    def stop(self) -> None:
        """Terminate the child (SIGTERM, then SIGKILL after a grace period)."""
        if self.process.poll() is not None:
            return
        self.process.terminate()
        try:
            self.process.wait(VIEWER_STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(VIEWER_STOP_TIMEOUT_S)


def start_web_viewer(web_port: int | None = None, grpc_port: int | None = None) -> WebViewer:
    """Start ``rerun --serve-web --bind 127.0.0.1`` and wait until both ports accept."""
    if web_port is None:
        web_port = DEFAULT_WEB_PORT if port_is_free(DEFAULT_WEB_PORT) else free_port()
    elif web_port == 0:
        web_port = free_port()
    grpc = grpc_port or free_port()
    argv = [
        rerun_binary(),
        "--serve-web",
        "--bind", LOOPBACK,
        "--port", str(grpc),
        "--web-viewer-port", str(web_port),
    ]  # fmt: skip
    # The viewer's INFO lines would drown the caller's output; warnings and errors still show.
    env = {**os.environ, "RUST_LOG": os.environ.get("RUST_LOG", "warn")}
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, env=env)
    viewer = WebViewer(proc, web_port, grpc)
    deadline = time.monotonic() + VIEWER_START_TIMEOUT_S
    while not (_accepts(grpc) and _accepts(web_port)):
        if proc.poll() is not None:
            raise RerunViewerError(
                f"rerun web viewer exited with code {proc.returncode} (ports {web_port}, {grpc}"
                " in use?)"
            )
        if time.monotonic() > deadline:
            viewer.stop()
            raise RerunViewerError(f"rerun web viewer not up after {VIEWER_START_TIMEOUT_S} s")
        time.sleep(0.05)
    return viewer

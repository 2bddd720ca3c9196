"""Headless Chromium loads the web viewer ``heform sim --rerun web`` serves and sees the robots.

Chromium is driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``: JSON
messages separated by NUL bytes on fds 3 and 4, so no websocket library is needed); the page is
screenshotted until the viewer has loaded and drawn the robots in their colours.
"""

from __future__ import annotations

import base64
import contextlib
import io
import json
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Final

import numpy as np
import pytest

from heform.supervisor import free_port
from runtime.rerun_sink import ROBOT_COLORS

REPO: Final[Path] = Path(__file__).resolve().parents[1]
CHROMIUM_CANDIDATES: Final[tuple[str, ...]] = ("/usr/bin/chromium", "chromium", "chromium-browser")
LOAD_TIMEOUT_S: Final[float] = 90.0
CDP_TIMEOUT_S: Final[float] = 30.0
# A loaded viewer with the scene drawn: far from a flat loading screen, and robot-coloured blobs.
MIN_VARIANCE: Final[float] = 200.0
MIN_ROBOT_PIXELS: Final[int] = 150
COLOR_TOLERANCE: Final[int] = 45


def _chromium() -> str | None:
    """The chromium executable, if installed."""
    for name in CHROMIUM_CANDIDATES:
        found = shutil.which(name)
        if found:
            return found
    return None


CHROMIUM: Final[str | None] = _chromium()
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="chromium not installed (apt-get install -y chromium)"
)


@pytest.fixture(scope="module")
def router(inproc_router: str) -> str:
    """This module's routers live in the test process (conftest.inproc_router)."""
    return inproc_router


class Chromium:
    """Headless chromium with a DevTools pipe; one page."""

    def __init__(self, user_data_dir: Path) -> None:
        """Launch the browser with fds 3 (commands in) and 4 (replies out) wired to pipes."""
        to_chrome_r, self._to_chrome = os.pipe()
        self._from_chrome, from_chrome_w = os.pipe()

        def wire() -> None:
            """In the child: put the pipe ends where chromium expects them."""
            os.dup2(to_chrome_r, 3)
            os.dup2(from_chrome_w, 4)

        argv = [
            str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
            "--no-first-run", "--disable-background-networking", "--disable-component-update",
            "--disable-sync", f"--user-data-dir={user_data_dir}", "--window-size=1280,800",
            "--remote-debugging-pipe", "about:blank",
        ]  # fmt: skip
        self.proc = subprocess.Popen(
            argv,
            preexec_fn=wire,
            pass_fds=(3, 4),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        os.close(to_chrome_r)
        os.close(from_chrome_w)
        self._buf = b""
        self._id = 0
        self.session: str | None = None

    def call(self, method: str, params: dict[str, Any] | None = None) -> dict[str, Any]:
        """Send one DevTools command (to the attached page if any) and wait for its reply."""
        self._id += 1
        msg: dict[str, Any] = {"id": self._id, "method": method, "params": params or {}}
        if self.session is not None and not method.startswith(("Target.", "Browser.")):
            msg["sessionId"] = self.session
        os.write(self._to_chrome, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + CDP_TIMEOUT_S
        while True:
            while b"\0" in self._buf:
                raw, self._buf = self._buf.split(b"\0", 1)
                reply = json.loads(raw)
                if reply.get("id") == self._id:
                    if "error" in reply:
                        raise RuntimeError(f"{method}: {reply['error']}")
                    return reply.get("result", {})
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"no DevTools reply to {method} in {CDP_TIMEOUT_S} s")
            ready, _, _ = select.select([self._from_chrome], [], [], left)
            if ready:
                chunk = os.read(self._from_chrome, 1 << 20)
                if not chunk:
                    raise EOFError("chromium closed the DevTools pipe")
                self._buf += chunk

    def open(self, url: str) -> None:
        """Open ``url`` in a new page and attach to it."""
        target = self.call("Target.createTarget", {"url": url})["targetId"]
        self.session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True})[
            "sessionId"
        ]

    def screenshot(self) -> bytes:
        """PNG of the page as rendered now."""
        return base64.b64decode(self.call("Page.captureScreenshot", {"format": "png"})["data"])

    def close(self) -> None:
        """Browser.close, then make sure the process (started here) is gone."""
        with contextlib.suppress(OSError, RuntimeError, TimeoutError, EOFError):
            self.call("Browser.close")
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)
        for fd in (self._to_chrome, self._from_chrome):
            os.close(fd)


def robot_pixels(png: bytes, color: tuple[int, int, int]) -> int:
    """Pixels within COLOR_TOLERANCE of ``color`` in every channel."""
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    close = np.all(np.abs(img - np.array(color)) <= COLOR_TOLERANCE, axis=2)
    return int(close.sum())


def variance(png: bytes) -> float:
    """Pixel variance over all channels."""
    from PIL import Image

    return float(np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(float).var())


def read_url(proc: subprocess.Popen, timeout: float) -> str:
    """The viewer URL the sim prints (bounded wait on its stdout)."""
    lines: list[str] = []
    found = threading.Event()

    def reader() -> None:
        """Collect stdout lines until the URL line."""
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("rerun web viewer:"):
                found.set()
                return

    threading.Thread(target=reader, daemon=True).start()
    if not found.wait(timeout):
        proc.kill()
        _out, err = proc.communicate()
        pytest.fail(f"no viewer URL in {timeout} s; stdout {lines}; stderr:\n{err}")
    return lines[-1].split(":", 1)[1].strip()


def _accepts(port: int) -> bool:
    """Whether something listens on 127.0.0.1:port."""
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


def test_web_viewer_renders_the_robots(router: str, tmp_path: Path) -> None:
    """The served viewer, loaded in headless chromium, shows the robot discs."""
    web_port = free_port()
    argv = [
        sys.executable, "-m", "heform", "sim", "--connect", router, "--fleet", "web",
        "--rerun", f"web:{web_port}", "--duration", "600", "--world", "pymunk",
    ]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    sim = subprocess.Popen(
        argv, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    browser: Chromium | None = None
    try:
        url = read_url(sim, 30.0)
        assert url.startswith(f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1")
        browser = Chromium(tmp_path / "chromium")
        browser.open(url)
        deadline = time.monotonic() + LOAD_TIMEOUT_S
        png = b""
        counts: list[int] = []
        while time.monotonic() < deadline:
            png = browser.screenshot()
            counts = [robot_pixels(png, c) for c in ROBOT_COLORS[:3]]
            if variance(png) > MIN_VARIANCE and min(counts) >= MIN_ROBOT_PIXELS:
                break
            time.sleep(1.0)
        (tmp_path / "viewer.png").write_bytes(png)
        assert variance(png) > MIN_VARIANCE, f"blank page; see {tmp_path / 'viewer.png'}"
        assert min(counts) >= MIN_ROBOT_PIXELS, (
            f"robot colours not drawn ({counts}); see {tmp_path / 'viewer.png'}"
        )
    finally:
        if browser is not None:
            browser.close()
        if sim.poll() is None:
            sim.send_signal(signal.SIGINT)
        try:
            _out, err = sim.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            sim.kill()
            _out, err = sim.communicate()
    assert sim.returncode == 128 + signal.SIGINT, err
    assert not _accepts(web_port), "the viewer child outlived the sim"

"""Rerun for every heform process: one ``--rerun MODE`` flag, one shared recording, fixed entities.

Modes (``parse_rerun_mode``):

* ``auto`` (default; ``$HEFORM_RERUN`` overrides the default): ``spawn`` where there is a display
  ($DISPLAY or $WAYLAND_DISPLAY), otherwise ``web`` — ``rr.spawn`` without a display blocks and
  drops data;
* ``spawn``: start (or reuse, on port 9876) a native viewer and stream to it (without a display:
  a warning, then ``web``);
* ``web`` / ``web:PORT``: start ``rerun --serve-web --bind 127.0.0.1`` as a child process (web
  viewer on PORT, default 9090 or a free port if taken; gRPC proxy on a free port), stream to it
  and print the viewer URL; the child is stopped when the sink closes (an open browser tab keeps
  what it received);
* ``save:PATH``: write an .rrd file; process ``NAME`` (e.g. ``agent1``) writes PATH with
  ``.NAME`` inserted before the suffix (``run.rrd`` → ``run.agent1.rrd``), see ``save_path_for``;
* ``connect`` / ``connect:URL``: stream to a running viewer or proxy
  (default ``rerun+http://127.0.0.1:9876/proxy``);
* ``off``: log nothing (rerun is not even imported).

All processes of one run log into ONE recording: same application id (``heform``) and the same
recording id, taken from ``--rerun-recording-id``, else ``$HEFORM_RERUN_RECORDING_ID``, else a
fresh UUID (``heform up`` generates one and hands it to every child).

Entity paths (agents numbered from 1 here, as in the CLI; the helpers take 0-based indices):
``world/robots`` (Points2D), ``world/trails/{i}`` (LineStrips2D), ``world/edges`` (LineStrips2D
coloured by distance error), ``world/lidar/{i}`` (Points2D) from the sim;
``agent/{i}/mu_hat/{edge}``, ``agent/{i}/mu_hat_plain/{edge}``, ``agent/{i}/distance_error/{edge}``,
``agent/{i}/noise_bits``, ``agent/{i}/latency_ms`` (Scalars) from the agents, ``{edge}`` being the
1-based ``TAIL-HEAD`` label. Timelines: ``step`` (sequence) and ``sim_time`` (duration, s).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import shutil
import socket
import subprocess
import time
import uuid
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, Literal
from urllib.parse import quote

if TYPE_CHECKING:
    import numpy.typing as npt
    import rerun as rr

__all__ = [
    "APP_ID",
    "RECORDING_ID_ENV",
    "RERUN_MODE_ENV",
    "ROBOT_COLORS",
    "RerunMode",
    "RerunModeError",
    "RerunSink",
    "RerunViewerError",
    "WebViewer",
    "add_rerun_arguments",
    "agent_path",
    "agent_process",
    "edge_color",
    "has_display",
    "mode_from_args",
    "open_recording",
    "parse_rerun_mode",
    "rerun_binary",
    "resolve_recording_id",
    "save_path_for",
    "start_web_viewer",
    "web_viewer_url",
]

log = logging.getLogger("heform.rerun")

APP_ID: Final[str] = "heform"
RECORDING_ID_ENV: Final[str] = "HEFORM_RERUN_RECORDING_ID"
RERUN_MODE_ENV: Final[str] = "HEFORM_RERUN"
MODE_KINDS: Final[tuple[str, ...]] = ("auto", "spawn", "web", "save", "connect", "off")
DEFAULT_MODE: Final[str] = "auto"
SPAWN_PORT: Final[int] = 9876
DEFAULT_WEB_PORT: Final[int] = 9090
LOOPBACK: Final[str] = "127.0.0.1"
DEFAULT_CONNECT_URL: Final[str] = f"rerun+http://{LOOPBACK}:{SPAWN_PORT}/proxy"
# The viewer child binds two ports; it is usually up in well under a second.
VIEWER_START_TIMEOUT_S: Final[float] = 20.0
VIEWER_STOP_TIMEOUT_S: Final[float] = 5.0
# Distinct, saturated colours (ColorBrewer Set1) that the viewer's own UI does not use.
ROBOT_COLORS: Final[tuple[tuple[int, int, int], ...]] = (
    (228, 26, 28),
    (55, 126, 184),
    (77, 175, 74),
    (152, 78, 163),
    (255, 127, 0),
    (166, 86, 40),
    (247, 129, 191),
    (153, 153, 153),
)
# Edge colour saturates at this |distance error| (m): green 0 → yellow → red.
EDGE_ERROR_SCALE_M: Final[float] = 0.1
EDGE_RADIUS_M: Final[float] = 0.01
TRAIL_RADIUS_M: Final[float] = 0.005
LIDAR_RADIUS_M: Final[float] = 0.01
# Trails keep the most recent points only: a full history would grow every logged strip.
TRAIL_MAX_POINTS: Final[int] = 2000

ModeKind = Literal["auto", "spawn", "web", "save", "connect", "off"]


class RerunModeError(ValueError):
    """A ``--rerun`` value that is not one of the documented modes."""


class RerunViewerError(RuntimeError):
    """The web viewer child could not be started."""


@dataclass(frozen=True, slots=True)
class RerunMode:
    """A parsed ``--rerun`` value: kind plus its argument (path, url or web port)."""

    kind: ModeKind
    path: Path | None = None
    url: str | None = None
    web_port: int | None = None

    def __str__(self) -> str:
        """The flag text that parses back to this mode."""
        if self.kind == "save":
            return f"save:{self.path}"
        if self.kind == "connect" and self.url is not None:
            return f"connect:{self.url}"
        if self.kind == "web" and self.web_port is not None:
            return f"web:{self.web_port}"
        return self.kind

    def resolved(self, env: Mapping[str, str] | None = None) -> RerunMode:
        """``auto`` made concrete: spawn with a display, web without."""
        if self.kind != "auto":
            return self
        return RerunMode("spawn") if has_display(env) else RerunMode("web")


def parse_rerun_mode(text: str) -> RerunMode:
    """Parse ``spawn|web[:PORT]|save:PATH|connect[:URL]|off|auto`` (RerunModeError otherwise)."""
    if not isinstance(text, str):
        raise RerunModeError(f"rerun mode must be a string, got {text!r}")
    raw = text.strip()
    kind, sep, arg = raw.partition(":")
    kind = kind.lower()
    if kind not in MODE_KINDS:
        raise RerunModeError(
            f"unknown rerun mode {text!r}: use spawn, web[:PORT], save:PATH, connect[:URL],"
            " off or auto"
        )
    if kind in ("auto", "spawn", "off"):
        if sep:
            raise RerunModeError(f"rerun mode {kind!r} takes no argument, got {text!r}")
        return RerunMode(kind)  # type: ignore[arg-type]
    if kind == "save":
        if not arg.strip():
            raise RerunModeError(f"rerun mode save needs a path: save:PATH, got {text!r}")
        return RerunMode("save", path=Path(arg.strip()))
    if kind == "connect":
        if not sep:
            return RerunMode("connect")
        url = arg.strip()
        if not url.startswith(("rerun://", "rerun+http://", "rerun+https://")):
            raise RerunModeError(
                f"rerun connect URL must start with rerun+http://, rerun+https:// or rerun://,"
                f" got {url!r}"
            )
        return RerunMode("connect", url=url)
    # web
    if not sep:
        return RerunMode("web")
    try:
        port = int(arg.strip())
    except ValueError:
        raise RerunModeError(f"rerun web port must be an integer, got {arg!r}") from None
    if not 0 <= port <= 65535:
        raise RerunModeError(f"rerun web port must be in 0..65535, got {port}")
    return RerunMode("web", web_port=port)


def has_display(env: Mapping[str, str] | None = None) -> bool:
    """Whether a native viewer window can open ($DISPLAY or $WAYLAND_DISPLAY set)."""
    e = os.environ if env is None else env
    return bool(e.get("DISPLAY") or e.get("WAYLAND_DISPLAY"))


def resolve_recording_id(value: str | None = None, env: Mapping[str, str] | None = None) -> str:
    """The shared recording id: the flag, else $HEFORM_RERUN_RECORDING_ID, else a new UUID."""
    e = os.environ if env is None else env
    for candidate in (value, e.get(RECORDING_ID_ENV)):
        if candidate and candidate.strip():
            return candidate.strip()
    return str(uuid.uuid4())


def save_path_for(path: str | Path, process: str | None = None) -> Path:
    """The .rrd file process ``process`` writes for ``save:PATH`` (None: PATH itself)."""
    p = Path(path)
    if not process:
        return p
    suffix = p.suffix or ".rrd"
    return p.with_name(f"{p.stem if p.suffix else p.name}.{process}{suffix}")


def agent_process(agent: int) -> str:
    """Process name of agent ``agent`` (0-based) for save paths: ``agent1``, ``agent2``…"""
    return f"agent{agent + 1}"


def add_rerun_arguments(parser: argparse.ArgumentParser) -> None:
    """Register ``--rerun MODE`` and ``--rerun-recording-id ID`` (the same on every program)."""
    group = parser.add_argument_group("rerun")
    group.add_argument(
        "--rerun", default=None, metavar="MODE", type=_mode_arg,
        help="rerun output: auto (default: spawn with a display, else web), spawn, web[:PORT],"
        " save:PATH, connect[:URL] or off; default from $HEFORM_RERUN",
    )  # fmt: skip
    group.add_argument(
        "--rerun-recording-id", default=None, metavar="ID",
        help=f"recording id shared by all processes of a run (default ${RECORDING_ID_ENV}, else"
        " a new UUID)",
    )  # fmt: skip


def _mode_arg(text: str) -> RerunMode:
    """argparse type: RerunModeError becomes a usage error."""
    try:
        return parse_rerun_mode(text)
    except RerunModeError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def mode_from_args(args: argparse.Namespace, env: Mapping[str, str] | None = None) -> RerunMode:
    """The mode given by ``--rerun``, else $HEFORM_RERUN, else auto."""
    mode = getattr(args, "rerun", None)
    if isinstance(mode, RerunMode):
        return mode
    if isinstance(mode, str):
        return parse_rerun_mode(mode)
    e = os.environ if env is None else env
    return parse_rerun_mode(e.get(RERUN_MODE_ENV) or DEFAULT_MODE)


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


def agent_path(agent: int, what: str, edge: str | None = None) -> str:
    """``agent/{agent+1}/{what}[/{edge}]``: entity paths of the agent helpers."""
    base = f"agent/{agent + 1}/{what}"
    return base if edge is None else f"{base}/{edge}"


def edge_color(error: float) -> tuple[int, int, int]:
    """Green at zero |error|, yellow at half scale, red at EDGE_ERROR_SCALE_M and beyond."""
    x = min(1.0, abs(float(error)) / EDGE_ERROR_SCALE_M)
    if x < 0.5:
        return (round(510 * x), 200, 0)
    return (255, round(200 * (2.0 - 2.0 * x)), 0)


def robot_color(i: int) -> tuple[int, int, int]:
    """Colour of robot i (0-based), shared by its disc and its trail."""
    return ROBOT_COLORS[i % len(ROBOT_COLORS)]


@dataclass
class RerunSink:
    """One process's rerun recording (or nothing, for mode off) with heform's logging helpers.

    Every helper takes the step ``t`` and simulated time ``time_s`` and sets both timelines on
    this recording itself, because rerun's time cursor is thread-local: logging from a callback
    thread must set its own time.
    """

    mode: RerunMode
    recording_id: str
    app_id: str = APP_ID
    rec: rr.RecordingStream | None = None
    viewer: WebViewer | None = None
    save_path: Path | None = None
    _trails: dict[int, list[tuple[float, float]]] = field(default_factory=dict)

    @property
    def enabled(self) -> bool:
        """Whether anything is logged."""
        return self.rec is not None

    @property
    def url(self) -> str | None:
        """The web viewer URL (web mode only)."""
        return self.viewer.url if self.viewer is not None else None

    def __enter__(self) -> RerunSink:
        """Use as a context manager: closes on exit."""
        return self

    def __exit__(self, *exc: object) -> None:
        """Flush and close."""
        self.close()

    def close(self) -> None:
        """Flush everything, disconnect the sinks and stop a web viewer child."""
        if self.rec is not None:
            with contextlib.suppress(Exception):
                self.rec.flush()
            with contextlib.suppress(Exception):
                self.rec.disconnect()
            self.rec = None
        if self.viewer is not None:
            self.viewer.stop()
            self.viewer = None

    def set_time(self, t: int, time_s: float) -> None:
        """Set ``step`` and ``sim_time`` for this thread on this recording."""
        if self.rec is None:
            return
        self.rec.set_time("step", sequence=int(t))
        self.rec.set_time("sim_time", duration=float(time_s))

    def log(self, path: str, archetype: Any, t: int, time_s: float) -> None:
        """Log one archetype at (t, time_s)."""
        if self.rec is None:
            return
        self.set_time(t, time_s)
        self.rec.log(path, archetype)

    def scalar(self, path: str, value: float, t: int, time_s: float) -> None:
        """Log one Scalars value at (t, time_s)."""
        if self.rec is None:
            return
        import rerun as rr

        self.log(path, rr.Scalars(float(value)), t, time_s)

    # ---- world entities (the sim) -------------------------------------------------------------

    def setup_world(self, n_robots: int) -> None:
        """Static y-up transform of ``world`` and the default layout (sent by the sim only).

        Rerun's 2D views draw +y downwards (view coordinates are ignored in 2D, rerun issue
        #1387), so ``world`` carries a static scale (1, −1, 1) and the formation view is rooted
        at ``/`` for that transform to apply; logged coordinates stay the world's own.
        """
        if self.rec is None:
            return
        import rerun as rr
        import rerun.blueprint as rrb

        self.rec.log("world", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        agents = range(1, n_robots + 1)

        def series(name: str, *whats: str) -> rrb.TimeSeriesView:
            """One time-series view over the given per-agent entities (``/**`` includes itself)."""
            contents = [f"agent/{i}/{w}/**" for i in agents for w in whats]
            return rrb.TimeSeriesView(origin="/", contents=contents, name=name)

        blueprint = rrb.Blueprint(
            rrb.Horizontal(
                rrb.Spatial2DView(origin="/", contents="world/**", name="formation"),
                rrb.Vertical(
                    series("mu_hat (encrypted vs plain)", "mu_hat", "mu_hat_plain"),
                    series("distance error (m)", "distance_error"),
                    rrb.Tabs(
                        series("noise bits", "noise_bits"), series("latency (ms)", "latency_ms")
                    ),
                ),
                column_shares=[3, 2],
            )
        )
        self.rec.send_blueprint(blueprint, make_active=True, make_default=True)

    def log_robots(self, t: int, time_s: float, positions: npt.ArrayLike, radius: float) -> None:
        """``world/robots``: one disc per robot, coloured and labelled 1..n; extends the trails."""
        if self.rec is None:
            return
        import numpy as np
        import rerun as rr

        p = np.asarray(positions, dtype=float).reshape(-1, 2)
        n = len(p)
        self.log(
            "world/robots",
            rr.Points2D(
                p,
                radii=[float(radius)] * n,
                colors=[robot_color(i) for i in range(n)],
                labels=[str(i + 1) for i in range(n)],
            ),
            t,
            time_s,
        )
        for i, (x, y) in enumerate(p.tolist()):
            trail = self._trails.setdefault(i, [])
            trail.append((x, y))
            del trail[:-TRAIL_MAX_POINTS]
            if len(trail) >= 2:
                self.rec.log(
                    f"world/trails/{i + 1}",
                    rr.LineStrips2D([trail], radii=TRAIL_RADIUS_M, colors=[robot_color(i)]),
                )

    def log_edges(
        self,
        t: int,
        time_s: float,
        positions: npt.ArrayLike,
        edges: Sequence[tuple[int, int]],
        errors: Sequence[float],
    ) -> None:
        """``world/edges``: one segment per edge, coloured by its distance error."""
        if self.rec is None:
            return
        import numpy as np
        import rerun as rr

        p = np.asarray(positions, dtype=float).reshape(-1, 2)
        strips = [[p[a].tolist(), p[b].tolist()] for a, b in edges]
        labels = [f"{a + 1}-{b + 1}: {e:+.3f}" for (a, b), e in zip(edges, errors, strict=True)]
        self.log(
            "world/edges",
            rr.LineStrips2D(
                strips,
                radii=EDGE_RADIUS_M,
                colors=[edge_color(e) for e in errors],
                labels=labels,
            ),
            t,
            time_s,
        )

    def log_lidar(self, t: int, time_s: float, robot: int, points: npt.ArrayLike) -> None:
        """``world/lidar/{robot+1}``: robot's LIDAR returns, in the world frame."""
        if self.rec is None:
            return
        import numpy as np
        import rerun as rr

        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        self.log(
            f"world/lidar/{robot + 1}",
            rr.Points2D(pts, radii=LIDAR_RADIUS_M, colors=[robot_color(robot)]),
            t,
            time_s,
        )

    # ---- agent entities (the agent daemons) ---------------------------------------------------

    def log_agent(
        self,
        t: int,
        time_s: float,
        agent: int,
        *,
        mu_hat: Mapping[str, float] | None = None,
        mu_hat_plain: Mapping[str, float] | None = None,
        distance_error: Mapping[str, float] | None = None,
        noise_bits: float | None = None,
        latency_ms: float | None = None,
    ) -> None:
        """One agent step (agent 0-based; mappings keyed by 1-based edge labels like ``1-2``)."""
        if self.rec is None:
            return
        series: Iterable[tuple[str, Mapping[str, float] | None]] = (
            ("mu_hat", mu_hat),
            ("mu_hat_plain", mu_hat_plain),
            ("distance_error", distance_error),
        )
        for what, values in series:
            for edge, value in (values or {}).items():
                self.scalar(agent_path(agent, what, edge), value, t, time_s)
        if noise_bits is not None:
            self.scalar(agent_path(agent, "noise_bits"), noise_bits, t, time_s)
        if latency_ms is not None:
            self.scalar(agent_path(agent, "latency_ms"), latency_ms, t, time_s)


def open_recording(
    app_id: str = APP_ID,
    recording_id: str | None = None,
    mode: RerunMode | str = DEFAULT_MODE,
    *,
    process: str | None = None,
    announce: bool = True,
) -> RerunSink:
    """Open this process's stream of the shared recording in ``mode``.

    ``process`` names the process for ``save:PATH`` (None writes PATH itself; ``agent1`` writes
    PATH.agent1.rrd); ``announce`` prints the web viewer URL on stdout.
    """
    m = parse_rerun_mode(mode) if isinstance(mode, str) else mode
    m = m.resolved()
    if m.kind == "spawn" and not has_display():
        # A viewer spawned without a display blocks the SDK and drops the data.
        log.warning("rerun: no $DISPLAY/$WAYLAND_DISPLAY, serving the web viewer instead of spawn")
        m = RerunMode("web")
    rid = resolve_recording_id(recording_id)
    if m.kind == "off":
        return RerunSink(m, rid, app_id)
    import rerun as rr

    rec = rr.RecordingStream(app_id, recording_id=rid)
    sink = RerunSink(m, rid, app_id, rec=rec)
    try:
        if m.kind == "save":
            assert m.path is not None
            path = save_path_for(m.path, process)
            path.parent.mkdir(parents=True, exist_ok=True)
            rec.save(path)
            sink.save_path = path
        elif m.kind == "connect":
            rec.connect_grpc(m.url or DEFAULT_CONNECT_URL)
        elif m.kind == "spawn":
            # The bundled binary, not whatever `rerun` is (or is not) on PATH.
            rec.spawn(port=SPAWN_PORT, executable_path=rerun_binary())
        else:  # web
            sink.viewer = start_web_viewer(m.web_port)
            rec.connect_grpc(sink.viewer.grpc_url)
            if announce:
                print(f"rerun web viewer: {sink.viewer.url}", flush=True)
    except BaseException:
        sink.close()
        raise
    return sink

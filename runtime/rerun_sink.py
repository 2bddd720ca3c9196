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

import contextlib
import logging
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

# The flag and the viewer child live in their own modules; this module is where every
# process imports them from (one place for all of heform's rerun).
from runtime.rerun_mode import (
    APP_ID,
    DEFAULT_MODE,
    RECORDING_ID_ENV,
    RERUN_MODE_ENV,
    RerunMode,
    RerunModeError,
    add_rerun_arguments,
    agent_process,
    has_display,
    mode_from_args,
    parse_rerun_mode,
    resolve_recording_id,
    save_path_for,
)
from runtime.rerun_viewer import (
    LOOPBACK,
    RerunViewerError,
    WebViewer,
    rerun_binary,
    start_web_viewer,
    web_viewer_url,
)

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

SPAWN_PORT: Final[int] = 9876
DEFAULT_CONNECT_URL: Final[str] = f"rerun+http://{LOOPBACK}:{SPAWN_PORT}/proxy"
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

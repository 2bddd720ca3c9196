"""The robot's own sensor/actuator wire: measurements in, commands out (``heform-sim/**``)."""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from agent_client.edge_client import POLL_S
from protocol import sim_messages as S

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger("heform.agent")


@dataclass
class _Inbox:
    """Newest measurement not yet handled, the sim's end-of-run flag."""

    cond: threading.Condition = field(default_factory=threading.Condition)
    latest: tuple[S.Measurement, float] | None = None
    done: bool = False
    done_t: int = 0
    rejected: int = 0


class SimLink:
    """The robot's own sensor/actuator wire: measurements in, commands out (``heform-sim/**``)."""

    def __init__(self, session: zenoh.Session, fleet: str, robot: int) -> None:
        import zenoh

        self.fleet = S.check_fleet(fleet)
        self.robot = robot
        self.inbox = _Inbox()
        self.answered_t: int = -1
        self._answers: dict[int, bytes] = {}
        self._answers_lock = threading.Lock()
        self._cmd_pub = session.declare_publisher(
            S.command_key(fleet, robot),
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
            express=True,
        )
        self._subs = [
            session.declare_subscriber(S.measurement_key(fleet, robot), self._on_measurement),
            session.declare_subscriber(S.status_key(fleet), self._on_status),
        ]

    def _on_measurement(self, sample: zenoh.Sample) -> None:
        received = time.perf_counter()
        try:
            m = S.decode_as(sample.payload.to_bytes(), S.Measurement)
            if m.robot != self.robot:
                raise S.SimMessageError(f"measurement for robot {m.robot}")
        except S.SimMessageError as exc:
            with self.inbox.cond:
                self.inbox.rejected += 1
            log.warning("rejected a measurement: %s", exc)
            return
        with self._answers_lock:
            answer = self._answers.get(m.t)
        if answer is not None:
            self._cmd_pub.put(answer)  # the sim re-sent t: same command, controller not stepped
            return
        with self.inbox.cond:
            newest = self.inbox.latest
            if m.t > self.answered_t and (newest is None or m.t > newest[0].t):
                self.inbox.latest = (m, received)
                self.inbox.cond.notify_all()

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            st = S.decode_as(sample.payload.to_bytes(), S.SimStatus)
        except S.SimMessageError:
            return
        if st.done:
            with self.inbox.cond:
                self.inbox.done = True
                self.inbox.done_t = st.t
                self.inbox.cond.notify_all()

    def next_measurement(
        self, stop: threading.Event, timeout_s: float | None = None
    ) -> tuple[S.Measurement, float] | None:
        """The newest unhandled measurement; None on stop, end of run or timeout."""
        until = None if timeout_s is None else time.monotonic() + timeout_s
        with self.inbox.cond:
            while True:
                item = self.inbox.latest
                if item is not None:
                    self.inbox.latest = None
                    return item
                if self.inbox.done or stop.is_set():
                    return None
                left = POLL_S if until is None else min(POLL_S, until - time.monotonic())
                if left <= 0:
                    return None
                self.inbox.cond.wait(left)

    @property
    def done(self) -> bool:
        """The sim announced the end of the run."""
        with self.inbox.cond:
            return self.inbox.done

    def send(self, t: int, u: npt.NDArray[np.float64], status: S.CommandStatus) -> None:
        """Publish the command for step t and remember it for re-sent measurements."""
        cmd = S.Command(robot=self.robot, t=t, vx=float(u[0]), vy=float(u[1]), status=status)
        payload = S.encode(cmd)
        with self._answers_lock:
            self._answers = {t: payload}  # only the current step can be re-sent
        with self.inbox.cond:
            self.answered_t = max(self.answered_t, t)
        self._cmd_pub.put(payload)

    def leave(self) -> None:
        """Tell the sim this robot stops (also the acknowledgement of the end of the run)."""
        with self.inbox.cond:
            t = max(0, self.answered_t, self.inbox.done_t)
        with self._answers_lock:
            self._answers = {}
        self._cmd_pub.put(S.encode(S.Command(robot=self.robot, t=t, status="stop")))

    def close(self) -> None:
        """Undeclare everything."""
        for entity in (*self._subs, self._cmd_pub):
            with contextlib.suppress(Exception):
                entity.undeclare()

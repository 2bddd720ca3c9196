"""The agent side as a library: your robot's sensor loop in, an encrypted command out.

For a robot that is not ``heform sim``: give :class:`Agent` a Zenoh session and an
:class:`~agent_client.config.AgentConfig`, and call :meth:`Agent.step` once per sampling
period with the neighbours' positions as your robot measures them. Everything else — the key
(from the OS), registration with the edge, encryption, the signature check of every reply, the
result checks, decryption, the deadline policy — happens inside. ``with Agent(...)`` registers
and warms up on entry and releases everything on exit, as ``with zenoh.open(conf)`` does.

Measurements are the relative positions z_ij = p_j − p_i of neighbour j (0-based ids, the
formation graph's) in the robot's own frame; the command is the velocity u_i in that frame.
docs/usage.md ("The Python API") has a runnable example with an in-process edge.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from agent_client.config import AgentConfig
from agent_client.daemon import AgentDaemon, StepOutcome
from protocol.control.law import AgentMeasurement

if TYPE_CHECKING:
    import zenoh

__all__ = ["Agent", "AgentConfig"]

Position = tuple[float, float] | npt.NDArray[np.float64]


class Agent:
    """One robot's encrypted controller on a live edge (a context manager)."""

    def __init__(self, session: zenoh.Session, config: AgentConfig) -> None:
        self._daemon = AgentDaemon(session, config)
        self._t = 0
        self.last: StepOutcome | None = None

    def __enter__(self) -> Agent:
        d = self._daemon
        try:
            d.watch_edges()
            d.register()
            d.warm_up()
            d.announce_ready()
        except BaseException:
            d.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self._daemon.close()

    @property
    def agent_id(self) -> int:
        """0-based id of this robot in the formation graph."""
        return self._daemon.config.agent_id

    @property
    def key_set_id(self) -> str:
        """The hash the edge knows this agent's evaluation keys by (public)."""
        return self._daemon.key_set_id

    def step(self, neighbours: Mapping[int, Position]) -> npt.NDArray[np.float64]:
        """Velocity command u_i for this period's measurement of every neighbour.

        A result that is late, lost, unsigned or fails a check gives the ``on_deadline``
        command (the last one, or zero); :attr:`last` says which it was.
        """
        rel = {int(j): np.asarray(p, dtype=float) for j, p in neighbours.items()}
        m = AgentMeasurement.from_mapping(self.agent_id, rel)
        out = self._daemon.step(self._t, m, time.perf_counter())
        self._t += 1
        self.last = out
        return out.u

    @property
    def mu_hat(self) -> dict[str, float]:
        """The mismatch estimates μ̂ of this robot's estimating edges, by ``TAIL-HEAD`` label."""
        d = self._daemon
        return {d.labels[k]: v for k, v in d.agent.mu_hat().items()}

    @property
    def metrics(self) -> dict[str, Any]:
        """The same figures ``heform agent --metrics-out`` writes."""
        return self._daemon.summary()

"""One agent's settings, where its randomness comes from, and whom it trusts.

>>> cfg = AgentConfig(agent_id=0, ts=0.1)
>>> round(cfg.deadline_s, 3), cfg.insecure_key_seed is None
(0.09, True)
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Final, Literal

from agent_client.faults import FaultConfig
from agent_client.trust import TrustFileError
from protocol.auth import TrustedEdges
from protocol.control.law import AgentLaw
from protocol.crypto.params import ParamSet
from protocol.crypto.rng import CryptoRng
from protocol.keys import DEFAULT_FLEET
from protocol.wire import wire_width

if TYPE_CHECKING:
    from protocol.control.scenario import Scenario

log = logging.getLogger("heform.agent")

OnDeadline = Literal["hold", "stop"]

# Real time: the command must be out before the next measurement (Ts = 100 ms); leave 10 %.
REALTIME_DEADLINE_FRACTION: Final[float] = 0.9
# Lockstep: the world waits for us, so the deadline only guards against a vanished edge.
LOCKSTEP_DEADLINE_MS: Final[float] = 5000.0
DEFAULT_REGISTER_TIMEOUT_S: Final[float] = 30.0
#: round trips on a made-up measurement between registering and declaring the agent ready:
#: the first two large puts of a zenoh session and the edge's first requests pay one-off
#: costs (buffers, routes, first calls) of 50–150 ms on a loaded 2-core host
WARM_UP_ROUNDS: Final[int] = 2


def agent_rng(agent_id: int, *, insecure_key_seed: int | None, key_seed: bytes | None) -> CryptoRng:
    """The agent's random stream: from its key file, fresh from the OS, or (insecure) a seed.

    The default is the OS: nothing public, not the world seed nor the agent id, determines a
    key. With ``insecure_key_seed`` the stream is the one ``heform simulate
    --insecure-key-seed`` gives agent ``agent_id`` (root.spawn per agent in order): anyone who
    knows the seed rebuilds the secret key, so it is for tests and demonstrations only.
    Results never need it: decryptions are exact, so a run's integers do not depend on the key.
    """
    if key_seed is not None:
        from agent_client.keyfile import KeyThenFreshRng

        return KeyThenFreshRng(key_seed)
    if insecure_key_seed is not None:
        root = CryptoRng.from_seed(insecure_key_seed)
        rng = root.spawn("agent-0")
        for j in range(1, agent_id + 1):
            rng = root.spawn(f"agent-{j}")
        return rng
    return CryptoRng()


def trusted_edges(config: AgentConfig) -> TrustedEdges | None:
    """The edge keys this agent obeys (None only with insecure_accept_unsigned).

    ValueError (a TrustFileError for a bad file) when no key is given: an agent that acted on
    any reply on the bus could be steered by anyone who can publish there.
    """
    keys = list(config.trusted_edge_keys)
    if config.trust_file is not None:
        from agent_client.trust import load_trust_file

        keys += list(load_trust_file(config.trust_file).keys)
    if keys:
        return TrustedEdges.of(keys)
    if config.insecure_accept_unsigned:
        log.warning(
            "agent %d: INSECURE: acting on unsigned edge replies; anyone on the bus can steer"
            " this robot (tests only)",
            config.agent_id,
        )
        return None
    raise TrustFileError(
        "no trusted edge key: pass --trust FILE (heform up writes one; heform edge"
        " --signing-key PATH writes PATH.pub) or, for tests only, --insecure-accept-unsigned"
    )


#: the zero pool holds this many steps' Enc2 blocks by default: the next step's are ready
#: when its measurement arrives, and one step more absorbs a late filler
AUTO_POOL_STEPS: Final[int] = 2
#: ... unless that is more memory than this (N = 120, paper modulus: 4.4 MB per block)
AUTO_POOL_MAX_BYTES: Final[int] = 64 * 1024 * 1024


def auto_pool_capacity(law: AgentLaw, params: ParamSet, requested: int | None) -> int:
    """Zero-pool blocks for an agent: ``requested``, or (None) two steps' worth within 64 MiB.

    Precomputing the encryptions of zero in the idle part of each period takes about two
    thirds of ``prepare`` off the step's critical path. On a loaded host, where every agent
    gets its measurement at the same instant, that is the burst that makes deadlines late.
    """
    if requested is not None:
        return requested
    per_step = 3 * len(law.edges)
    block = wire_width(params.q) * params.rows * (params.n + 1)  # bytes of one stored Enc2
    fits = AUTO_POOL_MAX_BYTES // max(1, block)
    return max(0, min(AUTO_POOL_STEPS * per_step, fits))


@dataclass(frozen=True)
class AgentConfig:
    """Settings of one agent daemon (``agent_id`` 0-based, as on the wire)."""

    agent_id: int
    fleet: str = DEFAULT_FLEET
    graph: str = "triangle"
    mu: tuple[str, ...] | None = None
    preset: str = "paper"
    mode: Literal["evolve", "refresh"] = "evolve"
    estimator: bool = True
    on_deadline: OnDeadline = "hold"
    deadline_ms: float | None = None
    lockstep: bool = False
    ts: float = 0.1
    #: the world seed: picks the graph of ``rigid:N`` (as heform sim --seed); never the keys
    seed: int = 0
    #: keys from this public seed instead of the OS: anyone can rebuild them (tests only)
    insecure_key_seed: int | None = None
    key_file: Path | None = None
    #: trust file of the edge keys whose signed replies this agent acts on (agent_client/trust)
    trust_file: Path | None = None
    #: raw 32-byte edge public keys trusted besides the trust file's
    trusted_edge_keys: tuple[bytes, ...] = ()
    #: act on unsigned replies too: anyone on the bus can then steer the robot (tests only)
    insecure_accept_unsigned: bool = False
    #: compare each decryption with the integer the agent expects (the edge's work, in the
    #: clear, done again); range and noise checks run either way
    verify: bool = True
    register_timeout_s: float = DEFAULT_REGISTER_TIMEOUT_S
    #: Enc2 zero blocks precomputed between steps; None: :data:`AUTO_POOL_STEPS` steps' worth
    pool_capacity: int | None = None
    #: round trips made (and thrown away) before the agent declares itself ready
    warm_up_rounds: int = WARM_UP_ROUNDS
    metrics_out: Path | None = None
    faults: FaultConfig | None = None

    @property
    def deadline_s(self) -> float:
        """Measurement-to-command deadline in seconds."""
        if self.deadline_ms is not None:
            return self.deadline_ms / 1000.0
        if self.lockstep:
            return LOCKSTEP_DEADLINE_MS / 1000.0
        return REALTIME_DEADLINE_FRACTION * self.ts

    def scenario(self) -> Scenario:
        """The scenario this agent's law is taken from (only agent_law(agent_id) is used)."""
        from protocol.control.law import ControlGains
        from protocol.control.scenario import build_scenario

        s = build_scenario(
            self.graph,
            None if self.mu is None else list(self.mu),
            gains=ControlGains(ts=self.ts),
            estimator=self.estimator,
            seed=self.seed,
        )
        if not 0 <= self.agent_id < s.graph.n_agents:
            raise ValueError(
                f"agent id {self.agent_id} outside 0..{s.graph.n_agents - 1} for graph"
                f" {s.graph.name!r}"
            )
        return s

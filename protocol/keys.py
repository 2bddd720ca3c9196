"""Every Zenoh key expression of heform, under one prefix per fleet: ``heform/{fleet}/…``.

Layout (``{id}`` is the 0-based agent id in decimal, no leading zeros)::

    heform/{fleet}/agent/{id}/register       agent → edge   Register
    heform/{fleet}/agent/{id}/register_ack   edge → agent   RegisterAck
    heform/{fleet}/agent/{id}/step           agent → edge   StepRequest
    heform/{fleet}/agent/{id}/result         edge → agent   StepResult
    heform/{fleet}/agent/{id}/error          edge → agent   ErrorMessage
    heform/{fleet}/agent/{id}/alive          agent          liveliness token (no payload)
    heform/{fleet}/edge/{edge_id}/alive      edge           liveliness token (no payload)
    heform/{fleet}/edge/{edge_id}/status     edge → anyone  EdgeStatus

The simulator's plaintext sensor/actuator traffic is deliberately NOT under this prefix: it
stands for each robot's own on-board link and lives on ``heform-sim/**``
(:mod:`protocol.sim_messages`), so that ``heform/**`` never carries a plaintext measurement.

The edge subscribes to ``heform/{fleet}/agent/*/register`` and ``…/agent/*/step``; agents
watch ``heform/{fleet}/edge/*/alive`` to learn when an edge appears or vanishes. An agent
declares its own token once it is registered and its first round trips are done: ready to
keep its deadlines (``heform up`` starts the world when every agent's token is there).

>>> step_key("lab", 2)
'heform/lab/agent/2/step'
>>> parse_agent_key("heform/lab/agent/2/step")
AgentKey(fleet='lab', agent_id=2, channel='step')
>>> expected_type("heform/lab/agent/2/step").__name__
'StepRequest'
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Final, Literal

from protocol.messages import (
    EDGE_ID_PATTERN,
    MAX_AGENT_ID,
    MESSAGE_CLASSES,
)
from protocol.wire import ErrorCode, ProtocolError, WireModel

__all__ = [
    "AGENT_CHANNELS",
    "EDGE_CHANNELS",
    "FLEET_PATTERN",
    "PREFIX",
    "AgentKey",
    "EdgeKey",
    "agent_alive_key",
    "agent_alive_pattern",
    "agent_key",
    "edge_alive_key",
    "edge_alive_pattern",
    "edge_status_key",
    "edge_status_pattern",
    "error_key",
    "expected_type",
    "parse_agent_key",
    "parse_edge_key",
    "register_ack_key",
    "register_key",
    "register_pattern",
    "result_key",
    "step_key",
    "step_pattern",
    "validate_edge_id",
    "validate_fleet",
]

PREFIX: Final = "heform"
#: the fleet every command uses unless told otherwise (both buses, every program)
DEFAULT_FLEET: Final = "default"
#: key chunks must not contain '/', '*', '$', '?' or '#' (Zenoh wildcards and reserved chars)
FLEET_PATTERN: Final = r"^[A-Za-z0-9_-]{1,64}$"
_FLEET_RE: Final = re.compile(FLEET_PATTERN)
_EDGE_ID_RE: Final = re.compile(EDGE_ID_PATTERN)
_AGENT_ID_RE: Final = re.compile(r"^(0|[1-9][0-9]{0,4})$")

AgentChannel = Literal["register", "register_ack", "step", "result", "error", "alive"]
EdgeChannel = Literal["alive", "status"]
AGENT_CHANNELS: Final[tuple[AgentChannel, ...]] = (
    "register",
    "register_ack",
    "step",
    "result",
    "error",
    "alive",
)
EDGE_CHANNELS: Final[tuple[EdgeChannel, ...]] = ("alive", "status")
#: the message a payload on each agent/edge channel must decode to ("alive" has none)
_CHANNEL_TYPE: Final[dict[str, str]] = {
    "register": "register",
    "register_ack": "register_ack",
    "step": "step",
    "result": "result",
    "error": "error",
    "status": "status",
}


@dataclass(frozen=True, slots=True)
class AgentKey:
    """A parsed ``heform/{fleet}/agent/{id}/{channel}`` key."""

    fleet: str
    agent_id: int
    channel: AgentChannel


@dataclass(frozen=True, slots=True)
class EdgeKey:
    """A parsed ``heform/{fleet}/edge/{edge_id}/{channel}`` key."""

    fleet: str
    edge_id: str
    channel: EdgeChannel


def _malformed(message: str) -> ProtocolError:
    return ProtocolError(ErrorCode.MALFORMED, message)


def validate_fleet(fleet: str) -> str:
    """``fleet`` if it is 1–64 of [A-Za-z0-9_-], else ProtocolError(MALFORMED)."""
    if not isinstance(fleet, str) or not _FLEET_RE.match(fleet):
        raise _malformed(f"fleet name {fleet!r} must match {FLEET_PATTERN}")
    return fleet


def validate_edge_id(edge_id: str) -> str:
    """``edge_id`` if it is 1–64 of [A-Za-z0-9_-], else ProtocolError(MALFORMED)."""
    if not isinstance(edge_id, str) or not _EDGE_ID_RE.match(edge_id):
        raise _malformed(f"edge id {edge_id!r} must match {EDGE_ID_PATTERN}")
    return edge_id


def _agent(agent_id: int) -> str:
    if type(agent_id) is not int or not 0 <= agent_id <= MAX_AGENT_ID:
        raise _malformed(f"agent id {agent_id!r} must be an integer in [0, {MAX_AGENT_ID}]")
    return str(agent_id)


def agent_key(fleet: str, agent_id: int, channel: AgentChannel) -> str:
    """``heform/{fleet}/agent/{id}/{channel}``."""
    if channel not in AGENT_CHANNELS:
        raise _malformed(f"unknown agent channel {channel!r}")
    return f"{PREFIX}/{validate_fleet(fleet)}/agent/{_agent(agent_id)}/{channel}"


def register_key(fleet: str, agent_id: int) -> str:
    """Where an agent publishes its Register."""
    return agent_key(fleet, agent_id, "register")


def register_ack_key(fleet: str, agent_id: int) -> str:
    """Where the edge answers a Register."""
    return agent_key(fleet, agent_id, "register_ack")


def step_key(fleet: str, agent_id: int) -> str:
    """Where an agent publishes its StepRequests."""
    return agent_key(fleet, agent_id, "step")


def result_key(fleet: str, agent_id: int) -> str:
    """Where the edge publishes StepResults for an agent."""
    return agent_key(fleet, agent_id, "result")


def error_key(fleet: str, agent_id: int) -> str:
    """Where the edge publishes ErrorMessages for an agent."""
    return agent_key(fleet, agent_id, "error")


def agent_alive_key(fleet: str, agent_id: int) -> str:
    """An agent's liveliness token: registered, warmed up, ready for its first deadline."""
    return agent_key(fleet, agent_id, "alive")


def agent_alive_pattern(fleet: str) -> str:
    """Every agent's liveliness token of a fleet (what ``heform up`` waits for)."""
    return f"{PREFIX}/{validate_fleet(fleet)}/agent/*/alive"


def register_pattern(fleet: str) -> str:
    """The edge's subscription to every agent's Register."""
    return f"{PREFIX}/{validate_fleet(fleet)}/agent/*/register"


def step_pattern(fleet: str) -> str:
    """The edge's subscription to every agent's StepRequests."""
    return f"{PREFIX}/{validate_fleet(fleet)}/agent/*/step"


def edge_alive_key(fleet: str, edge_id: str) -> str:
    """The edge's liveliness token."""
    return f"{PREFIX}/{validate_fleet(fleet)}/edge/{validate_edge_id(edge_id)}/alive"


def edge_alive_pattern(fleet: str) -> str:
    """What agents watch (liveliness subscriber) to see edges come and go."""
    return f"{PREFIX}/{validate_fleet(fleet)}/edge/*/alive"


def edge_status_key(fleet: str, edge_id: str) -> str:
    """Where an edge publishes its EdgeStatus."""
    return f"{PREFIX}/{validate_fleet(fleet)}/edge/{validate_edge_id(edge_id)}/status"


def edge_status_pattern(fleet: str) -> str:
    """Every edge's status of a fleet."""
    return f"{PREFIX}/{validate_fleet(fleet)}/edge/*/status"


def _split(key: object, section: str, fleet: str | None) -> list[str]:
    """Chunks of a heform key of the given section, checking prefix, fleet and section."""
    text = str(key)  # zenoh KeyExpr → str
    parts = text.split("/")
    if len(parts) < 3 or parts[0] != PREFIX or parts[2] != section:
        raise _malformed(f"{text[:200]!r} is not a heform {section} key")
    if not _FLEET_RE.match(parts[1]):
        raise _malformed(f"bad fleet in key {text[:200]!r}")
    if fleet is not None and parts[1] != fleet:
        raise _malformed(f"key {text[:200]!r} belongs to another fleet than {fleet!r}")
    return parts


def _parse_id(chunk: str, key: str) -> int:
    if not _AGENT_ID_RE.match(chunk) or int(chunk) > MAX_AGENT_ID:
        raise _malformed(f"bad agent id in key {key[:200]!r}")
    return int(chunk)


def parse_agent_key(key: object, fleet: str | None = None) -> AgentKey:
    """(fleet, agent id, channel) of an agent key; MALFORMED for anything else."""
    parts = _split(key, "agent", fleet)
    if len(parts) != 5 or parts[4] not in AGENT_CHANNELS:
        raise _malformed(f"{str(key)[:200]!r} is not a heform agent key")
    channel: AgentChannel = parts[4]
    return AgentKey(parts[1], _parse_id(parts[3], str(key)), channel)


def parse_edge_key(key: object, fleet: str | None = None) -> EdgeKey:
    """(fleet, edge id, channel) of an edge key; MALFORMED for anything else."""
    parts = _split(key, "edge", fleet)
    if len(parts) != 5 or parts[4] not in EDGE_CHANNELS or not _EDGE_ID_RE.match(parts[3]):
        raise _malformed(f"{str(key)[:200]!r} is not a heform edge key")
    channel: EdgeChannel = parts[4]
    return EdgeKey(parts[1], parts[3], channel)


def expected_type(key: object) -> type[WireModel]:
    """The message class a payload on this agent or edge key must decode to."""
    text = str(key)
    parts = text.split("/")
    channel: str
    if len(parts) > 2 and parts[2] == "agent":
        channel = parse_agent_key(text).channel
    else:
        channel = parse_edge_key(text).channel
    if channel == "alive":
        raise _malformed("liveliness tokens carry no message")
    return MESSAGE_CLASSES[_CHANNEL_TYPE[channel]]

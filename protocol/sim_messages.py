"""Sim-link messages between ``heform sim`` and the agents: each robot's own sensor/motor wires.

These messages stand for the wires inside one robot (LIDAR → on-board computer → motor driver),
so they travel on their own key prefix, ``heform-sim/**``, never on the edge bus ``heform/**``
(which only ever carries ciphertexts). Robots are numbered from 0 on the wire.

Keys (``FLEET`` is a plain name, e.g. ``default``):

* ``heform-sim/FLEET/robot/I/measurement`` sim → agent I: :class:`Measurement` at step t;
* ``heform-sim/FLEET/robot/I/command``     agent I → sim: :class:`Command` for step t;
* ``heform-sim/FLEET/status``              sim → all: :class:`SimStatus` (heartbeat, end of run).

Payloads are msgpack maps with a version ``v`` (= 1) and a ``type``; decoding is strict (no extra
keys, no bools for numbers, finite floats only) and fails with a :class:`SimMessageError`.

    >>> m = Measurement(robot=0, t=3, time_s=0.3, neighbours=[Neighbour(id=1, x=0.8, y=0.0)])
    >>> decode(encode(m)) == m
    True
    >>> measurement_key("default", 0)
    'heform-sim/default/robot/0/measurement'
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Annotated, Any, Final, Literal, TypeVar

import msgpack
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from protocol.control.law import AgentMeasurement
from protocol.keys import DEFAULT_FLEET  # the sim link shares the edge bus's fleet name

__all__ = [
    "COMMAND_STATUSES",
    "DEFAULT_FLEET",
    "MAX_MESSAGE_BYTES",
    "SIM_PREFIX",
    "VERSION",
    "Command",
    "CommandStatus",
    "FleetNameError",
    "Measurement",
    "MessageDecodeError",
    "MessageSchemaError",
    "Neighbour",
    "SimMessage",
    "SimMessageError",
    "SimStatus",
    "UnexpectedMessageTypeError",
    "UnsupportedVersionError",
    "check_fleet",
    "command_key",
    "command_wildcard",
    "decode",
    "decode_as",
    "encode",
    "measurement_key",
    "measurement_wildcard",
    "robot_from_key",
    "status_key",
]

VERSION: Final = 1
SIM_PREFIX: Final[str] = "heform-sim"
# A measurement of 1000 neighbours is ~30 KB; anything much larger is not ours.
MAX_MESSAGE_BYTES: Final[int] = 256 * 1024
# Robot ids and steps must fit a signed 64-bit msgpack integer.
MAX_INT: Final[int] = 2**63 - 1
COMMAND_STATUSES: Final[tuple[str, ...]] = ("ok", "hold", "stop")
# A fleet name is one key-expression chunk: no '/', no wildcards or '$'.
_FLEET_RE: Final[re.Pattern[str]] = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")
_ROBOT_KEY_RE: Final[re.Pattern[str]] = re.compile(
    rf"^{SIM_PREFIX}/([^/]+)/robot/(0|[1-9][0-9]*)/(measurement|command)$"
)

CommandStatus = Literal["ok", "hold", "stop"]
Index = Annotated[int, Field(ge=0, le=MAX_INT)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
NonNegativeFinite = Annotated[float, Field(allow_inf_nan=False, ge=0.0)]


class SimMessageError(ValueError):
    """A sim-link payload that cannot be accepted."""


class MessageDecodeError(SimMessageError):
    """Not a msgpack map (bad bytes, wrong top-level type, too large)."""


class UnsupportedVersionError(SimMessageError):
    """A message version other than :data:`VERSION`."""


class MessageSchemaError(SimMessageError):
    """A map whose fields do not match the message type (missing, extra, wrong type, range)."""


class UnexpectedMessageTypeError(SimMessageError):
    """A valid message of another type than the one expected on this key."""


class FleetNameError(SimMessageError):
    """A fleet name that is not a single plain key-expression chunk."""


_CONFIG: Final[ConfigDict] = ConfigDict(frozen=True, extra="forbid", strict=True)


class _Versioned(BaseModel):
    """Common header: version ``v`` (bools refused even though True == 1)."""

    model_config = _CONFIG
    v: Literal[1] = VERSION

    @field_validator("v", mode="before")
    @classmethod
    def _no_bool_version(cls, value: Any) -> Any:
        """``True == 1`` in Python; a bool is not a version number."""
        if isinstance(value, bool):
            raise ValueError("version must be an integer")
        return value


class Neighbour(BaseModel):
    """Neighbour ``id`` (0-based) at (x, y) metres in the measuring robot's body frame."""

    model_config = _CONFIG
    id: Index
    x: Finite
    y: Finite


class Measurement(_Versioned):
    """Robot ``robot``'s LIDAR view at step ``t`` (simulated time ``time_s``)."""

    type: Literal["measurement"] = "measurement"
    robot: Index
    t: Index
    time_s: NonNegativeFinite
    neighbours: tuple[Neighbour, ...] = ()

    @field_validator("neighbours", mode="before")
    @classmethod
    def _list_to_tuple(cls, value: Any) -> Any:
        """msgpack and callers hand lists; the frozen model keeps a tuple."""
        return tuple(value) if isinstance(value, list) else value

    @field_validator("neighbours")
    @classmethod
    def _unique_neighbours(cls, value: tuple[Neighbour, ...]) -> tuple[Neighbour, ...]:
        """Each neighbour appears once."""
        ids = [n.id for n in value]
        if len(set(ids)) != len(ids):
            raise ValueError(f"duplicate neighbour ids {ids}")
        return value

    def relative(self) -> dict[int, tuple[float, float]]:
        """{neighbour id: (x, y)} in the robot's body frame."""
        return {n.id: (n.x, n.y) for n in self.neighbours}

    def to_agent_measurement(self) -> AgentMeasurement:
        """The control law's view of this message."""
        return AgentMeasurement.from_mapping(self.robot, self.relative())

    @classmethod
    def from_agent_measurement(cls, m: AgentMeasurement, t: int, time_s: float) -> Measurement:
        """Wrap a world's AgentMeasurement for step t."""
        items = sorted(m.relative.items())
        nbrs = [Neighbour(id=int(j), x=float(r[0]), y=float(r[1])) for j, r in items]
        return cls(robot=m.agent, t=t, time_s=time_s, neighbours=tuple(nbrs))


class Command(_Versioned):
    """Agent ``robot``'s body-frame velocity (m/s) for step ``t``.

    ``status``: ``ok`` apply (vx, vy); ``hold`` stand still this step (e.g. a failed decryption);
    ``stop`` the agent is leaving: stand still from now on (in lockstep the sim stops waiting for
    it) — also the acknowledgement of a ``SimStatus(done=True)``.
    """

    type: Literal["command"] = "command"
    robot: Index
    t: Index
    vx: Finite = 0.0
    vy: Finite = 0.0
    status: CommandStatus = "ok"


class SimStatus(_Versioned):
    """Simulator heartbeat: current step, mode, fleet size; ``done`` once the run has ended."""

    type: Literal["sim_status"] = "sim_status"
    t: Index
    time_s: NonNegativeFinite
    done: bool = False
    lockstep: bool = False
    n_robots: Annotated[int, Field(ge=1, le=MAX_INT)]


SimMessage = Measurement | Command | SimStatus
M = TypeVar("M", Measurement, Command, SimStatus)
_BY_TYPE: Final[Mapping[str, type[BaseModel]]] = {
    "measurement": Measurement,
    "command": Command,
    "sim_status": SimStatus,
}


def encode(message: SimMessage) -> bytes:
    """msgpack bytes of a message (floats as float64, so values round-trip exactly)."""
    return msgpack.packb(message.model_dump(mode="python"), use_bin_type=True)


def _unpack(payload: bytes | bytearray | memoryview) -> dict[str, Any]:
    """The payload as a msgpack map with string keys."""
    data = bytes(payload)
    if len(data) > MAX_MESSAGE_BYTES:
        raise MessageDecodeError(f"message of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True)
    except Exception as exc:  # msgpack raises several unrelated types (ExtraData, ValueError…)
        raise MessageDecodeError(f"not a msgpack message: {exc}") from None
    if not isinstance(obj, dict):
        raise MessageDecodeError(f"expected a msgpack map, got {type(obj).__name__}")
    return obj


def decode(payload: bytes | bytearray | memoryview) -> SimMessage:
    """Decode any sim-link message; SimMessageError subclasses on any defect."""
    obj = _unpack(payload)
    version = obj.get("v")
    if isinstance(version, bool) or version != VERSION:
        raise UnsupportedVersionError(f"unsupported message version {version!r} (want {VERSION})")
    kind = obj.get("type")
    model = _BY_TYPE.get(kind) if isinstance(kind, str) else None
    if model is None:
        raise MessageSchemaError(f"unknown message type {kind!r}")
    try:
        return model.model_validate(obj)  # type: ignore[return-value]
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise MessageSchemaError(f"bad {kind} message: {where}: {first['msg']}") from None


def decode_as(payload: bytes | bytearray | memoryview, model: type[M]) -> M:
    """Decode and insist on one message type."""
    msg = decode(payload)
    if not isinstance(msg, model):
        raise UnexpectedMessageTypeError(f"expected {model.__name__}, got {type(msg).__name__}")
    return msg


def check_fleet(fleet: str) -> str:
    """Return ``fleet`` if it is a plain key chunk (letters, digits, ``_ . -``), else raise."""
    if not isinstance(fleet, str) or not _FLEET_RE.match(fleet):
        raise FleetNameError(
            f"bad fleet name {fleet!r}: use 1-64 letters, digits, '_', '.', '-' (no '/', '*', '$')"
        )
    return fleet


def _robot(robot: int) -> int:
    """A valid 0-based robot index."""
    if isinstance(robot, bool) or not isinstance(robot, int) or not 0 <= robot <= MAX_INT:
        raise ValueError(f"robot index must be a non-negative integer, got {robot!r}")
    return robot


def measurement_key(fleet: str, robot: int) -> str:
    """Where the sim publishes robot ``robot``'s measurements."""
    return f"{SIM_PREFIX}/{check_fleet(fleet)}/robot/{_robot(robot)}/measurement"


def command_key(fleet: str, robot: int) -> str:
    """Where agent ``robot`` publishes its velocity commands."""
    return f"{SIM_PREFIX}/{check_fleet(fleet)}/robot/{_robot(robot)}/command"


def status_key(fleet: str) -> str:
    """Where the sim publishes its SimStatus."""
    return f"{SIM_PREFIX}/{check_fleet(fleet)}/status"


def measurement_wildcard(fleet: str) -> str:
    """Every robot's measurement key of a fleet."""
    return f"{SIM_PREFIX}/{check_fleet(fleet)}/robot/*/measurement"


def command_wildcard(fleet: str) -> str:
    """Every robot's command key of a fleet (what the sim subscribes to)."""
    return f"{SIM_PREFIX}/{check_fleet(fleet)}/robot/*/command"


def robot_from_key(key: str) -> int:
    """The robot index in a measurement or command key (ValueError otherwise)."""
    m = _ROBOT_KEY_RE.match(str(key))
    if m is None:
        raise ValueError(f"not a {SIM_PREFIX} robot key: {key!r}")
    return int(m.group(2))

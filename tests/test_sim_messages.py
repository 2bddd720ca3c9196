"""protocol.sim_messages: round trips (hypothesis), strict decoding, typed errors, keys."""

from __future__ import annotations

import contextlib
import math
from typing import Any

import msgpack
import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocol.control.law import AgentMeasurement
from protocol.sim_messages import (
    Command,
    FleetNameError,
    Measurement,
    MessageDecodeError,
    MessageSchemaError,
    Neighbour,
    SimMessageError,
    SimStatus,
    UnexpectedMessageTypeError,
    UnsupportedVersionError,
    command_key,
    command_wildcard,
    decode,
    decode_as,
    encode,
    measurement_key,
    measurement_wildcard,
    robot_from_key,
    status_key,
)

finite = st.floats(allow_nan=False, allow_infinity=False)
index = st.integers(min_value=0, max_value=2**63 - 1)
neighbours = st.lists(
    st.builds(Neighbour, id=st.integers(0, 10_000), x=finite, y=finite),
    max_size=20,
    unique_by=lambda n: n.id,
)
measurements = st.builds(
    Measurement,
    robot=index,
    t=index,
    time_s=st.floats(min_value=0, allow_nan=False, allow_infinity=False),
    neighbours=neighbours,
)
commands = st.builds(
    Command,
    robot=index,
    t=index,
    vx=finite,
    vy=finite,
    status=st.sampled_from(["ok", "hold", "stop"]),
)
statuses = st.builds(
    SimStatus,
    t=index,
    time_s=st.floats(min_value=0, allow_nan=False, allow_infinity=False),
    done=st.booleans(),
    lockstep=st.booleans(),
    n_robots=st.integers(1, 1000),
)


@given(st.one_of(measurements, commands, statuses))
def test_round_trip(message: Measurement | Command | SimStatus) -> None:
    """decode(encode(m)) == m, exactly (floats travel as float64)."""
    assert decode(encode(message)) == message
    assert decode_as(encode(message), type(message)) == message


def _raw(**fields: Any) -> bytes:
    """A msgpack map with a valid command header plus ``fields``."""
    base: dict[str, Any] = {"v": 1, "type": "command", "robot": 0, "t": 0}
    base.update(fields)
    return msgpack.packb({k: v for k, v in base.items() if v is not ...})


@pytest.mark.parametrize(
    ("payload", "error"),
    [
        (b"", MessageDecodeError),
        (b"\xc1", MessageDecodeError),
        (msgpack.packb([1, 2]), MessageDecodeError),
        (msgpack.packb({1: 2}), MessageDecodeError),
        (msgpack.packb({"v": 1, "type": "command"}) + b"\x00", MessageDecodeError),
        (b"\x81" + b"\xa1a" + b"\xc4" + b"\xff" * 4, MessageDecodeError),
        (_raw(v=2), UnsupportedVersionError),
        (_raw(v=True), UnsupportedVersionError),
        (_raw(v=...), UnsupportedVersionError),
        (_raw(type="teleport"), MessageSchemaError),
        (_raw(type=...), MessageSchemaError),
        (_raw(robot=...), MessageSchemaError),
        (_raw(robot=-1), MessageSchemaError),
        (_raw(robot=True), MessageSchemaError),
        (_raw(robot=1.0), MessageSchemaError),
        (_raw(t="3"), MessageSchemaError),
        (_raw(vx=math.inf), MessageSchemaError),
        (_raw(vy=math.nan), MessageSchemaError),
        (_raw(vx="0.1"), MessageSchemaError),
        (_raw(status="go"), MessageSchemaError),
        (_raw(extra=1), MessageSchemaError),
        (
            msgpack.packb(
                {"v": 1, "type": "measurement", "robot": 0, "t": 0, "time_s": 0.0,
                 "neighbours": [{"id": 1, "x": 0.0, "y": 0.0}, {"id": 1, "x": 1.0, "y": 0.0}]}
            ),
            MessageSchemaError,
        ),
        (
            msgpack.packb(
                {"v": 1, "type": "measurement", "robot": 0, "t": 0, "time_s": -1.0,
                 "neighbours": []}
            ),
            MessageSchemaError,
        ),
        (
            msgpack.packb(
                {"v": 1, "type": "measurement", "robot": 0, "t": 0, "time_s": 0.0,
                 "neighbours": [{"id": 1, "x": 0.0}]}
            ),
            MessageSchemaError,
        ),
        (
            msgpack.packb(
                {"v": 1, "type": "sim_status", "t": 0, "time_s": 0.0, "done": 1,
                 "lockstep": False, "n_robots": 3}
            ),
            MessageSchemaError,
        ),
        (msgpack.packb({"v": 1, "type": "x" * 300_000}), MessageDecodeError),
    ],
)  # fmt: skip
def test_malformed_payloads_raise_typed_errors(payload: bytes, error: type[Exception]) -> None:
    """Every defect maps to one SimMessageError subclass (itself a ValueError)."""
    with pytest.raises(error):
        decode(payload)
    assert issubclass(error, SimMessageError) and issubclass(error, ValueError)


@given(st.binary(max_size=200))
def test_arbitrary_bytes_never_escape_typed_errors(data: bytes) -> None:
    """Random bytes decode to a message or raise a SimMessageError, nothing else."""
    with contextlib.suppress(SimMessageError):
        decode(data)


def test_decode_as_insists_on_the_type() -> None:
    """A valid status where a command is expected is an UnexpectedMessageTypeError."""
    payload = encode(SimStatus(t=1, time_s=0.1, n_robots=3))
    with pytest.raises(UnexpectedMessageTypeError):
        decode_as(payload, Command)


def test_models_are_frozen_and_strict() -> None:
    """No mutation after construction; no bools or strings for numbers."""
    c = Command(robot=0, t=0)
    with pytest.raises(ValueError):
        c.vx = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError):
        Command(robot=True, t=0)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        Command(robot=0, t=0, vx="1")  # type: ignore[arg-type]
    assert c.status == "ok" and c.v == 1 and c.type == "command"


def test_agent_measurement_conversion() -> None:
    """Measurement ⇄ AgentMeasurement keeps ids (0-based) and body-frame vectors."""
    am = AgentMeasurement.from_mapping(0, {2: (0.1, -0.2), 1: (0.8, 0.0)})
    m = Measurement.from_agent_measurement(am, t=4, time_s=0.4)
    assert [n.id for n in m.neighbours] == [1, 2]
    back = m.to_agent_measurement()
    assert back.agent == 0
    assert {j: tuple(v) for j, v in back.relative.items()} == {1: (0.8, 0.0), 2: (0.1, -0.2)}


def test_keys() -> None:
    """Key builders on the heform-sim prefix (never heform/**), and robot parsing."""
    assert measurement_key("f1", 2) == "heform-sim/f1/robot/2/measurement"
    assert command_key("f1", 0) == "heform-sim/f1/robot/0/command"
    assert status_key("f1") == "heform-sim/f1/status"
    assert measurement_wildcard("f1") == "heform-sim/f1/robot/*/measurement"
    assert command_wildcard("f1") == "heform-sim/f1/robot/*/command"
    assert robot_from_key("heform-sim/f1/robot/12/command") == 12
    for bad in ("heform/f1/robot/1/command", "heform-sim/f1/robot/01/command",
                "heform-sim/f1/robot/x/command", "heform-sim/f1/robot/1/status"):  # fmt: skip
        with pytest.raises(ValueError):
            robot_from_key(bad)
    for fleet in ("", "a/b", "a*", "$x", "-x", "x" * 65, "a b"):
        with pytest.raises(FleetNameError):
            measurement_key(fleet, 0)
    with pytest.raises(ValueError):
        command_key("f1", -1)

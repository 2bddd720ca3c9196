"""Zenoh key expressions: the documented layout, parsing round trips, foreign keys refused."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import keys
from protocol.keys import (
    AGENT_CHANNELS,
    AgentKey,
    EdgeKey,
    agent_alive_key,
    agent_alive_pattern,
    agent_key,
    edge_alive_key,
    edge_alive_pattern,
    edge_status_key,
    edge_status_pattern,
    error_key,
    expected_type,
    parse_agent_key,
    parse_edge_key,
    register_ack_key,
    register_key,
    register_pattern,
    result_key,
    step_key,
    step_pattern,
    validate_edge_id,
    validate_fleet,
)
from protocol.messages import (
    EdgeStatus,
    ErrorMessage,
    Register,
    RegisterAck,
    StepRequest,
    StepResult,
)
from protocol.wire import ErrorCode, ProtocolError

fleets = st.from_regex(r"\A[A-Za-z0-9_-]{1,64}\Z")
agent_ids = st.integers(0, 65535)


def test_documented_layout() -> None:
    f = "lab-1"
    assert register_key(f, 0) == "heform/lab-1/agent/0/register"
    assert register_ack_key(f, 0) == "heform/lab-1/agent/0/register_ack"
    assert step_key(f, 12) == "heform/lab-1/agent/12/step"
    assert result_key(f, 12) == "heform/lab-1/agent/12/result"
    assert error_key(f, 12) == "heform/lab-1/agent/12/error"
    assert edge_alive_key(f, "edge-1") == "heform/lab-1/edge/edge-1/alive"
    assert edge_status_key(f, "edge-1") == "heform/lab-1/edge/edge-1/status"
    assert edge_alive_pattern(f) == "heform/lab-1/edge/*/alive"
    assert edge_status_pattern(f) == "heform/lab-1/edge/*/status"
    assert step_pattern(f) == "heform/lab-1/agent/*/step"
    assert register_pattern(f) == "heform/lab-1/agent/*/register"
    assert agent_alive_key(f, 3) == "heform/lab-1/agent/3/alive"
    assert agent_alive_pattern(f) == "heform/lab-1/agent/*/alive"


def test_every_key_is_under_the_fleet_prefix() -> None:
    builders = [
        n for n in keys.__all__ if n.endswith(("_key", "_pattern")) and not n.startswith("parse")
    ]
    assert len(builders) >= 10
    for name in builders:
        fn = getattr(keys, name)
        if name == "agent_key":
            key = fn("f", 1, "step")
        elif name.startswith("edge_") and name.endswith("_key"):
            key = fn("f", "e")
        elif name.endswith("_pattern"):
            key = fn("f")
        else:
            key = fn("f", 1)
        assert key.startswith("heform/f/"), name


@settings(max_examples=60, deadline=None)
@given(fleets, agent_ids, st.sampled_from(AGENT_CHANNELS))
def test_agent_key_round_trip(fleet: str, agent_id: int, channel: str) -> None:
    key = agent_key(fleet, agent_id, channel)  # type: ignore[arg-type]
    assert parse_agent_key(key) == AgentKey(fleet, agent_id, channel)  # type: ignore[arg-type]
    assert parse_agent_key(key, fleet=fleet).agent_id == agent_id


@settings(max_examples=40, deadline=None)
@given(fleets, fleets, st.sampled_from(["alive", "status"]))
def test_edge_key_round_trip(fleet: str, edge_id: str, channel: str) -> None:
    key = edge_alive_key(fleet, edge_id) if channel == "alive" else edge_status_key(fleet, edge_id)
    assert parse_edge_key(key) == EdgeKey(fleet, edge_id, channel)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "key",
    [
        "",
        "heform",
        "other/lab/agent/1/step",
        "heform/lab/agent/1",
        "heform/lab/agent/1/step/extra",
        "heform/lab/agent/01/step",
        "heform/lab/agent/-1/step",
        "heform/lab/agent/65536/step",
        "heform/lab/agent/*/step",
        "heform/lab/agent/1/teleport",
        "heform/l*b/agent/1/step",
        "heform//agent/1/step",
        "heform/lab/edge/1/alive",
        "heform/lab/sim/1/step",
        "Heform/lab/agent/1/step",
    ],
)
def test_foreign_agent_keys(key: str) -> None:
    with pytest.raises(ProtocolError) as info:
        parse_agent_key(key)
    assert info.value.code is ErrorCode.MALFORMED


def test_foreign_edge_keys() -> None:
    for key in (
        "heform/lab/edge/e/alive/x",
        "heform/lab/edge/e*/alive",
        "heform/lab/edge/e/ping",
        "heform/lab/agent/1/step",
    ):
        with pytest.raises(ProtocolError):
            parse_edge_key(key)
    # The simulator's plaintext link never uses the edge bus's prefix.
    for key in ("heform/lab/sim/1/command", "heform-sim/lab/robot/1/command"):
        with pytest.raises(ProtocolError):
            parse_agent_key(key)
    with pytest.raises(ProtocolError):
        parse_agent_key("heform/lab/agent/1/step", fleet="other")


@pytest.mark.parametrize(
    "fleet", ["", "a/b", "a*", "a$b", "x" * 65, "a b", "ü", "a?", "a#", None, 3]
)
def test_fleet_validation(fleet: object) -> None:
    with pytest.raises(ProtocolError) as info:
        validate_fleet(fleet)  # type: ignore[arg-type]
    assert info.value.code is ErrorCode.MALFORMED
    with pytest.raises(ProtocolError):
        step_key(fleet, 1)  # type: ignore[arg-type]


def test_ids_validated_when_building() -> None:
    assert validate_fleet("A_z-9") == "A_z-9"
    assert validate_edge_id("edge_1") == "edge_1"
    for bad in (-1, 65536, True, "1", 1.0):
        with pytest.raises(ProtocolError):
            step_key("f", bad)  # type: ignore[arg-type]
    with pytest.raises(ProtocolError):
        edge_alive_key("f", "e/1")
    with pytest.raises(ProtocolError):
        agent_key("f", 1, "teleport")  # type: ignore[arg-type]


def test_expected_types() -> None:
    assert expected_type(register_key("f", 1)) is Register
    assert expected_type(register_ack_key("f", 1)) is RegisterAck
    assert expected_type(step_key("f", 1)) is StepRequest
    assert expected_type(result_key("f", 1)) is StepResult
    assert expected_type(error_key("f", 1)) is ErrorMessage
    assert expected_type(edge_status_key("f", "e")) is EdgeStatus
    no_message = (edge_alive_key("f", "e"), agent_alive_key("f", 1))
    for key in (*no_message, "heform/f/sim/1/command", "nope"):
        with pytest.raises(ProtocolError):
            expected_type(key)

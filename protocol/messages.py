"""The messages between agents and the edge, version 1: immutable pydantic models.

Every message is a map whose first two fields are ``v`` (always 1) and ``type`` (the
discriminator); every field is present on the wire (nil-able fields as nil). Agent ids are the
0-based indices of the formation; edge labels are 1-based ``"TAIL-HEAD"`` as on the command
line (agent id 0 is the ``1`` of ``"1-2"``). Ciphertexts travel as
:class:`~protocol.wire.CiphertextBlock`; each position fixes its kind and message shape.

Sequence: ``register`` → ``register_ack``; ``step`` → ``result`` or ``error``; an ``error`` with
``UNKNOWN_KEY_SET`` tells the agent to register again (see docs/protocol.md).

>>> ack = RegisterAck(agent_id=0, key_set_id="ab" * 32, edge_id="edge-1")
>>> ack.type, ack.v
('register_ack', 1)
>>> ErrorMessage(code=ErrorCode.STALE_SEQ, message="seq 3 < 5", seq=3, agent_id=0).code.value
'STALE_SEQ'
>>> parse_edge_label("3-1")
(3, 1)
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterator
from typing import Annotated, Final, Literal

from pydantic import AfterValidator, Field, JsonValue, StrictBool, StrictInt
from pydantic import model_validator as _model_validator
from pydantic_core import PydanticCustomError

from protocol.wire import (
    PARAM_SET_PATTERN,
    PROTOCOL_VERSION,
    CiphertextBlock,
    ErrorCode,
    Kind,
    WireModel,
)

__all__ = [
    "EDGE_ID_PATTERN",
    "EDGE_LABEL_PATTERN",
    "EVAL_KEY_ORDER",
    "KEY_SET_DOMAIN",
    "MAX_AGENT_ID",
    "MAX_EDGES",
    "MAX_ERROR_TEXT",
    "MAX_SEQ",
    "MESSAGE_CLASSES",
    "PROTOCOL_VERSION",
    "CiphertextBlock",
    "EdgeInput",
    "EdgeOutput",
    "EdgeSpec",
    "EdgeStatus",
    "ErrorCode",
    "ErrorMessage",
    "EstimatorInput",
    "EvalKeys",
    "Message",
    "Register",
    "RegisterAck",
    "StepRequest",
    "StepResult",
    "edge_label",
    "key_set_id",
    "parse_edge_label",
]

#: an agent sees a handful of neighbours; 64 bounds the work one request can demand
MAX_EDGES: Final = 64
#: agent ids appear in key expressions and labels; 16 bits is far beyond any fleet here
MAX_AGENT_ID: Final = 65535
#: seq travels as a msgpack int; keep it inside int64 so every language can hold it
MAX_SEQ: Final = (1 << 63) - 1
MAX_COUNTER: Final = (1 << 63) - 1
MAX_ERROR_TEXT: Final = 1024
#: ids that appear inside Zenoh key expressions: no '/', '*', '$', '?', '#'
EDGE_ID_PATTERN: Final = r"^[A-Za-z0-9_-]{1,64}$"
EDGE_LABEL_PATTERN: Final = r"^[1-9][0-9]{0,4}-[1-9][0-9]{0,4}$"
KEY_SET_ID_PATTERN: Final = r"^[0-9a-f]{64}$"
#: the fixed order in which key_set_id hashes the evaluation keys
EVAL_KEY_ORDER: Final = ("c1", "c2", "one", "gain")
KEY_SET_DOMAIN: Final = b"heform/key-set/v1\x00"

AgentId = Annotated[StrictInt, Field(ge=0, le=MAX_AGENT_ID, description="0-based agent index")]
Seq = Annotated[StrictInt, Field(ge=0, le=MAX_SEQ, description="request sequence number")]
Counter = Annotated[StrictInt, Field(ge=0, le=MAX_COUNTER)]
EdgeId = Annotated[str, Field(strict=True, pattern=EDGE_ID_PATTERN, description="edge server id")]
KeySetId = Annotated[
    str, Field(strict=True, pattern=KEY_SET_ID_PATTERN, description="hex SHA-256, see key_set_id")
]
EdgeLabel = Annotated[
    str,
    Field(strict=True, pattern=EDGE_LABEL_PATTERN, description='1-based "TAIL-HEAD", e.g. "1-2"'),
]
Seconds = Annotated[float, Field(strict=True, ge=0, allow_inf_nan=False)]


def _bad(kind: str, message: str) -> PydanticCustomError:
    """A validation error the codec maps onto an ErrorCode (see codec._CUSTOM_CODES)."""
    return PydanticCustomError(f"heform_{kind}", message)


def _expect(kind: Kind, shape: tuple[int, ...]) -> Callable[[CiphertextBlock], CiphertextBlock]:
    """Validator of a block position: fixed kind and message shape (BAD_SHAPE otherwise)."""

    def check(block: CiphertextBlock) -> CiphertextBlock:
        if block.kind != kind or tuple(block.shape) != shape:
            raise _bad(
                "bad_shape",
                f"{block.kind} block of shape {list(block.shape)} where {kind} of shape "
                f"{list(shape)} is required",
            )
        return block

    return check


def _schema(kind: Kind, shape: tuple[int, ...]) -> dict[str, JsonValue]:
    """JSON Schema annotations of a block position (for implementers in other languages)."""
    return {"x-heform-kind": kind, "x-heform-shape": list(shape)}


Enc2Scalar = Annotated[
    CiphertextBlock,
    AfterValidator(_expect("enc2", ())),
    Field(json_schema_extra=_schema("enc2", ())),
]
Enc2Pair = Annotated[
    CiphertextBlock,
    AfterValidator(_expect("enc2", (2,))),
    Field(json_schema_extra=_schema("enc2", (2,))),
]
EncScalar = Annotated[
    CiphertextBlock,
    AfterValidator(_expect("enc", ())),
    Field(json_schema_extra=_schema("enc", ())),
]
EncPair = Annotated[
    CiphertextBlock,
    AfterValidator(_expect("enc", (2,))),
    Field(json_schema_extra=_schema("enc", (2,))),
]


def parse_edge_label(label: str) -> tuple[int, int]:
    """(tail, head), 1-based, of a ``"TAIL-HEAD"`` label (ValueError if it is not one)."""
    tail_s, sep, head_s = label.partition("-")
    if not sep or not tail_s.isdigit() or not head_s.isdigit():
        raise ValueError(f"edge label {label!r} is not TAIL-HEAD")
    tail, head = int(tail_s), int(head_s)
    if tail == head or not 1 <= tail <= MAX_AGENT_ID + 1 or not 1 <= head <= MAX_AGENT_ID + 1:
        raise ValueError(
            f"edge label {label!r} needs two different agents in 1..{MAX_AGENT_ID + 1}"
        )
    return tail, head


def edge_label(tail: int, head: int) -> str:
    """The 1-based label of edge tail → head from 0-based indices: ``edge_label(0, 1)`` = "1-2"."""
    return f"{tail + 1}-{head + 1}"


def _check_edges(agent_id: int, labels: list[str], estimating: list[bool] | None = None) -> None:
    """Edges unique, each incident to the agent, estimating only where the agent is the tail."""
    if len(set(labels)) != len(labels):
        raise _bad("malformed", "an edge appears twice")
    me = agent_id + 1
    for i, label in enumerate(labels):
        try:
            tail, head = parse_edge_label(label)
        except ValueError as exc:
            raise _bad("malformed", str(exc)) from None
        if me not in (tail, head):
            raise _bad("malformed", f"edge {label} does not touch agent {me} (agent_id {agent_id})")
        if estimating is not None and estimating[i] and tail != me:
            raise _bad("malformed", f"edge {label}: only the tail (agent {tail}) can estimate")


def _one_param_set(blocks: Iterator[CiphertextBlock], where: str) -> str | None:
    """All blocks of one message share one parameter set (WRONG_PARAM_SET otherwise)."""
    names = {b.param_set for b in blocks}
    if len(names) > 1:
        raise _bad("wrong_param_set", f"{where} mixes parameter sets {sorted(names)}")
    return next(iter(names), None)


class EvalKeys(WireModel):
    """The agent's encrypted gains, stored by the edge: Enc2 of quantised c1, c2, 1 and Ts·κ/s1."""

    c1: Enc2Scalar = Field(description="Enc2 of the quantised gain c1")
    c2: Enc2Scalar = Field(description="Enc2 of the quantised gain c2")
    one: Enc2Scalar = Field(description="Enc2(1): carries the estimator state forward")
    gain: Enc2Scalar = Field(description="Enc2 of ⌈Ts·κ/s1⌋, the estimator's integrator gain")

    def blocks(self) -> Iterator[CiphertextBlock]:
        """The four keys in :data:`EVAL_KEY_ORDER`."""
        for name in EVAL_KEY_ORDER:
            yield getattr(self, name)

    @_model_validator(mode="after")
    def _same_set(self) -> EvalKeys:
        """The four keys belong to one parameter set."""
        _one_param_set(self.blocks(), "eval_keys")
        return self


def key_set_id(eval_keys: EvalKeys) -> str:
    """Hex SHA-256 over the domain tag, the parameter set and the four keys' bytes (in order).

    Input: ``b"heform/key-set/v1\\x00"``, u16le(len(param_set)) ‖ param_set (UTF-8), then for
    c1, c2, one, gain: u64le(len(data)) ‖ data.
    """
    h = hashlib.sha256(KEY_SET_DOMAIN)
    name = eval_keys.c1.param_set.encode()
    h.update(len(name).to_bytes(2, "little"))
    h.update(name)
    for block in eval_keys.blocks():
        h.update(len(block.data).to_bytes(8, "little"))
        h.update(block.data)
    return h.hexdigest()


class EdgeSpec(WireModel):
    """One edge of the registering agent and whether the agent runs its mismatch estimator."""

    edge: EdgeLabel
    estimating: Annotated[StrictBool, Field(description="true only where the agent is the tail")]


class Register(WireModel):
    """Agent → edge: store my evaluation keys and edges; answered by :class:`RegisterAck`.

    Registering again with the same keys is idempotent, except that it replaces the stored
    edges and estimating flags with the message's; new keys replace the old key set.

    >>> from protocol.crypto.rng import CryptoRng
    >>> from protocol.wire import block_from_ciphertext, context_for
    >>> from protocol.crypto.secret import secret_context_for
    >>> ctx, rng = secret_context_for("paper@N1"), CryptoRng.from_seed(1)
    >>> sk = ctx.keygen(rng)
    >>> keys = EvalKeys(**{
    ...     k: block_from_ciphertext(ctx.enc2(sk, m, rng))
    ...     for k, m in {"c1": 100, "c2": 100, "one": 1, "gain": 100}.items()})
    >>> reg = Register(agent_id=0, param_set="paper@N1", key_set_id=key_set_id(keys),
    ...                eval_keys=keys, edges=[EdgeSpec(edge="1-2", estimating=True),
    ...                                       EdgeSpec(edge="3-1", estimating=False)])
    >>> reg.type, len(reg.key_set_id), reg.edges[1].edge
    ('register', 64, '3-1')
    """

    v: Literal[1] = PROTOCOL_VERSION
    type: Literal["register"] = "register"
    agent_id: AgentId
    param_set: Annotated[str, Field(strict=True, pattern=PARAM_SET_PATTERN)]
    key_set_id: KeySetId
    eval_keys: EvalKeys
    edges: Annotated[tuple[EdgeSpec, ...], Field(min_length=1, max_length=MAX_EDGES)]

    @_model_validator(mode="after")
    def _consistent(self) -> Register:
        """Keys of the declared set, key_set_id their hash, edges incident and unique."""
        if self.eval_keys.c1.param_set != self.param_set:
            raise _bad(
                "wrong_param_set",
                f"eval_keys are of {self.eval_keys.c1.param_set!r}, message says "
                f"{self.param_set!r}",
            )
        if key_set_id(self.eval_keys) != self.key_set_id:
            raise _bad("malformed", "key_set_id is not the hash of eval_keys")
        _check_edges(
            self.agent_id, [e.edge for e in self.edges], [e.estimating for e in self.edges]
        )
        return self


class RegisterAck(WireModel):
    """Edge → agent: the key set is stored; steps may now name ``key_set_id``."""

    v: Literal[1] = PROTOCOL_VERSION
    type: Literal["register_ack"] = "register_ack"
    agent_id: AgentId
    key_set_id: KeySetId
    edge_id: EdgeId


class EstimatorInput(WireModel):
    """Ciphertexts of one estimating edge (the agent is its tail)."""

    y: EncScalar = Field(description="quantised e^tail − μ̂ (Enc, shape [])")
    mu: EncScalar = Field(description="quantised μ̂ for the compensation term")
    xi: EncScalar = Field(
        description="estimator state ξ̄̄: the last xi_next (evolve) or a fresh Enc (refresh)"
    )


class EdgeInput(WireModel):
    """Ciphertexts of one edge k of the requesting agent."""

    edge: EdgeLabel
    z: Enc2Pair = Field(description="Enc2 of the two components of z_k")
    z_inv: Enc2Scalar = Field(description="Enc2 of quantised ‖z_k‖⁻¹")
    e: EncScalar = Field(description="Enc of the quantised distance error e_k")
    estimator: EstimatorInput | None = Field(
        default=None,
        description="present exactly on the edges registered as estimating (else MALFORMED)",
    )


class StepRequest(WireModel):
    """Agent → edge: evaluate my control law on these ciphertexts; answered once per seq.

    ``mode`` "evolve" passes the estimator states back as received (noise accumulates);
    "refresh" sends them freshly re-encrypted by the agent (noise reset).
    """

    v: Literal[1] = PROTOCOL_VERSION
    type: Literal["step"] = "step"
    agent_id: AgentId
    key_set_id: KeySetId
    seq: Seq
    mode: Literal["evolve", "refresh"] = "evolve"
    edges: Annotated[tuple[EdgeInput, ...], Field(min_length=1, max_length=MAX_EDGES)]

    @_model_validator(mode="after")
    def _consistent(self) -> StepRequest:
        """Edges incident and unique, one parameter set throughout."""
        _check_edges(self.agent_id, [e.edge for e in self.edges])
        _one_param_set(_step_blocks(self), "step")
        return self


def _step_blocks(req: StepRequest) -> Iterator[CiphertextBlock]:
    for e in req.edges:
        yield from (e.z, e.z_inv, e.e)
        if e.estimator is not None:
            yield from (e.estimator.y, e.estimator.mu, e.estimator.xi)


class EdgeOutput(WireModel):
    """Encrypted results of one edge; compensation and xi_next exactly on estimating edges."""

    edge: EdgeLabel
    gradient: EncPair = Field(description="Enc of c1·z_k·‖z_k‖⁻¹·e_k (2 components)")
    compensation: EncPair | None = Field(
        default=None, description="Enc of c2·z_k·‖z_k‖⁻¹·μ̂_k (estimating edges only)"
    )
    xi_next: EncScalar | None = Field(
        default=None, description="Enc of the next estimator state (estimating edges only)"
    )

    @_model_validator(mode="after")
    def _pair(self) -> EdgeOutput:
        """compensation and xi_next come together."""
        if (self.compensation is None) != (self.xi_next is None):
            raise _bad("malformed", f"edge {self.edge}: compensation and xi_next come together")
        return self


class StepResult(WireModel):
    """Edge → agent: the answer to the step with the same seq."""

    v: Literal[1] = PROTOCOL_VERSION
    type: Literal["result"] = "result"
    agent_id: AgentId
    seq: Seq
    edge_id: EdgeId
    eval_ms: Annotated[
        float, Field(strict=True, ge=0, allow_inf_nan=False, description="edge compute time")
    ]
    edges: Annotated[tuple[EdgeOutput, ...], Field(min_length=1, max_length=MAX_EDGES)]

    @_model_validator(mode="after")
    def _consistent(self) -> StepResult:
        """Edges incident and unique, one parameter set throughout."""
        _check_edges(self.agent_id, [e.edge for e in self.edges])
        _one_param_set(_result_blocks(self), "result")
        return self


def _result_blocks(res: StepResult) -> Iterator[CiphertextBlock]:
    for e in res.edges:
        yield e.gradient
        if e.compensation is not None:
            yield e.compensation
        if e.xi_next is not None:
            yield e.xi_next


class ErrorMessage(WireModel):
    """Edge → agent: the request (``seq``, if known) was refused with ``code``.

    >>> ErrorMessage(code=ErrorCode.UNKNOWN_KEY_SET, message="re-register", seq=9, agent_id=2).seq
    9
    """

    v: Literal[1] = PROTOCOL_VERSION
    type: Literal["error"] = "error"
    code: ErrorCode
    message: Annotated[str, Field(strict=True, max_length=MAX_ERROR_TEXT)]
    seq: Seq | None = None
    agent_id: AgentId | None = None


class EdgeStatus(WireModel):
    """Edge → anyone: periodic health and load figures (published on the edge's status key).

    >>> EdgeStatus(edge_id="edge-1", uptime_s=3.5, agents_cached=3, cache_capacity=64,
    ...            queue_depth=0, served=30, errors=0, workers=4).served
    30
    """

    v: Literal[1] = PROTOCOL_VERSION
    type: Literal["status"] = "status"
    edge_id: EdgeId
    uptime_s: Seconds
    agents_cached: Counter
    cache_capacity: Counter
    queue_depth: Counter
    served: Annotated[StrictInt, Field(ge=0, le=MAX_COUNTER, description="results sent")]
    errors: Annotated[StrictInt, Field(ge=0, le=MAX_COUNTER, description="errors sent")]
    workers: Annotated[StrictInt, Field(ge=1, le=4096, description="evaluation workers")]


Message = Register | RegisterAck | StepRequest | StepResult | ErrorMessage | EdgeStatus

#: ``type`` tag → model class
MESSAGE_CLASSES: Final[dict[str, type[WireModel]]] = {
    "register": Register,
    "register_ack": RegisterAck,
    "step": StepRequest,
    "result": StepResult,
    "error": ErrorMessage,
    "status": EdgeStatus,
}

"""The bottom layer of the wire contract: error vocabulary and ciphertexts as byte blocks.

A ciphertext travels as a :class:`CiphertextBlock`: its parameter set's name, its kind
(``enc`` or ``enc2``), the byte width of one entry, the *message* shape and the entries as one
byte string. Entries are the canonical representatives in [0, q) of the ciphertext's
elements in row-major order of its logical shape — ``(*shape, N+1)`` for Enc (each row
``[b, A]``), ``(*shape, l·(N+1), N+1)`` for Enc2 (row ``r = i·(N+1) + j`` carries ``B^i`` at
column ``j``) — each written as a little-endian unsigned integer of ``width`` bytes.
Ciphertexts never travel pickled or as lists of Python ints.

>>> from protocol.crypto.rng import CryptoRng
>>> from protocol.crypto.secret import secret_context_for
>>> ctx = secret_context_for("paper@N1")
>>> rng = CryptoRng.from_seed(1)
>>> sk = ctx.keygen(rng)
>>> block = block_from_ciphertext(ctx.enc(sk, [3, -4], rng))
>>> block.kind, block.width, block.shape, len(block.data)
('enc', 10, (2,), 40)
>>> ct = ciphertext_from_block(block, "paper@N1", "enc", (2,))
>>> ctx.dec(sk, ct).tolist()
[3, -4]
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from enum import StrEnum
from typing import Annotated, Final, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StrictBytes,
    StrictInt,
    ValidationInfo,
    ValidatorFunctionWrapHandler,
    WrapValidator,
)
from pydantic import model_validator as _model_validator
from pydantic.config import JsonDict
from pydantic_core import PydanticCustomError

from protocol.crypto.errors import CryptoError, ModulusRangeError
from protocol.crypto.lwe import Ciphertext, Context, Enc2Ciphertext
from protocol.crypto.params import get_preset

__all__ = [
    "MAX_BLOCK_BYTES",
    "MAX_DIM",
    "MAX_KEY_LENGTH",
    "MAX_RANK",
    "PARAM_SET_PATTERN",
    "PROTOCOL_VERSION",
    "CiphertextBlock",
    "ErrorCode",
    "Kind",
    "ProtocolError",
    "WireModel",
    "block_entries",
    "block_from_ciphertext",
    "ciphertext_from_block",
    "context_for",
    "field_names",
    "wire_width",
]

#: the one protocol version this module speaks; every message carries it as ``v``
PROTOCOL_VERSION: Final = 1
#: a block can never be larger than the largest message (register/step, 64 MiB)
MAX_BLOCK_BYTES: Final = 64 * 1024 * 1024
#: message shapes of the control law are [] and [2]; a little headroom, no more
MAX_RANK: Final = 4
MAX_DIM: Final = 1 << 16
#: ParamSet itself allows N <= 8192; ``NAME@N<n>`` bypasses its validation, so re-check here
MAX_KEY_LENGTH: Final = 8192
#: the preset names' alphabet plus '@' (``paper@N30``)
PARAM_SET_PATTERN: Final = r"^[A-Za-z0-9_.:@-]{1,64}$"
#: contexts are immutable and cheap to share; the bound stops a flood of ``@N<n>`` names
_CONTEXT_CACHE_MAX: Final = 64

Kind = Literal["enc", "enc2"]


class ErrorCode(StrEnum):
    """Why a message was refused; the value is what travels in :class:`ErrorMessage`.``code``."""

    #: not msgpack, trailing bytes, not a map, nested too deep, a value outside its allowed
    #: range or pattern, an unknown field, inconsistent fields (e.g. key_set_id ≠ hash of keys)
    MALFORMED = "MALFORMED"
    #: ``v`` is an integer other than 1
    UNSUPPORTED_VERSION = "UNSUPPORTED_VERSION"
    #: a field has the wrong msgpack type, or ``type`` is unknown / not accepted on this key
    BAD_TYPE = "BAD_TYPE"
    #: a required field (including ``v``, ``type`` and nil-able fields) is absent
    MISSING_FIELD = "MISSING_FIELD"
    #: the encoded message exceeds its size limit (checked before parsing when possible)
    OVERSIZE = "OVERSIZE"
    #: a step for an agent id that has never registered with this edge
    UNKNOWN_AGENT = "UNKNOWN_AGENT"
    #: the step's key_set_id is not (or no longer) cached by the edge: re-register
    UNKNOWN_KEY_SET = "UNKNOWN_KEY_SET"
    #: a block names an unknown parameter set, or not the one of the message / key set
    WRONG_PARAM_SET = "WRONG_PARAM_SET"
    #: a block has the wrong kind, shape, entry width or byte length for its position
    BAD_SHAPE = "BAD_SHAPE"
    #: a ciphertext entry is >= q (entries must be canonical in [0, q))
    OUT_OF_RANGE = "OUT_OF_RANGE"
    #: the (agent, key_set, seq) has already been answered
    DUPLICATE_SEQ = "DUPLICATE_SEQ"
    #: the seq is older than the newest one answered for this (agent, key_set)
    STALE_SEQ = "STALE_SEQ"
    #: the edge failed while evaluating a valid request (the message says nothing secret)
    INTERNAL = "INTERNAL"


class ProtocolError(Exception):
    """The one exception of the protocol layer: an :class:`ErrorCode`, a text, the request's seq."""

    def __init__(
        self,
        code: ErrorCode,
        message: str,
        seq: int | None = None,
        agent_id: int | None = None,
    ) -> None:
        super().__init__(f"{code.value}: {message}")
        self.code = code
        self.message = message
        self.seq = seq
        self.agent_id = agent_id

    def __repr__(self) -> str:
        return f"ProtocolError({self.code.value}, {self.message!r}, seq={self.seq})"


_contexts: dict[str, Context] = {}
_contexts_lock = threading.Lock()


def context_for(param_set: str) -> Context:
    """The shared :class:`Context` of a canonical parameter-set name (WRONG_PARAM_SET if none)."""
    ctx = _contexts.get(param_set)
    if ctx is not None:
        return ctx
    try:
        params = get_preset(param_set)
    except CryptoError as exc:
        raise ProtocolError(ErrorCode.WRONG_PARAM_SET, str(exc)) from None
    if params.name != param_set:
        # One name per set keeps key_set_id unambiguous ("paper@N10" is "paper").
        raise ProtocolError(
            ErrorCode.WRONG_PARAM_SET,
            f"parameter set {param_set!r} must be named {params.name!r} on the wire",
        )
    if not 1 <= params.n <= MAX_KEY_LENGTH:
        raise ProtocolError(
            ErrorCode.WRONG_PARAM_SET, f"key length N = {params.n} outside [1, {MAX_KEY_LENGTH}]"
        )
    ctx = Context(params)
    with _contexts_lock:
        if len(_contexts) < _CONTEXT_CACHE_MAX:
            ctx = _contexts.setdefault(param_set, ctx)
    return ctx


def wire_width(q: int) -> int:
    """Bytes per entry for modulus q: 8 if q = 2^k <= 2^64, else 2·⌈bitlen(q−1)/16⌉."""
    if q & (q - 1) == 0 and 2 <= q <= 1 << 64:
        return 8
    return 2 * max(1, ((q - 1).bit_length() + 15) // 16)


def block_entries(ctx: Context, kind: Kind, shape: Sequence[int]) -> tuple[int, ...]:
    """Logical entry shape of a block: (*shape, N+1) for enc, (*shape, rows, N+1) for enc2."""
    tail = (ctx.n1,) if kind == "enc" else (ctx.params.rows, ctx.n1)
    return (*shape, *tail)


def step_request_bytes(ctx: Context, n_edges: int) -> int:
    """An upper bound of one encoded ``step`` of an agent with ``n_edges`` edges.

    Per edge: z̄ (2 Enc2), z̃̄ (1 Enc2), ē and, where it estimates, ȳ, μ̄, ξ̄̄ (4 Enc at most),
    plus 1 KiB per edge and 1 KiB for field names, headers and labels.

    >>> step_request_bytes(context_for("paper-N120"), 2) // 10**6
    26
    """
    width = ctx.ring.width
    enc2 = math.prod(block_entries(ctx, "enc2", ())) * width
    enc = math.prod(block_entries(ctx, "enc", ())) * width
    return n_edges * (3 * enc2 + 4 * enc + 1024) + 1024


def _custom(kind: str, message: str) -> PydanticCustomError:
    """A validation error whose type the codec maps onto an ErrorCode."""
    return PydanticCustomError(f"heform_{kind}", message)


_ERROR_KIND: Final[dict[ErrorCode, str]] = {
    ErrorCode.WRONG_PARAM_SET: "wrong_param_set",
    ErrorCode.BAD_SHAPE: "bad_shape",
    ErrorCode.OUT_OF_RANGE: "out_of_range",
}


def _as_custom(exc: ProtocolError) -> PydanticCustomError:
    return _custom(_ERROR_KIND.get(exc.code, "malformed"), exc.message.replace("{", "("))


def _all_required(schema: JsonDict) -> None:
    """JSON Schema: every property is required on the wire (nil-able ones travel as nil)."""
    props = schema.get("properties")
    if isinstance(props, dict):
        schema["required"] = list(props)


def _bytes_or_wire_view(value: object, handler: ValidatorFunctionWrapHandler) -> object:
    """bytes as StrictBytes validates them, or a read-only byte view the decoder handed out.

    :func:`protocol.unpack.unpack` returns large bins as views of the received message (no
    copy of a 26 MB step request); they are kept as they are. Anything else, including
    writable views, goes through the strict bytes check (and its errors).
    """
    if (
        type(value) is memoryview
        and value.readonly
        and value.format == "B"
        and value.ndim == 1
        and value.c_contiguous
    ):
        if value.nbytes > MAX_BLOCK_BYTES:
            raise PydanticCustomError(
                "bytes_too_long",
                "Data should have at most {max_length} bytes",
                {"max_length": MAX_BLOCK_BYTES},
            )
        return value
    return handler(value)


#: a ciphertext's entries: ``bytes``, or a read-only view of the received message
BlockData = Annotated[
    StrictBytes,
    Field(max_length=MAX_BLOCK_BYTES, description="entries, row-major (msgpack bin)"),
    WrapValidator(_bytes_or_wire_view),
]


#: field names per model class (pydantic's model_fields is a descriptor: look it up once)
_FIELD_NAMES: dict[type, tuple[str, ...]] = {}


def field_names(cls: type[BaseModel]) -> tuple[str, ...]:
    """A model class's field names in declaration order (the wire's field order)."""
    names = _FIELD_NAMES.get(cls)
    if names is None:
        names = _FIELD_NAMES[cls] = tuple(cls.model_fields)
    return names


class WireModel(BaseModel):
    """Base of every wire model: immutable, no unknown fields, every field present on the wire.

    Python callers may omit fields that have defaults (``v``, ``type``, nil-able fields);
    decoding from the wire (validation context ``{"wire": True}``) requires all of them.
    """

    model_config = ConfigDict(
        frozen=True,
        extra="forbid",
        ser_json_bytes="base64",
        val_json_bytes="base64",
        json_schema_extra=_all_required,
    )

    @_model_validator(mode="before")
    @classmethod
    def _wire_fields(cls, data: object, info: ValidationInfo) -> object:
        """On the wire every field must be present (nil-able ones as nil)."""
        if info.context and info.context.get("wire") and isinstance(data, dict):
            missing = [name for name in field_names(cls) if name not in data]
            if missing:
                raise _custom(
                    "missing_field", f"missing field(s) {', '.join(missing)} in {cls.__name__}"
                )
        return data


class CiphertextBlock(WireModel):
    """One ciphertext on the wire: entries in [0, q), ``width`` bytes each, little-endian.

    ``shape`` is the *message* shape ([] for one integer, [2] for a 2-vector); the entry count
    is prod(shape)·(N+1) for ``enc`` and prod(shape)·l·(N+1)·(N+1) for ``enc2``.
    """

    param_set: Annotated[
        str,
        Field(strict=True, pattern=PARAM_SET_PATTERN, description="canonical parameter-set name"),
    ]
    kind: Annotated[Kind, Field(description="enc: rows [b, A]; enc2: l·(N+1) rows of R order")]
    width: Annotated[
        StrictInt, Field(ge=1, le=64, description="bytes per entry, little-endian unsigned")
    ]
    shape: Annotated[
        tuple[Annotated[StrictInt, Field(ge=1, le=MAX_DIM)], ...],
        Field(max_length=MAX_RANK, description="message shape, e.g. [] or [2]"),
    ]
    data: BlockData

    @_model_validator(mode="after")
    def _consistent(self, info: ValidationInfo) -> CiphertextBlock:
        """Known parameter set, matching width and byte length; entries < q when asked."""
        try:
            ctx = context_for(self.param_set)
        except ProtocolError as exc:
            raise _as_custom(exc) from None
        if self.width != ctx.ring.width:
            raise _custom(
                "bad_shape",
                f"entry width {self.width} for {self.param_set} must be {ctx.ring.width}",
            )
        entries = block_entries(ctx, self.kind, self.shape)
        want = math.prod(entries) * self.width
        if len(self.data) != want:
            raise _custom(
                "bad_shape",
                f"{self.kind} block of shape {list(self.shape)} needs {want} bytes, "
                f"got {len(self.data)}",
            )
        if info.context and info.context.get("check_entries"):
            try:
                ctx.ring.from_bytes(self.data, entries, compact=True)
            except ModulusRangeError as exc:
                raise _custom("out_of_range", str(exc)) from None
        return self


def block_from_ciphertext(ct: Ciphertext | Enc2Ciphertext) -> CiphertextBlock:
    """Encode an Enc or Enc2 ciphertext of a known parameter set as a wire block."""
    name = ct.params.name
    ctx = context_for(name)
    if ct.params is not ctx.params and ct.params != ctx.params:
        raise ProtocolError(
            ErrorCode.WRONG_PARAM_SET,
            f"ciphertext's parameter set differs from the preset named {name!r}",
        )
    kind: Kind = "enc2" if isinstance(ct, Enc2Ciphertext) else "enc"
    ring = ctx.ring
    data = ct.data
    try:
        ring.check(data)
    except ModulusRangeError:
        # Made on another ring for the same q (e.g. prefer_limbs): convert once, exactly.
        other = Context(ct.params, prefer_limbs=True).ring
        data = ring.from_ints(other.to_ints(data))
    logical = ring.shape(data)
    tail = 1 if kind == "enc" else 2
    shape = logical[: len(logical) - tail]
    if logical != block_entries(ctx, kind, shape):
        raise ProtocolError(
            ErrorCode.BAD_SHAPE, f"{kind} ciphertext of {name} has logical shape {logical}"
        )
    # Everything the validator checks holds by construction here (set, width, length from
    # this ring's own array); it stays for blocks that arrive from elsewhere.
    return CiphertextBlock.model_construct(
        param_set=name, kind=kind, width=ring.width, shape=tuple(shape), data=ring.to_bytes(data)
    )


def ciphertext_from_block(
    block: CiphertextBlock,
    expected_param_set: str,
    expected_kind: Kind,
    expected_shape: Sequence[int],
) -> Ciphertext | Enc2Ciphertext:
    """Decode a block, checking it against what its position requires; entries must be < q."""
    if block.param_set != expected_param_set:
        raise ProtocolError(
            ErrorCode.WRONG_PARAM_SET,
            f"block of parameter set {block.param_set!r} where {expected_param_set!r} is expected",
        )
    ctx = context_for(block.param_set)
    if block.kind != expected_kind:
        raise ProtocolError(
            ErrorCode.BAD_SHAPE, f"{block.kind} block where {expected_kind} is expected"
        )
    shape = tuple(block.shape)
    if shape != tuple(expected_shape):
        raise ProtocolError(
            ErrorCode.BAD_SHAPE,
            f"block of message shape {list(shape)} where {list(expected_shape)} is expected",
        )
    if block.width != ctx.ring.width:
        raise ProtocolError(
            ErrorCode.BAD_SHAPE, f"entry width {block.width}, expected {ctx.ring.width}"
        )
    entries = block_entries(ctx, block.kind, shape)
    want = math.prod(entries) * block.width
    if len(block.data) != want:
        raise ProtocolError(ErrorCode.BAD_SHAPE, f"block needs {want} bytes, got {len(block.data)}")
    try:
        # Enc2 matrices stay in their storage form, a validated view of the received bytes.
        data = ctx.ring.from_bytes(block.data, entries, compact=block.kind == "enc2")
    except ModulusRangeError as exc:
        raise ProtocolError(ErrorCode.OUT_OF_RANGE, str(exc)) from None
    if block.kind == "enc2":
        return Enc2Ciphertext(ctx.params, data)
    return Ciphertext(ctx.params, data)

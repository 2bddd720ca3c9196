"""msgpack encoding of the messages: canonical on the way out, strict and bounded on the way in.

Canonical form: every message is a msgpack map whose keys are the model's field names in
*declaration order* (``v``, ``type``, then the fields as listed in :mod:`protocol.messages`),
nested models likewise; every field is written (nil for an absent optional); bytes are
``bin``, text is ``str``, integers use msgpack's shortest encoding, floats are float64. The
golden vectors in tests/golden pin this form byte for byte.

Every failure of :func:`decode` is a :class:`ProtocolError` carrying an :class:`ErrorCode`;
:func:`error_reply` turns one into the :class:`ErrorMessage` the edge sends back.

>>> from protocol.messages import RegisterAck
>>> ack = RegisterAck(agent_id=2, key_set_id="0f" * 32, edge_id="edge-1")
>>> data = encode(ack)
>>> data[:10].hex(" ")
'85 a1 76 01 a4 74 79 70 65 ac'
>>> decode(data, RegisterAck) == ack
True
>>> try:
...     decode(data + b"\\x00")
... except ProtocolError as exc:
...     print(exc.code.value)
MALFORMED
"""

from __future__ import annotations

from enum import Enum
from typing import Final, TypeVar, overload

import msgpack
from pydantic import BaseModel, ValidationError
from pydantic_core import ErrorDetails

from protocol.messages import (
    MAX_AGENT_ID,
    MAX_EDGES,
    MAX_ERROR_TEXT,
    MAX_SEQ,
    MESSAGE_CLASSES,
    ErrorMessage,
    Message,
)
from protocol.unpack import Limits, UnpackError, unpack
from protocol.wire import PROTOCOL_VERSION, ErrorCode, ProtocolError, WireModel, field_names

__all__ = [
    "MAX_ARRAY_LEN",
    "MAX_DEPTH",
    "MAX_MAP_LEN",
    "MAX_MESSAGE_BYTES",
    "MAX_STR_BYTES",
    "SIZE_LIMITS",
    "ErrorCode",
    "ProtocolError",
    "decode",
    "encode",
    "encode_chunks",
    "error_reply",
    "size_limit",
]

_MiB: Final = 1024 * 1024
#: per-type limits on the encoded size. register/step carry Enc2 blocks (l·(N+1)² entries
#: each: 29 KB at the paper's N = 10, 75 MB at N = 1024, which needs a larger max_size);
#: a result carries only Enc blocks (5·(N+1) entries per edge); the rest are small.
SIZE_LIMITS: Final[dict[str, int]] = {
    "register": 64 * _MiB,
    "step": 64 * _MiB,
    "result": 16 * _MiB,
    "register_ack": 1 * _MiB,
    "error": 1 * _MiB,
    "status": 1 * _MiB,
}
MAX_MESSAGE_BYTES: Final = max(SIZE_LIMITS.values())
#: the deepest message (step → edges → edge → estimator → block → shape) nests 6 containers
MAX_DEPTH: Final = 8
#: the longest text is an error message (1024 characters, up to 4 bytes each in UTF-8)
MAX_STR_BYTES: Final = 4 * MAX_ERROR_TEXT
#: the longest array is a list of edges; shapes are shorter
MAX_ARRAY_LEN: Final = MAX_EDGES
#: the widest map is EdgeStatus (10 fields)
MAX_MAP_LEN: Final = 16

_M = TypeVar("_M", bound=WireModel)

_CUSTOM_CODES: Final[dict[str, ErrorCode]] = {
    "heform_missing_field": ErrorCode.MISSING_FIELD,
    "heform_wrong_param_set": ErrorCode.WRONG_PARAM_SET,
    "heform_bad_shape": ErrorCode.BAD_SHAPE,
    "heform_out_of_range": ErrorCode.OUT_OF_RANGE,
    "heform_malformed": ErrorCode.MALFORMED,
}
#: when a message has several faults, report the most specific one first
_PRECEDENCE: Final = (
    ErrorCode.MISSING_FIELD,
    ErrorCode.BAD_TYPE,
    ErrorCode.WRONG_PARAM_SET,
    ErrorCode.BAD_SHAPE,
    ErrorCode.OUT_OF_RANGE,
    ErrorCode.MALFORMED,
)


def size_limit(kind: str | type[WireModel]) -> int:
    """The default encoded-size limit of a message type (by ``type`` tag or class)."""
    if isinstance(kind, str):
        return SIZE_LIMITS[kind]
    return SIZE_LIMITS[_tag_of(kind)]


def _tag_of(cls: type[WireModel]) -> str:
    for tag, c in MESSAGE_CLASSES.items():
        if c is cls:
            return tag
    raise TypeError(f"{cls.__name__} is not a message type")


# -- encoding -------------------------------------------------------------------------------
_PLAIN: Final = frozenset((bool, int, float, str, bytes, type(None)))


def _to_wire(value: object, big: list[int] | None = None) -> object:
    """Plain msgpack-ready values; model fields in declaration order.

    ``big`` collects the lengths of byte strings that :func:`_pack` passes by reference.
    """
    t = type(value)
    if t in _PLAIN:
        if t is bytes and big is not None and len(value) >= _BIN_BY_REFERENCE:  # type: ignore[arg-type]
            big.append(len(value))  # type: ignore[arg-type]
        return value
    if isinstance(value, BaseModel):
        return {name: _to_wire(getattr(value, name), big) for name in field_names(t)}  # type: ignore[arg-type]
    if isinstance(value, Enum):
        return _to_wire(value.value, big)
    if isinstance(value, tuple | list):
        return [_to_wire(v, big) for v in value]
    if type(value) is memoryview and len(value) >= _BIN_BY_REFERENCE:
        if big is not None:
            big.append(len(value))
        return value  # a decoded message's large bin: packed by reference, not copied
    if isinstance(value, bool):
        return bool(value)
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return float(value)
    if isinstance(value, str):
        return str(value)
    if isinstance(value, bytes | bytearray | memoryview):
        return bytes(value)
    raise TypeError(f"cannot encode {type(value).__name__}")


#: byte strings at least this long are not copied into msgpack's growing buffer
_BIN_BY_REFERENCE: Final[int] = 1 << 16
#: messages at least this long are read by the zero-copy reader. Its fixed cost (≈ 0.25 ms
#: of Python per step request) is what msgpack spends copying ≈ 4 MB: below that, copying
#: is cheaper (175 kB paper step: 0.04 ms against 0.29 ms; 1.7 MB: 0.12 against 0.28 ms).
_VIEWS_FROM_SIZE: Final[int] = 4 * _MiB


def _pack(value: object, packer: msgpack.Packer, out: list[bytes | memoryview]) -> None:
    """Append the msgpack encoding of a plain value to ``out`` as chunks.

    The bytes are those of ``msgpack.packb(value, use_bin_type=True, strict_types=True)``; a
    large byte string is appended as itself after its bin header, so the message is copied
    once (by the final join) instead of through a buffer that doubles as it grows — at N = 120
    a step request is 26 MB and packb spent ≈ 18 ms on it.
    """
    if type(value) is dict:
        out.append(packer.pack_map_header(len(value)))
        for k, v in value.items():
            out.append(packer.pack(k))
            _pack(v, packer, out)
    elif type(value) is list:
        out.append(packer.pack_array_header(len(value)))
        for v in value:
            _pack(v, packer, out)
    elif isinstance(value, bytes | memoryview) and len(value) >= _BIN_BY_REFERENCE:
        out.append(b"\xc6" + len(value).to_bytes(4, "big"))  # bin 32: what packb writes here
        out.append(value)
    else:
        out.append(packer.pack(value))


def encode(msg: Message, *, max_size: int | None = None) -> bytes:
    """The canonical msgpack bytes of a message (OVERSIZE if it exceeds its limit)."""
    chunks = encode_chunks(msg, max_size=max_size)
    return chunks[0] if len(chunks) == 1 else b"".join(chunks)  # type: ignore[return-value]


def encode_chunks(msg: Message, *, max_size: int | None = None) -> list[bytes | memoryview]:
    """:func:`encode` as pieces whose concatenation is the message, large bins by reference.

    A sender that writes the pieces where they go (a shared-memory buffer) skips the join: at
    N = 120 that is a fresh 26 MB copy per step.
    """
    if not isinstance(msg, WireModel) or type(msg) not in MESSAGE_CLASSES.values():
        raise TypeError(f"not a protocol message: {type(msg).__name__}")
    big: list[int] = []
    plain = _to_wire(msg, big)
    chunks: list[bytes | memoryview] = []
    if big:
        _pack(plain, msgpack.Packer(use_bin_type=True, strict_types=True), chunks)
    else:
        # No large bin: msgpack's own packer in one C call is ≈ 3× faster than _pack.
        chunks.append(msgpack.packb(plain, use_bin_type=True, strict_types=True))
    size = sum(len(c) for c in chunks)
    limit = max_size if max_size is not None else SIZE_LIMITS[msg.type]
    if size > limit:
        raise ProtocolError(
            ErrorCode.OVERSIZE,
            f"{msg.type} message of {size} bytes exceeds the limit of {limit}",
            seq=getattr(msg, "seq", None),
            agent_id=getattr(msg, "agent_id", None),
        )
    return chunks


# -- decoding -------------------------------------------------------------------------------
def _limits(max_bin_len: int) -> Limits:
    """msgpack.unpackb's bounds below, for the zero-copy reader."""
    return Limits(
        max_bin_len=max_bin_len,
        max_str_len=MAX_STR_BYTES,
        max_array_len=MAX_ARRAY_LEN,
        max_map_len=MAX_MAP_LEN,
        max_depth=MAX_DEPTH,
    )


def _check_structure(obj: object) -> None:
    """Bounded nesting and text-only map keys (iteratively: no recursion on hostile input)."""
    if not isinstance(obj, dict | list | tuple):
        return
    # Only containers go on the stack: a step request has ~4 leaves per container.
    stack: list[tuple[object, int]] = [(obj, 1)]
    while stack:
        node, depth = stack.pop()
        if depth > MAX_DEPTH:
            raise ProtocolError(ErrorCode.MALFORMED, f"nested deeper than {MAX_DEPTH}")
        if isinstance(node, dict):
            for key, value in node.items():
                if not isinstance(key, str):
                    raise ProtocolError(ErrorCode.MALFORMED, "map keys must be text")
                if isinstance(value, dict | list | tuple):
                    stack.append((value, depth + 1))
        else:
            for value in node:  # type: ignore[attr-defined]
                if isinstance(value, dict | list | tuple):
                    stack.append((value, depth + 1))


def _small_int(value: object, top: int) -> int | None:
    """``value`` if it is a plain int in [0, top], else None (for error replies)."""
    return value if type(value) is int and 0 <= value <= top else None


def _describe(exc: ValidationError, code: ErrorCode) -> str:
    """The first error of the reported class, located by its field path (no input values)."""
    errors = exc.errors(include_url=False)
    chosen = next((e for e in errors if _code_of(e) is code), errors[0])
    loc = ".".join(str(p) for p in chosen["loc"]) or "message"
    more = f" (+{len(errors) - 1} more)" if len(errors) > 1 else ""
    return f"{loc}: {chosen['msg']}{more}"[:MAX_ERROR_TEXT]


def _code_of(err: ErrorDetails) -> ErrorCode:
    """Map a pydantic error onto an ErrorCode."""
    err_type = err["type"]
    if err_type in ("literal_error", "enum") and not isinstance(err.get("input"), str):
        # every literal and enum here is text (v is checked before validation)
        return ErrorCode.BAD_TYPE
    if err_type == "missing":
        return ErrorCode.MISSING_FIELD
    if err_type in _CUSTOM_CODES:
        return _CUSTOM_CODES[err_type]
    if err_type.endswith("_type") or err_type == "is_instance_of":
        return ErrorCode.BAD_TYPE
    return ErrorCode.MALFORMED


@overload
def decode(
    data: bytes,
    expected: type[_M],
    *,
    max_size: int | None = None,
    check_entries: bool = True,
) -> _M: ...


@overload
def decode(
    data: bytes,
    expected: None = None,
    *,
    max_size: int | None = None,
    check_entries: bool = True,
) -> Message: ...


def decode(
    data: bytes,
    expected: type[WireModel] | None = None,
    *,
    max_size: int | None = None,
    check_entries: bool = True,
) -> WireModel:
    """Parse and fully validate one message; every failure is a :class:`ProtocolError`.

    ``expected`` (the class a key expression carries) lets the size limit apply before
    parsing; without it the largest limit applies first and the type's own limit after the
    header is read. ``max_size`` overrides the limits. ``check_entries=False`` skips the
    entries-below-q scan (for a receiver that runs :func:`ciphertext_from_block` anyway).
    """
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ProtocolError(ErrorCode.MALFORMED, f"expected bytes, got {type(data).__name__}")
    size = len(data)
    if expected is not None and expected not in MESSAGE_CLASSES.values():
        raise TypeError(f"{expected!r} is not a message type")
    if max_size is not None:
        limit = max_size
    elif expected is not None:
        limit = size_limit(expected)
    else:
        limit = MAX_MESSAGE_BYTES
    if size > limit:
        raise ProtocolError(ErrorCode.OVERSIZE, f"{size} bytes exceed the limit of {limit}")
    try:
        if size >= _VIEWS_FROM_SIZE and type(data) is bytes:
            # Large messages carry large bins: read them as views of ``data`` (immutable), not
            # copies.
            obj = unpack(data, _limits(limit), view_from=_BIN_BY_REFERENCE)
        else:
            obj = msgpack.unpackb(
                data,
                raw=False,
                strict_map_key=True,
                use_list=True,
                max_bin_len=limit,
                max_str_len=MAX_STR_BYTES,
                max_array_len=MAX_ARRAY_LEN,
                max_map_len=MAX_MAP_LEN,
                max_ext_len=0,
            )
    except UnpackError as exc:
        raise ProtocolError(ErrorCode.MALFORMED, f"not a valid msgpack message: {exc}") from None
    except msgpack.ExtraData:
        raise ProtocolError(ErrorCode.MALFORMED, "trailing bytes after the message") from None
    except msgpack.StackError:
        raise ProtocolError(ErrorCode.MALFORMED, "nested too deep") from None
    except Exception as exc:  # every msgpack failure (incl. UnicodeDecodeError) is MALFORMED
        raise ProtocolError(ErrorCode.MALFORMED, f"not a valid msgpack message: {exc}") from None
    _check_structure(obj)
    if not isinstance(obj, dict):
        raise ProtocolError(ErrorCode.MALFORMED, "a message must be a msgpack map")
    seq = _small_int(obj.get("seq"), MAX_SEQ)
    agent_id = _small_int(obj.get("agent_id"), MAX_AGENT_ID)

    def fail(code: ErrorCode, message: str) -> ProtocolError:
        return ProtocolError(code, message, seq=seq, agent_id=agent_id)

    if "v" not in obj:
        raise fail(ErrorCode.MISSING_FIELD, "missing field v")
    version = obj["v"]
    if type(version) is not int:
        raise fail(ErrorCode.BAD_TYPE, "v must be an integer")
    if version != PROTOCOL_VERSION:
        raise fail(
            ErrorCode.UNSUPPORTED_VERSION,
            f"protocol version {version} is not supported (this end speaks {PROTOCOL_VERSION})",
        )
    if "type" not in obj:
        raise fail(ErrorCode.MISSING_FIELD, "missing field type")
    tag = obj["type"]
    if type(tag) is not str:
        raise fail(ErrorCode.BAD_TYPE, "type must be text")
    cls = MESSAGE_CLASSES.get(tag)
    if cls is None:
        raise fail(ErrorCode.BAD_TYPE, f"unknown message type {tag[:32]!r}")
    if expected is not None and cls is not expected:
        raise fail(ErrorCode.BAD_TYPE, f"{tag} message where {_tag_of(expected)} is expected")
    if max_size is None and size > SIZE_LIMITS[tag]:
        raise fail(ErrorCode.OVERSIZE, f"{tag} of {size} bytes exceeds {SIZE_LIMITS[tag]}")
    try:
        return cls.model_validate(obj, context={"wire": True, "check_entries": check_entries})
    except ValidationError as exc:
        codes = {_code_of(e) for e in exc.errors(include_url=False)}
        code = next(c for c in _PRECEDENCE if c in codes)
        raise fail(code, _describe(exc, code)) from None
    except ProtocolError:
        raise
    except Exception as exc:  # a bug in a validator must still surface as a protocol error
        raise fail(ErrorCode.INTERNAL, f"validation failed: {type(exc).__name__}") from None


def error_reply(
    exc: BaseException, seq: int | None = None, agent_id: int | None = None
) -> ErrorMessage:
    """The ErrorMessage answering a failed request; non-protocol failures become INTERNAL.

    ``seq``/``agent_id`` default to what the ProtocolError recovered from the request.
    """
    if isinstance(exc, ProtocolError):
        code, text = exc.code, exc.message
        seq = exc.seq if seq is None else seq
        agent_id = exc.agent_id if agent_id is None else agent_id
    else:
        # Never echo internal exception text: it may quote plaintext-derived state.
        code, text = ErrorCode.INTERNAL, f"internal error ({type(exc).__name__})"
    return ErrorMessage(
        code=code,
        message=text[:MAX_ERROR_TEXT],
        seq=_small_int(seq, MAX_SEQ),
        agent_id=_small_int(agent_id, MAX_AGENT_ID),
    )

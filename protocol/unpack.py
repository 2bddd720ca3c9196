"""A msgpack reader that hands out large ``bin`` values as views of the input, not copies.

A step request at N = 120 on the paper's modulus is 26 MB, almost all of it six Enc2 blocks;
``msgpack.unpackb`` copies every ``bin`` into a new ``bytes`` (≈ 4 ms there), and the edge only
ever reads them. :func:`unpack` returns what ``msgpack.unpackb(data, raw=False,
strict_map_key=True, use_list=True, max_ext_len=0, max_*_len=…)`` returns — same values, same
accepted inputs — except that a ``bin`` of at least ``view_from`` bytes is a read-only
``memoryview`` into ``data``. Any input it refuses raises :class:`UnpackError` (the codec maps it
to MALFORMED, as it maps every msgpack failure); tests/test_unpack.py checks it against
msgpack on generated documents, truncations and byte flips.

>>> doc = b"\\x82\\xa1a\\x01\\xa1b\\xc4\\x03xyz"
>>> unpack(doc, view_from=2)["b"].tobytes()
b'xyz'
>>> unpack(doc)
{'a': 1, 'b': b'xyz'}
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Final

__all__ = ["Limits", "UnpackError", "unpack"]

_U16: Final = struct.Struct(">H")
_U32: Final = struct.Struct(">I")
_U64: Final = struct.Struct(">Q")
_I8: Final = struct.Struct(">b")
_I16: Final = struct.Struct(">h")
_I32: Final = struct.Struct(">i")
_I64: Final = struct.Struct(">q")
_F32: Final = struct.Struct(">f")
_F64: Final = struct.Struct(">d")


class UnpackError(ValueError):
    """The input is not one well-formed msgpack document within the limits."""


@dataclass(frozen=True)
class Limits:
    """Upper bounds on lengths and nesting (msgpack's max_*_len; depth counts containers)."""

    max_bin_len: int = 1 << 31
    max_str_len: int = 1 << 31
    max_array_len: int = 1 << 31
    max_map_len: int = 1 << 31
    max_depth: int = 64


class _Reader:
    __slots__ = ("buf", "limits", "pos", "view_from")

    def __init__(self, buf: memoryview, limits: Limits, view_from: int) -> None:
        self.buf = buf
        self.limits = limits
        self.pos = 0
        self.view_from = view_from

    def take(self, n: int) -> memoryview:
        start = self.pos
        end = start + n
        if end > len(self.buf):
            raise UnpackError("incomplete input")
        self.pos = end
        return self.buf[start:end]

    def byte(self) -> int:
        if self.pos >= len(self.buf):
            raise UnpackError("incomplete input")
        b = self.buf[self.pos]
        self.pos += 1
        return b

    def length(self, size: int) -> int:
        if size == 1:
            return self.byte()
        return (_U16 if size == 2 else _U32).unpack(self.take(size))[0]

    def value(self, depth: int) -> object:
        b = self.byte()
        if b <= 0x7F:
            return b
        if b >= 0xE0:
            return b - 0x100
        if 0xA0 <= b <= 0xBF:
            return self.text(b & 0x1F)
        if 0x90 <= b <= 0x9F:
            return self.array(b & 0x0F, depth)
        if 0x80 <= b <= 0x8F:
            return self.map(b & 0x0F, depth)
        if b == 0xC0:
            return None
        if b == 0xC2:
            return False
        if b == 0xC3:
            return True
        if 0xC4 <= b <= 0xC6:
            return self.binary(self.length(1 << (b - 0xC4)))
        if b == 0xCA:
            return _F32.unpack(self.take(4))[0]
        if b == 0xCB:
            return _F64.unpack(self.take(8))[0]
        if b == 0xCC:
            return self.byte()
        if b == 0xCD:
            return _U16.unpack(self.take(2))[0]
        if b == 0xCE:
            return _U32.unpack(self.take(4))[0]
        if b == 0xCF:
            return _U64.unpack(self.take(8))[0]
        if b == 0xD0:
            return _I8.unpack(self.take(1))[0]
        if b == 0xD1:
            return _I16.unpack(self.take(2))[0]
        if b == 0xD2:
            return _I32.unpack(self.take(4))[0]
        if b == 0xD3:
            return _I64.unpack(self.take(8))[0]
        if 0xD9 <= b <= 0xDB:
            return self.text(self.length(1 << (b - 0xD9)))
        if b in (0xDC, 0xDD):
            return self.array(self.length(2 if b == 0xDC else 4), depth)
        if b in (0xDE, 0xDF):
            return self.map(self.length(2 if b == 0xDE else 4), depth)
        # 0xC1 is never used; 0xC7–0xC9 and 0xD4–0xD8 are ext types (max_ext_len = 0)
        raise UnpackError(f"unsupported msgpack type 0x{b:02x}")

    def text(self, n: int) -> str:
        if n > self.limits.max_str_len:
            raise UnpackError(f"{n} exceeds max_str_len({self.limits.max_str_len})")
        try:
            return str(self.take(n), "utf-8")
        except UnicodeDecodeError as exc:
            raise UnpackError(f"invalid UTF-8 text: {exc.reason}") from None

    def binary(self, n: int) -> bytes | memoryview:
        if n > self.limits.max_bin_len:
            raise UnpackError(f"{n} exceeds max_bin_len({self.limits.max_bin_len})")
        view = self.take(n)
        return view if n >= self.view_from else view.tobytes()

    def array(self, n: int, depth: int) -> list[object]:
        if n > self.limits.max_array_len:
            raise UnpackError(f"{n} exceeds max_array_len({self.limits.max_array_len})")
        self.nest(depth)
        return [self.value(depth + 1) for _ in range(n)]

    def map(self, n: int, depth: int) -> dict[str, object]:
        if n > self.limits.max_map_len:
            raise UnpackError(f"{n} exceeds max_map_len({self.limits.max_map_len})")
        self.nest(depth)
        out: dict[str, object] = {}
        for _ in range(n):
            key = self.value(depth + 1)
            if type(key) is not str:  # strict_map_key admits bytes too; messages never do
                raise UnpackError("map keys must be text")
            out[key] = self.value(depth + 1)
        return out

    def nest(self, depth: int) -> None:
        if depth >= self.limits.max_depth:
            raise UnpackError(f"nested deeper than {self.limits.max_depth}")


def unpack(
    data: bytes | bytearray | memoryview,
    limits: Limits = Limits(),
    *,
    view_from: int | None = None,
) -> object:
    """One msgpack document; bins of ``view_from`` bytes or more are views into ``data``.

    ``view_from=None`` copies every bin (exactly ``msgpack.unpackb``'s values).
    """
    view = memoryview(data).cast("B") if not isinstance(data, bytes) else memoryview(data)
    if view.readonly is False:
        view = view.toreadonly()
    reader = _Reader(view, limits, (1 << 62) if view_from is None else max(0, view_from))
    value = reader.value(0)
    if reader.pos != len(view):
        raise UnpackError("trailing bytes after the message")
    return value

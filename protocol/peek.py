"""One top-level field of an encoded message, read without decoding its ciphertexts.

The edge needs a request's ``seq`` at intake (before queuing it) and its ``key_set_id`` to
sign an error about it, for requests it may never decode. Canonical messages put both within
their first fields, before any block, so the first bytes are read first; a non-canonical
field order falls back to reading the whole message. Hostile bytes give None, never raise.

>>> peek(b"\\x83\\xa1v\\x01\\xa4type\\xa4step\\xa3seq\\x2a", "seq")
42
>>> peek(b"\\xc1", "seq") is None
True
"""

from __future__ import annotations

from typing import Final

import msgpack

#: canonical messages put their header fields within the first few hundred bytes
PEEK_PREFIX: Final[int] = 1024


class _Missing:
    """No such field (distinct from a field holding nil)."""


MISSING: Final = _Missing()


def _scan(data: bytes | memoryview, size: int, name: str) -> object:
    unpacker = msgpack.Unpacker(
        raw=False,
        max_buffer_size=max(size, 1),
        max_str_len=4096,
        max_bin_len=size,
        max_array_len=64,
        max_map_len=16,
        max_ext_len=0,
    )
    unpacker.feed(data)
    for _ in range(unpacker.read_map_header()):
        if unpacker.unpack() == name:
            return unpacker.unpack()
        unpacker.skip()
    return MISSING


def peek(payload: bytes | memoryview, name: str) -> object:
    """The value of top-level field ``name`` of an encoded map; None if absent or unreadable."""
    try:
        value = _scan(memoryview(payload)[:PEEK_PREFIX], len(payload), name)
    except msgpack.OutOfData:  # not in the prefix (a non-canonical order): read it all
        try:
            value = _scan(payload, len(payload), name)
        except Exception:
            return None
    except Exception:  # hostile bytes: nothing read
        return None
    return None if value is MISSING else value

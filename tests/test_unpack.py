"""protocol/unpack.py: msgpack.unpackb's values and refusals, with large bins as views."""

from __future__ import annotations

from typing import Final

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol.unpack import Limits, UnpackError, unpack

PROPERTY: Final = settings(
    max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
LIMITS: Final = Limits(max_bin_len=1 << 20, max_str_len=64, max_array_len=8, max_map_len=6)

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**64 - 1),
    st.floats(allow_nan=False),
    st.text(max_size=80),
    st.binary(max_size=300),
)
documents = st.recursive(
    scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=10), st.dictionaries(st.text(max_size=8), inner, max_size=7)
    ),
    max_leaves=30,
)


def reference(data: bytes, limits: Limits = LIMITS) -> object:
    """What msgpack.unpackb returns under the codec's options (or the exception it raises)."""
    return msgpack.unpackb(
        data,
        raw=False,
        strict_map_key=True,
        use_list=True,
        max_bin_len=limits.max_bin_len,
        max_str_len=limits.max_str_len,
        max_array_len=limits.max_array_len,
        max_map_len=limits.max_map_len,
        max_ext_len=0,
    )


def depth_of(obj: object) -> int:
    """Container nesting (a scalar is 0, [] is 1)."""
    if isinstance(obj, dict):
        return 1 + max((depth_of(v) for v in obj.values()), default=0)
    if isinstance(obj, list):
        return 1 + max((depth_of(v) for v in obj), default=0)
    return 0


def agree(data: bytes) -> None:
    """unpack accepts exactly what msgpack accepts (text keys, bounded depth) and equals it."""
    try:
        want = reference(data)
    except Exception:
        with pytest.raises(UnpackError):
            unpack(data, LIMITS)
        return
    if depth_of(want) > LIMITS.max_depth or _has_non_text_key(want):
        with pytest.raises(UnpackError):
            unpack(data, LIMITS)
        return
    assert _same(unpack(data, LIMITS), want)


def _same(a: object, b: object) -> bool:
    """Equal values, NaN equal to NaN (a flipped float64 byte can make one: msgpack keeps it)."""
    if isinstance(a, float) and isinstance(b, float) and a != a and b != b:
        return True
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def test_nan_from_a_flipped_byte_is_kept() -> None:
    agree(b"\xcb\x7f\xf0\x01\x00\x00\x00\x00\x00")  # the draw that found it: inf -> NaN


def _has_non_text_key(obj: object) -> bool:
    if isinstance(obj, dict):
        return any(type(k) is not str or _has_non_text_key(v) for k, v in obj.items())
    if isinstance(obj, list):
        return any(_has_non_text_key(v) for v in obj)
    return False


@PROPERTY
@given(documents)
def test_documents_read_back_as_msgpack_reads_them(doc: object) -> None:
    agree(msgpack.packb(doc, use_bin_type=True))


@PROPERTY
@given(documents, st.data())
def test_truncations_and_byte_flips_are_refused_alike(doc: object, data: st.DataObject) -> None:
    raw = bytearray(msgpack.packb(doc, use_bin_type=True))
    cut = data.draw(st.integers(0, len(raw)))
    agree(bytes(raw[:cut]))
    if raw:
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] = data.draw(st.integers(0, 255))
        agree(bytes(raw))
    agree(bytes(raw) + data.draw(st.binary(min_size=1, max_size=3)))


@PROPERTY
@given(st.binary(max_size=40))
def test_arbitrary_bytes_are_refused_or_read_alike(raw: bytes) -> None:
    agree(raw)


@pytest.mark.parametrize(
    ("raw", "why"),
    [
        (b"\xc1", "unsupported"),  # never used
        (b"\xd4\x01\x00", "unsupported"),  # fixext 1: no ext types on the wire
        (b"\xc7\x00\x05", "unsupported"),  # ext 8, even empty
        (b"\x81\x01\x02", "text"),  # integer key
        (b"\x81\xc4\x01k\x02", "text"),  # bytes key (msgpack admits it, messages do not)
        (b"\xa2\xff\xfe", "UTF-8"),
        (b"\x92\x01", "incomplete"),
        (b"\x01\x02", "trailing"),
        (b"\xc6\x00\x00\x00\x05abc", "incomplete"),  # bin 32 longer than the input
    ],
)
def test_refusals_say_why(raw: bytes, why: str) -> None:
    with pytest.raises(UnpackError, match=why):
        unpack(raw, LIMITS)


def test_limits_apply_to_every_length() -> None:
    small = Limits(max_bin_len=3, max_str_len=3, max_array_len=2, max_map_len=1, max_depth=2)
    for doc, what in [
        (b"abcd", "max_bin_len"),
        ("abcd", "max_str_len"),
        ([1, 2, 3], "max_array_len"),
        ({"a": 1, "b": 2}, "max_map_len"),
        ([[[1]]], "nested deeper than 2"),
    ]:
        with pytest.raises(UnpackError, match=what):
            unpack(msgpack.packb(doc, use_bin_type=True), small)
    assert unpack(msgpack.packb([[1]], use_bin_type=True), small) == [[1]]


def test_large_bins_are_read_only_views_of_the_input() -> None:
    blob = bytes(range(256)) * 400
    data = msgpack.packb({"a": blob, "b": b"xy"}, use_bin_type=True)
    out = unpack(data, view_from=1000)
    assert isinstance(out, dict)
    view, small = out["a"], out["b"]
    assert isinstance(view, memoryview) and view.readonly and view.obj is data
    assert view == blob and type(small) is bytes and small == b"xy"
    # without view_from every bin is a copy, as msgpack gives
    assert type(unpack(data)["a"]) is bytes  # type: ignore[index]


def test_writable_input_still_gives_read_only_views() -> None:
    data = bytearray(msgpack.packb([b"z" * 100], use_bin_type=True))
    out = unpack(data, view_from=10)
    assert isinstance(out, list) and out[0].readonly and out[0] == b"z" * 100

"""protocol/auth.py: the reply statement, signatures, trust lists and the key-set peek."""

from __future__ import annotations

import hashlib
import struct

import pytest

from protocol.auth import (
    ATTACHMENT_BYTES,
    NO_SEQ,
    REPLY_DOMAIN,
    AuthError,
    EdgeSigner,
    TrustedEdges,
    format_public_key,
    parse_public_key,
    parse_trust_text,
    peek_key_set_id,
    reply_statement,
)
from protocol.codec import encode
from protocol.messages import ErrorMessage, RegisterAck
from protocol.wire import ErrorCode

KSID = "ab" * 32


def test_statement_layout_is_the_documented_one() -> None:
    st = reply_statement("default", "result", 7, KSID, 42, b"payload")
    expected = (
        REPLY_DOMAIN + b"\x07default" + b"\x06result" + struct.pack("<I", 7)
        + bytes.fromhex(KSID) + struct.pack("<Q", 42) + hashlib.sha256(b"payload").digest()
    )  # fmt: skip
    assert st == expected
    assert len(REPLY_DOMAIN) == 21
    none = reply_statement("default", "register_ack", 7, None, None, b"")
    assert none[-72:-40] == bytes(32) and none[-40:-32] == struct.pack("<Q", NO_SEQ)


@pytest.mark.parametrize(
    ("field", "value"),
    [("fleet", "other"), ("type", "error"), ("agent", 8), ("ksid", "cd" * 32), ("seq", 43),
     ("payload", b"payloaD")],
)  # fmt: skip
def test_a_signature_verifies_for_its_own_reply_only(field: str, value: object) -> None:
    signer = EdgeSigner.generate()
    trust = TrustedEdges.of([signer.public_key])
    base = {"fleet": "default", "type": "result", "agent": 7, "ksid": KSID, "seq": 42,
            "payload": b"payload"}  # fmt: skip
    att = signer.attachment(*base.values())  # type: ignore[arg-type]
    assert len(att) == ATTACHMENT_BYTES
    assert trust.verify(att, *base.values())  # type: ignore[arg-type]
    moved = {**base, field: value}
    assert not trust.verify(att, *moved.values())  # type: ignore[arg-type]


def test_unsigned_truncated_and_untrusted_attachments_fail() -> None:
    signer, other = EdgeSigner.generate(), EdgeSigner.generate()
    trust = TrustedEdges.of([signer.public_key])
    args = ("f", "error", 0, None, None, b"x")
    att = signer.attachment(*args)
    assert trust.verify(att, *args)
    assert not trust.verify(None, *args)
    assert not trust.verify(att[:-1], *args)
    assert not trust.verify(other.attachment(*args), *args)
    # the pinned key with a flipped signature bit
    assert not trust.verify(att[:40] + bytes([att[40] ^ 1]) + att[41:], *args)


def test_replicas_pin_several_keys() -> None:
    a, b = EdgeSigner.generate(), EdgeSigner.generate()
    ka, kb = format_public_key(a.public_key), format_public_key(b.public_key)
    text = f"# fleet edges\n{ka}\n\n  {kb}  # edge-2\n"
    trust = parse_trust_text(text)
    assert len(trust) == 2
    for s in (a, b):
        assert trust.verify(
            s.attachment("f", "result", 1, KSID, 3, b""), "f", "result", 1, KSID, 3, b""
        )


@pytest.mark.parametrize(
    "text", ["", "# only a comment\n", "ed25519:abcd\n", "rsa:" + "00" * 32, "ed25519:" + "zz" * 32]
)
def test_bad_trust_lists_are_refused(text: str) -> None:
    with pytest.raises(AuthError):
        parse_trust_text(text)


def test_keys_round_trip_through_pem_and_text() -> None:
    s = EdgeSigner.generate()
    again = EdgeSigner.from_pem(s.to_pem())
    assert again.public_key == s.public_key
    assert parse_public_key(format_public_key(s.public_key)) == s.public_key
    assert "PRIVATE" not in repr(s) and format_public_key(s.public_key) in repr(s)
    with pytest.raises(AuthError):
        EdgeSigner.from_pem(b"-----BEGIN PRIVATE KEY-----\nnope\n-----END PRIVATE KEY-----\n")


@pytest.mark.parametrize(
    ("field", "value"), [("fleet", ""), ("type", "status"), ("agent", -1), ("ksid", "AB" * 32),
                         ("seq", -1)]
)  # fmt: skip
def test_bad_statement_fields_are_typed_errors(field: str, value: object) -> None:
    base: dict[str, object] = {"fleet": "f", "type": "result", "agent": 0, "ksid": KSID, "seq": 0}
    base[field] = value
    with pytest.raises(AuthError):
        reply_statement(*base.values(), b"")  # type: ignore[arg-type]


def test_peek_finds_the_key_set_and_survives_garbage() -> None:
    ack = encode(RegisterAck(agent_id=0, key_set_id=KSID, edge_id="e"))
    assert peek_key_set_id(ack) == KSID
    err = encode(ErrorMessage(code=ErrorCode.MALFORMED, message="x"))
    assert peek_key_set_id(err) is None
    for junk in (b"", b"\xc1", b"\x81\xaakey_set_id\x05", ack[:20], b"\xdf\xff\xff\xff\xff"):
        assert peek_key_set_id(junk) is None

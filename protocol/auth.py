"""Signed edge replies: an agent acts only on what an edge it trusts said about its own request.

Every edge → agent message (``register_ack``, ``result``, ``error``) travels with a Zenoh
attachment of :data:`ATTACHMENT_BYTES` bytes: the signer's Ed25519 public key (32) followed by
an Ed25519 signature (64) over the *reply statement*::

    b"heform/edge-reply/v1\\x00"
    ‖ u8(len(fleet)) ‖ fleet (UTF-8)      the fleet the reply was published in
    ‖ u8(len(type))  ‖ type (UTF-8)       "register_ack", "result" or "error"
    ‖ u32le(agent_id)                     the agent the reply is for (0-based)
    ‖ key_set_id (32 raw bytes)           the request's key set; 32 zero bytes if unknown
    ‖ u64le(seq)                          the request's seq; 2^64 − 1 if none (register, …)
    ‖ SHA-256(payload)                    the exact payload bytes

The agent rebuilds the statement from its own fleet, id, key set and the seq it is waiting for,
so a valid signature says: *a trusted edge answered this request of this agent with exactly
these bytes*. It cannot be moved to another agent, key set, seq or fleet.

>>> signer = EdgeSigner.generate()
>>> trust = TrustedEdges.of([signer.public_key])
>>> att = signer.attachment("default", "result", 0, "ab" * 32, 7, b"payload")
>>> len(att), trust.verify(att, "default", "result", 0, "ab" * 32, 7, b"payload")
(96, True)
>>> trust.verify(att, "default", "result", 0, "ab" * 32, 8, b"payload")
False
"""

from __future__ import annotations

import hashlib
import re
import struct
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Final, Literal

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from protocol.peek import peek

__all__ = [
    "ATTACHMENT_BYTES",
    "NO_SEQ",
    "REPLY_DOMAIN",
    "AuthError",
    "EdgeSigner",
    "ReplyType",
    "TrustedEdges",
    "format_public_key",
    "parse_public_key",
    "parse_trust_text",
    "peek_key_set_id",
    "reply_statement",
]

REPLY_DOMAIN: Final = b"heform/edge-reply/v1\x00"
#: seq of a reply that answers no step (a register_ack, an error about a register)
NO_SEQ: Final = (1 << 64) - 1
PUBLIC_KEY_BYTES: Final = 32
SIGNATURE_BYTES: Final = 64
ATTACHMENT_BYTES: Final = PUBLIC_KEY_BYTES + SIGNATURE_BYTES
#: how a public key is written in trust files and logs
PUBLIC_KEY_PREFIX: Final = "ed25519:"
_KEY_RE: Final = re.compile(r"^ed25519:([0-9a-f]{64})$")
_KSID_RE: Final = re.compile(r"^[0-9a-f]{64}$")
_NO_KEY_SET: Final = bytes(32)

ReplyType = Literal["register_ack", "result", "error"]
REPLY_TYPES: Final[frozenset[str]] = frozenset({"register_ack", "result", "error"})


class AuthError(ValueError):
    """A key, trust list or statement field that cannot be used (the message says why)."""


def reply_statement(
    fleet: str,
    msg_type: str,
    agent_id: int,
    key_set_id: str | None,
    seq: int | None,
    payload: bytes | memoryview,
) -> bytes:
    """The bytes an edge signs for one reply (layout in the module docstring)."""
    if msg_type not in REPLY_TYPES:
        raise AuthError(f"{msg_type!r} is not an edge reply type")
    f, t = fleet.encode(), msg_type.encode()
    if not 1 <= len(f) <= 255:
        raise AuthError("fleet must be 1..255 bytes")
    if not 0 <= agent_id < 1 << 32:
        raise AuthError(f"agent id {agent_id} outside u32")
    if key_set_id is None:
        ksid = _NO_KEY_SET
    elif _KSID_RE.match(key_set_id):
        ksid = bytes.fromhex(key_set_id)
    else:
        raise AuthError("key_set_id must be 64 lowercase hex digits")
    s = NO_SEQ if seq is None else seq
    if not 0 <= s <= NO_SEQ:
        raise AuthError(f"seq {seq} outside u64")
    return b"".join(
        (
            REPLY_DOMAIN,
            bytes((len(f),)),
            f,
            bytes((len(t),)),
            t,
            struct.pack("<I", agent_id),
            ksid,
            struct.pack("<Q", s),
            hashlib.sha256(payload).digest(),
        )
    )


def format_public_key(raw: bytes) -> str:
    """``ed25519:<64 hex digits>``, as trust files and logs write an edge's key."""
    if len(raw) != PUBLIC_KEY_BYTES:
        raise AuthError(f"an Ed25519 public key is {PUBLIC_KEY_BYTES} bytes, got {len(raw)}")
    return PUBLIC_KEY_PREFIX + raw.hex()


def parse_public_key(text: str) -> bytes:
    """The raw 32 bytes of ``ed25519:<hex>`` (AuthError otherwise)."""
    m = _KEY_RE.match(text.strip().lower())
    if m is None:
        raise AuthError(f"not an edge public key (want ed25519:<64 hex digits>): {text[:80]!r}")
    return bytes.fromhex(m.group(1))


def parse_trust_text(text: str) -> TrustedEdges:
    """A trust file's keys: one ``ed25519:<hex>`` per line; ``#`` comments and blanks skipped."""
    keys = []
    for n, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        try:
            keys.append(parse_public_key(line))
        except AuthError as exc:
            raise AuthError(f"line {n}: {exc}") from None
    if not keys:
        raise AuthError("the trust list names no edge key")
    return TrustedEdges.of(keys)


@dataclass(frozen=True)
class EdgeSigner:
    """An edge's signing key (secret: it stays on the edge) and the attachments it makes."""

    _key: Ed25519PrivateKey

    @classmethod
    def generate(cls) -> EdgeSigner:
        """A fresh key from the OS CSPRNG."""
        return cls(Ed25519PrivateKey.generate())

    @classmethod
    def from_pem(cls, data: bytes) -> EdgeSigner:
        """A PKCS#8 PEM Ed25519 private key (as ``openssl genpkey -algorithm ed25519`` writes)."""
        try:
            key = serialization.load_pem_private_key(data, password=None)
        except (ValueError, TypeError) as exc:
            raise AuthError(f"not an unencrypted PEM private key: {exc}") from None
        if not isinstance(key, Ed25519PrivateKey):
            raise AuthError("the signing key is not an Ed25519 key")
        return cls(key)

    def to_pem(self) -> bytes:
        """PKCS#8 PEM, unencrypted (the file is the secret: keep it 0600)."""
        return self._key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )

    @property
    def public_key(self) -> bytes:
        """The raw 32-byte public key agents pin."""
        return self._key.public_key().public_bytes(
            serialization.Encoding.Raw, serialization.PublicFormat.Raw
        )

    def __repr__(self) -> str:
        return f"EdgeSigner({format_public_key(self.public_key)})"

    def attachment(
        self,
        fleet: str,
        msg_type: str,
        agent_id: int,
        key_set_id: str | None,
        seq: int | None,
        payload: bytes | memoryview,
    ) -> bytes:
        """Public key ‖ signature of :func:`reply_statement` (96 bytes)."""
        statement = reply_statement(fleet, msg_type, agent_id, key_set_id, seq, payload)
        return self.public_key + self._key.sign(statement)


@dataclass(frozen=True)
class TrustedEdges:
    """The edge public keys an agent pins (one per replica, or one shared by all)."""

    keys: dict[bytes, Ed25519PublicKey]

    @classmethod
    def of(cls, raw_keys: Iterable[bytes]) -> TrustedEdges:
        """From raw 32-byte keys (AuthError on a bad one or an empty list)."""
        keys: dict[bytes, Ed25519PublicKey] = {}
        for raw in raw_keys:
            if len(raw) != PUBLIC_KEY_BYTES:
                raise AuthError(f"an Ed25519 public key is {PUBLIC_KEY_BYTES} bytes")
            keys[bytes(raw)] = Ed25519PublicKey.from_public_bytes(bytes(raw))
        if not keys:
            raise AuthError("no trusted edge key")
        return cls(keys)

    def __len__(self) -> int:
        return len(self.keys)

    def fingerprints(self) -> list[str]:
        """The pinned keys as ``ed25519:<hex>``."""
        return [format_public_key(k) for k in self.keys]

    def verify(
        self,
        attachment: bytes | None,
        fleet: str,
        msg_type: str,
        agent_id: int,
        key_set_id: str | None,
        seq: int | None,
        payload: bytes | memoryview,
    ) -> bool:
        """True iff ``attachment`` is a pinned key's valid signature of this reply."""
        if attachment is None or len(attachment) != ATTACHMENT_BYTES:
            return False
        key = self.keys.get(bytes(attachment[:PUBLIC_KEY_BYTES]))
        if key is None:
            return False
        try:
            statement = reply_statement(fleet, msg_type, agent_id, key_set_id, seq, payload)
            key.verify(bytes(attachment[PUBLIC_KEY_BYTES:]), statement)
        except (InvalidSignature, AuthError):
            return False
        return True


def peek_key_set_id(payload: bytes | memoryview) -> str | None:
    """The ``key_set_id`` of an encoded register or step, without decoding it; None if unread.

    An error reply names the request's key set in its signature, so the agent can tell it
    answers its own request; a request too broken to name one gets the zero key set.
    """
    value = peek(payload, "key_set_id")
    return value if isinstance(value, str) and _KSID_RE.match(value) else None

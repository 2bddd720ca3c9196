"""Golden vectors: one real message of every type, made with a published test key.

The key is *public* (test vectors only): ``CryptoRng.from_seed(GOLDEN_SEED)`` → ``keygen`` of
the parameter set as the stream's first draw; the same stream then makes every ciphertext in
a fixed order, so :func:`golden_files` is deterministic. ``golden.json`` records each file's
decoded fields (ciphertext blocks by kind, shape, size and SHA-256), the plaintexts its blocks
carry under the test key and the key itself, so another implementation can check its decoder
and its decryption against them.

>>> files = golden_files()
>>> sorted(files)[:4]
['doc_example.msgpack', 'doc_register.msgpack', 'doc_step.msgpack', 'error.msgpack']
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Final

import numpy as np
from pydantic import BaseModel

from protocol.codec import decode, encode
from protocol.crypto.lwe import Ciphertext, Enc2Ciphertext
from protocol.crypto.rng import CryptoRng
from protocol.crypto.secret import SecretContext, SecretKey, secret_context_for
from protocol.messages import (
    EdgeInput,
    EdgeOutput,
    EdgeSpec,
    EdgeStatus,
    ErrorCode,
    ErrorMessage,
    EstimatorInput,
    EvalKeys,
    Message,
    Register,
    RegisterAck,
    StepRequest,
    StepResult,
    key_set_id,
)
from protocol.wire import CiphertextBlock, block_from_ciphertext, ciphertext_from_block, context_for

__all__ = [
    "DOC_PARAM_SET",
    "GOLDEN_PARAM_SET",
    "GOLDEN_SEED",
    "blocks_of",
    "describe",
    "golden_files",
    "golden_key",
    "plaintext_of",
    "secret_key_from_ints",
    "write_golden",
]

GOLDEN_SEED: Final = 20261214
#: small enough for checked-in files (an Enc2 scalar is 6000 bytes), big enough to show rows
GOLDEN_PARAM_SET: Final = "paper@N4"
#: the hex dump in docs/protocol.md: N = 1 keeps one result message under 200 bytes
DOC_PARAM_SET: Final = "paper@N1"
_FORMAT: Final = "heform golden vectors v1"


def golden_key(param_set: str) -> tuple[SecretContext, SecretKey, CryptoRng]:
    """The published test key of a parameter set and the stream that continues after it."""
    ctx = secret_context_for(param_set)
    rng = CryptoRng.from_seed(GOLDEN_SEED)
    return ctx, ctx.keygen(rng), rng


def secret_key_from_ints(param_set: str, values: list[int]) -> SecretKey:
    """A (uniform-secret) SecretKey from its entries in [0, q), as recorded in golden.json."""
    ctx = context_for(param_set)
    return SecretKey(ctx.params, ctx.ring.from_ints(values), small=False)


class _Maker:
    """Encrypts under the test key in call order, remembering each block's plaintext."""

    def __init__(self, param_set: str) -> None:
        self.ctx, self.sk, self.rng = golden_key(param_set)
        self.plain: dict[str, int | list[int]] = {}

    def enc(self, path: str, m: int | list[int]) -> CiphertextBlock:
        self.plain[path] = m
        return block_from_ciphertext(self.ctx.enc(self.sk, m, self.rng))

    def enc2(self, path: str, m: int | list[int]) -> CiphertextBlock:
        self.plain[path] = m
        return block_from_ciphertext(self.ctx.enc2(self.sk, m, self.rng))


def _messages() -> tuple[dict[str, tuple[Message, dict[str, int | list[int]]]], _Maker, _Maker]:
    """The golden messages (agent 1 of the paper's triangle: edges 1-2 as tail, 3-1 as head)."""
    mk = _Maker(GOLDEN_PARAM_SET)
    out: dict[str, tuple[Message, dict[str, int | list[int]]]] = {}

    # Illustrative quantised gains: c1 = c2 = 100, Enc2(1), ⌈Ts·κ/s1⌋ = 100.
    keys = EvalKeys(
        c1=mk.enc2("eval_keys.c1", 100),
        c2=mk.enc2("eval_keys.c2", 100),
        one=mk.enc2("eval_keys.one", 1),
        gain=mk.enc2("eval_keys.gain", 100),
    )
    ksid = key_set_id(keys)
    register = Register(
        agent_id=0,
        param_set=GOLDEN_PARAM_SET,
        key_set_id=ksid,
        eval_keys=keys,
        edges=(EdgeSpec(edge="1-2", estimating=True), EdgeSpec(edge="3-1", estimating=False)),
    )
    out["register"] = (register, dict(mk.plain))
    mk.plain.clear()

    out["register_ack"] = (RegisterAck(agent_id=0, key_set_id=ksid, edge_id="edge-1"), {})

    step = StepRequest(
        agent_id=0,
        key_set_id=ksid,
        seq=7,
        mode="evolve",
        edges=(
            EdgeInput(
                edge="1-2",
                z=mk.enc2("edges.0.z", [900, -150]),
                z_inv=mk.enc2("edges.0.z_inv", 1096),
                e=mk.enc("edges.0.e", 112),
                estimator=EstimatorInput(
                    y=mk.enc("edges.0.estimator.y", 37),
                    mu=mk.enc("edges.0.estimator.mu", 75),
                    xi=mk.enc("edges.0.estimator.xi", 75),
                ),
            ),
            EdgeInput(
                edge="3-1",
                z=mk.enc2("edges.1.z", [-450, 780]),
                z_inv=mk.enc2("edges.1.z_inv", 1110),
                e=mk.enc("edges.1.e", -99),
                estimator=None,
            ),
        ),
    )
    out["step"] = (step, dict(mk.plain))
    mk.plain.clear()

    result = StepResult(
        agent_id=0,
        seq=7,
        edge_id="edge-1",
        eval_ms=12.5,
        edges=(
            EdgeOutput(
                edge="1-2",
                gradient=mk.enc("edges.0.gradient", [-1008000, 168000]),
                compensation=mk.enc("edges.0.compensation", [675000, -112500]),
                xi_next=mk.enc("edges.0.xi_next", 112),
            ),
            EdgeOutput(
                edge="3-1", gradient=mk.enc("edges.1.gradient", [44550, -77220]), xi_next=None
            ),
        ),
    )
    out["result"] = (result, dict(mk.plain))
    mk.plain.clear()

    out["error"] = (
        ErrorMessage(
            code=ErrorCode.UNKNOWN_KEY_SET,
            message=f"key set {ksid[:12]} is not cached by edge edge-1: register again",
            seq=8,
            agent_id=0,
        ),
        {},
    )
    out["status"] = (
        EdgeStatus(
            edge_id="edge-1",
            uptime_s=12.5,
            agents_cached=3,
            cache_capacity=64,
            queue_depth=0,
            served=300,
            errors=1,
            workers=4,
        ),
        {},
    )

    doc = _Maker(DOC_PARAM_SET)
    example = StepResult(
        agent_id=0,
        seq=7,
        edge_id="edge-1",
        eval_ms=1.5,
        edges=(EdgeOutput(edge="3-1", gradient=doc.enc("edges.0.gradient", [-3, 5])),),
    )
    out["doc_example"] = (example, dict(doc.plain))
    doc.plain.clear()

    # docs/protocol.md §6.1: the Register and the Step that doc_example answers, at N = 1 (the
    # doc stream continues after doc_example, so adding these left its bytes unchanged).
    doc_keys = EvalKeys(
        c1=doc.enc2("eval_keys.c1", 100),
        c2=doc.enc2("eval_keys.c2", 100),
        one=doc.enc2("eval_keys.one", 1),
        gain=doc.enc2("eval_keys.gain", 100),
    )
    doc_ksid = key_set_id(doc_keys)
    doc_register = Register(
        agent_id=0,
        param_set=DOC_PARAM_SET,
        key_set_id=doc_ksid,
        eval_keys=doc_keys,
        edges=(EdgeSpec(edge="3-1", estimating=False),),
    )
    out["doc_register"] = (doc_register, dict(doc.plain))
    doc.plain.clear()
    doc_step = StepRequest(
        agent_id=0,
        key_set_id=doc_ksid,
        seq=7,
        mode="evolve",
        edges=(
            EdgeInput(
                edge="3-1",
                z=doc.enc2("edges.0.z", [-450, 780]),
                z_inv=doc.enc2("edges.0.z_inv", 1110),
                e=doc.enc("edges.0.e", -99),
                estimator=None,
            ),
        ),
    )
    out["doc_step"] = (doc_step, dict(doc.plain))
    return out, mk, doc


def blocks_of(msg: Message) -> Iterator[tuple[str, CiphertextBlock]]:
    """Every ciphertext block of a message with its dotted path (``edges.0.z``)."""

    def walk(node: object, path: str) -> Iterator[tuple[str, CiphertextBlock]]:
        if isinstance(node, CiphertextBlock):
            yield path, node
        elif isinstance(node, tuple):
            for i, item in enumerate(node):
                yield from walk(item, f"{path}.{i}" if path else str(i))
        elif isinstance(node, BaseModel):
            for name in type(node).model_fields:
                yield from walk(getattr(node, name), f"{path}.{name}" if path else name)

    yield from walk(msg, "")


def describe(node: object) -> object:
    """JSON-ready meaning of a decoded message: blocks by metadata and SHA-256 of their data."""
    if isinstance(node, CiphertextBlock):
        return {
            "param_set": node.param_set,
            "kind": node.kind,
            "width": node.width,
            "shape": list(node.shape),
            "data_bytes": len(node.data),
            "data_sha256": hashlib.sha256(node.data).hexdigest(),
        }
    if isinstance(node, tuple):
        return [describe(v) for v in node]
    if isinstance(node, BaseModel):
        return {name: describe(getattr(node, name)) for name in type(node).model_fields}
    if isinstance(node, ErrorCode):
        return node.value
    return node


def plaintext_of(block: CiphertextBlock, sk: SecretKey) -> int | list[int]:
    """Decrypt a block under ``sk``: Dec for enc; Dec(Enc2(m) ×_C Enc(1)) for enc2."""
    ctx = secret_context_for(block.param_set)
    ct = ciphertext_from_block(block, block.param_set, block.kind, block.shape)
    if isinstance(ct, Enc2Ciphertext):
        one = ctx.enc(sk, np.ones(ct.shape, dtype=np.int64), CryptoRng.from_seed(0))
        ct = ctx.mult(ct, one)
    assert isinstance(ct, Ciphertext)
    m = ctx.dec(sk, ct)
    return int(m) if m.ndim == 0 else [int(v) for v in m.reshape(-1)]


def golden_files() -> dict[str, bytes]:
    """Every golden file's name and exact content (pure: no I/O)."""
    messages, mk, doc = _messages()
    files: dict[str, bytes] = {}
    record: dict[str, object] = {
        "format": _FORMAT,
        "protocol_version": 1,
        "seed": GOLDEN_SEED,
        "note": (
            "PUBLISHED TEST KEYS: never use them for anything but test vectors. Each key is "
            "Context(get_preset(param_set)).keygen(CryptoRng.from_seed(seed)) as the stream's "
            "first draw; sk entries are decimal strings in [0, q). Enc2 plaintexts are what "
            "Dec(Enc2(m) x_C Enc(1)) returns; with B^i = L, row i*(N+1) alone is Enc(m)."
        ),
        "keys": {
            m.ctx.params.name: {
                "param_set": m.ctx.params.name,
                "q": str(m.ctx.params.q),
                "L": str(m.ctx.params.L),
                "p": str(m.ctx.params.p),
                "N": m.ctx.params.n,
                "sk": [str(v) for v in m.sk.ints(m.ctx.ring)],
            }
            for m in (mk, doc)
        },
        "files": {},
    }
    entries: dict[str, object] = {}
    for name, (msg, plain) in messages.items():
        data = encode(msg)
        assert decode(data) == msg  # the generator never writes a vector it cannot read
        fname = f"{name}.msgpack"
        files[fname] = data
        entries[fname] = {
            "type": msg.type,
            "bytes": len(data),
            "sha256": hashlib.sha256(data).hexdigest(),
            "fields": describe(msg),
            "plaintexts": plain,
        }
    record["files"] = entries
    files["golden.json"] = (json.dumps(record, indent=2, ensure_ascii=False) + "\n").encode()
    return dict(sorted(files.items()))


def write_golden(directory: str | Path) -> list[Path]:
    """Write the golden vectors and golden.json into ``directory``; return the paths."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, data in golden_files().items():
        path = out / name
        path.write_bytes(data)
        paths.append(path)
    return paths

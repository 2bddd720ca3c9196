"""Golden vectors: decode to their recorded meaning, re-encode byte-identically, decrypt right."""

from __future__ import annotations

import hashlib
import json
import math
import re
from functools import cache
from pathlib import Path
from typing import Any

import pytest

from protocol.codec import decode, encode
from protocol.crypto.lwe import Ciphertext, Enc2Ciphertext
from protocol.crypto.secret import SecretKey, secret_context_for
from protocol.golden import (
    GOLDEN_SEED,
    blocks_of,
    describe,
    golden_files,
    golden_key,
    plaintext_of,
    secret_key_from_ints,
    write_golden,
)
from protocol.messages import MESSAGE_CLASSES
from protocol.wire import ciphertext_from_block

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = ROOT / "tests" / "golden"
RECORD = json.loads((GOLDEN / "golden.json").read_text(encoding="utf-8"))
FILES = sorted(RECORD["files"])


@cache
def published_key(param_set: str) -> SecretKey:
    return secret_key_from_ints(param_set, [int(v) for v in RECORD["keys"][param_set]["sk"]])


def test_one_file_per_message_type() -> None:
    types = {RECORD["files"][f]["type"] for f in FILES}
    assert types == set(MESSAGE_CLASSES)
    on_disk = {p.name for p in GOLDEN.glob("*.msgpack")}
    assert on_disk == set(FILES)
    assert RECORD["seed"] == GOLDEN_SEED == 20261214


@pytest.mark.parametrize("name", FILES)
def test_decodes_to_recorded_meaning_and_reencodes(name: str) -> None:
    entry = RECORD["files"][name]
    data = (GOLDEN / name).read_bytes()
    assert len(data) == entry["bytes"]
    assert hashlib.sha256(data).hexdigest() == entry["sha256"]
    msg = decode(data, MESSAGE_CLASSES[entry["type"]])
    assert describe(msg) == entry["fields"]
    assert encode(msg) == data


@pytest.mark.parametrize("name", FILES)
def test_ciphertexts_decrypt_to_recorded_plaintexts(name: str) -> None:
    entry = RECORD["files"][name]
    msg = decode((GOLDEN / name).read_bytes())
    blocks = dict(blocks_of(msg))
    assert set(blocks) == set(entry["plaintexts"])
    for path, block in blocks.items():
        sk = published_key(block.param_set)
        want = entry["plaintexts"][path]
        assert plaintext_of(block, sk) == want, path
        # independently of ×_C: Enc rows via Context.dec, Enc2 via the row with B^i = L
        ctx = secret_context_for(block.param_set)
        ct = ciphertext_from_block(block, block.param_set, block.kind, block.shape)
        if isinstance(ct, Enc2Ciphertext):
            ps = ctx.params
            i = round(math.log(ps.L, ps.base))
            assert ps.base**i == ps.L
            ints = ctx.to_ints(ct)
            row = ints[..., i * ctx.n1, :]
            got = ctx.dec(sk, ctx.ciphertext_from_ints(row.tolist()))
        else:
            assert isinstance(ct, Ciphertext)
            got = ctx.dec(sk, ct)
        got_list = int(got) if got.ndim == 0 else [int(v) for v in got.reshape(-1)]
        assert got_list == want, path


def test_published_keys_come_from_the_seed() -> None:
    for param_set, rec in RECORD["keys"].items():
        ctx, sk, _ = golden_key(param_set)
        assert [str(v) for v in sk.ints(ctx.ring)] == rec["sk"]
        assert rec["q"] == str(ctx.params.q) and rec["N"] == ctx.params.n


def test_generator_is_deterministic_and_matches_checked_in(tmp_path: Path) -> None:
    first = golden_files()
    assert golden_files() == first
    for name, data in first.items():
        assert (GOLDEN / name).read_bytes() == data, (
            f"tests/golden/{name} differs from protocol.golden; review the change, then "
            "regenerate with `heform schema` (or protocol.golden.write_golden)"
        )
    paths = write_golden(tmp_path)
    assert {p.name for p in paths} == set(first)


def _doc_hexdump() -> bytes:
    text = (ROOT / "docs" / "protocol.md").read_text(encoding="utf-8")
    block = re.search(r"```hexdump\n(.*?)```", text, re.S)
    assert block is not None, "docs/protocol.md lost its hexdump block"
    out = bytearray()
    expect = 0
    for line in block.group(1).splitlines():
        offset, _, rest = line.partition(":")
        assert int(offset, 16) == expect, line
        chunk = bytes.fromhex(rest.split("#")[0])
        out += chunk
        expect += len(chunk)
    return bytes(out)


def test_protocol_doc_hexdump_is_the_golden_example() -> None:
    assert _doc_hexdump() == (GOLDEN / "doc_example.msgpack").read_bytes()


def test_protocol_doc_worked_decryption() -> None:
    text = (ROOT / "docs" / "protocol.md").read_text(encoding="utf-8")
    sk: Any = RECORD["keys"]["paper@N1"]["sk"][0]
    assert f"sk = [{sk}]" in text
    msg = decode((GOLDEN / "doc_example.msgpack").read_bytes())
    ct = ciphertext_from_block(msg.edges[0].gradient, "paper@N1", "enc", (2,))
    ctx = secret_context_for("paper@N1")
    key = published_key("paper@N1")
    assert ctx.dec(key, ct).tolist() == [-3, 5]
    noise = ctx.noise(key, ct).tolist()  # type: ignore[arg-type]
    assert f"noise +{noise[0]}" in text and f"noise +{noise[1]}" in text


def test_protocol_doc_register_and_step_excerpts_are_the_golden_files() -> None:
    """§6.1: every shown line of the Register and Step dumps is the file's bytes at its offset."""
    text = (ROOT / "docs" / "protocol.md").read_text(encoding="utf-8")
    blocks = re.findall(r"```hexdump-excerpt\n(.*?)```", text, re.S)
    assert len(blocks) == 2, "docs/protocol.md §6.1 should show a Register and a Step"
    for block, name in zip(blocks, ("doc_register", "doc_step"), strict=True):
        data = (GOLDEN / f"{name}.msgpack").read_bytes()
        assert decode(data).type == name.removeprefix("doc_")
        end = 0
        for line in block.splitlines():
            if line.lstrip().startswith("…"):
                continue  # an elided stretch of a block's data
            offset, _, rest = line.partition(":")
            at = int(offset, 16)
            chunk = bytes.fromhex(rest.split("#")[0])
            assert data[at : at + len(chunk)] == chunk, (name, line)
            end = at + len(chunk)
        assert end == len(data), f"{name}: the dump stops at {end} of {len(data)} bytes"
        size = f"{len(data):,}".replace(",", " ")
        assert f"`tests/golden/{name}.msgpack` ({size}" in text, (name, "size in §6.1")

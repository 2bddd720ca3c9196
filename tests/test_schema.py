"""The checked-in JSON Schemas are current, and real messages conform to them."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jsonschema
import pytest

from protocol.codec import decode
from protocol.messages import MESSAGE_CLASSES
from protocol.schema import render, schema_documents, write_schemas

ROOT = Path(__file__).resolve().parent.parent
SCHEMA_DIR = ROOT / "docs" / "schema"
GOLDEN_DIR = ROOT / "tests" / "golden"
REGENERATE = (
    "regenerate with: python -c 'from protocol.schema import write_schemas; "
    'write_schemas("docs/schema")\' (or `heform schema`)'
)


def test_checked_in_schemas_are_current() -> None:
    docs = schema_documents()
    on_disk = {p.name for p in SCHEMA_DIR.glob("*.json")}
    assert on_disk == set(docs), f"docs/schema has {sorted(on_disk)}; {REGENERATE}"
    for name, doc in docs.items():
        text = (SCHEMA_DIR / name).read_text(encoding="utf-8")
        assert text == render(doc), f"docs/schema/{name} is stale; {REGENERATE}"


def test_write_schemas(tmp_path: Path) -> None:
    paths = write_schemas(tmp_path / "s")
    assert {p.name for p in paths} == {f"{t}.json" for t in MESSAGE_CLASSES}
    for p in paths:
        assert p.read_bytes() == (SCHEMA_DIR / p.name).read_bytes()


def test_schemas_are_valid_and_require_every_field() -> None:
    for name, doc in schema_documents().items():
        jsonschema.Draft202012Validator.check_schema(doc)
        assert doc["required"] == list(doc["properties"]), name  # type: ignore[index]
        for sub in doc.get("$defs", {}).values():  # type: ignore[attr-defined]
            if sub.get("type") == "object":
                assert sub["required"] == list(sub["properties"])
        assert doc["properties"]["v"]["const"] == 1  # type: ignore[index]


def _golden(tag: str) -> Any:
    return decode((GOLDEN_DIR / f"{tag}.msgpack").read_bytes())


@pytest.mark.parametrize("tag", sorted(MESSAGE_CLASSES))
def test_golden_messages_conform(tag: str) -> None:
    schema = schema_documents()[f"{tag}.json"]
    validator = jsonschema.Draft202012Validator(schema)
    instance = json.loads(_golden(tag).model_dump_json())
    validator.validate(instance)
    # and the schema refuses what the decoder refuses
    for field in list(instance):
        broken = dict(instance)
        del broken[field]
        assert not validator.is_valid(broken), field
    assert not validator.is_valid({**instance, "extra": 1})
    assert not validator.is_valid({**instance, "v": 2})
    assert not validator.is_valid({**instance, "type": "nope"})


def test_block_positions_are_annotated() -> None:
    step = schema_documents()["step.json"]
    edge = step["$defs"]["EdgeInput"]["properties"]  # type: ignore[index]
    assert edge["z"]["x-heform-kind"] == "enc2" and edge["z"]["x-heform-shape"] == [2]
    assert edge["e"]["x-heform-kind"] == "enc" and edge["e"]["x-heform-shape"] == []

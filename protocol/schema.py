"""JSON Schema (draft 2020-12) of every message, generated from the pydantic models.

The schemas describe the *fields*; on the wire a message is msgpack (see
:mod:`protocol.codec`), where bytes are ``bin``. In JSON renderings (logs, these schemas)
bytes appear as base64 strings. Every property is required: encoders write nil-able fields as
nil. Constraints the schema language cannot say (block sizes, key_set_id = hash of the keys,
edges incident to the agent) are in docs/protocol.md.

>>> docs = schema_documents()
>>> sorted(docs)[:3]
['error.json', 'register.json', 'register_ack.json']
>>> docs["step.json"]["properties"]["type"]["const"]
'step'
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Final

from protocol.messages import MESSAGE_CLASSES
from protocol.wire import PROTOCOL_VERSION

__all__ = ["JSON_SCHEMA_DIALECT", "render", "schema_documents", "write_schemas"]

JSON_SCHEMA_DIALECT: Final = "https://json-schema.org/draft/2020-12/schema"
_WIRE_NOTE: Final = (
    "heform protocol v{v}, message type '{tag}'. On the wire this is a msgpack map with the "
    "keys in the order listed here; bytes are msgpack bin (base64 only in JSON renderings)."
)


def _tidy(node: object) -> None:
    """Drop Python-side defaults and doctest examples: the wire requires every field."""
    if isinstance(node, dict):
        node.pop("default", None)
        desc = node.get("description")
        if isinstance(desc, str) and ">>>" in desc:
            node["description"] = desc.split(">>>")[0].strip()
        for value in node.values():
            _tidy(value)
    elif isinstance(node, list):
        for value in node:
            _tidy(value)


def schema_documents() -> dict[str, dict[str, object]]:
    """``{"<type>.json": schema}`` for every message type (pure: no I/O)."""
    docs: dict[str, dict[str, object]] = {}
    for tag, cls in MESSAGE_CLASSES.items():
        schema = cls.model_json_schema(mode="validation")
        _tidy(schema)
        doc: dict[str, object] = {
            "$schema": JSON_SCHEMA_DIALECT,
            "$id": f"urn:heform:protocol:v{PROTOCOL_VERSION}:{tag}",
            "$comment": _WIRE_NOTE.format(v=PROTOCOL_VERSION, tag=tag),
        }
        doc.update(schema)
        docs[f"{tag}.json"] = doc
    return docs


def render(doc: dict[str, object]) -> str:
    """The checked-in text of one schema: 2-space JSON, insertion order, trailing newline."""
    return json.dumps(doc, indent=2, ensure_ascii=False) + "\n"


def write_schemas(directory: str | Path) -> list[Path]:
    """Write every schema into ``directory`` (docs/schema in the repository); return the paths."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, doc in schema_documents().items():
        path = out / name
        path.write_text(render(doc), encoding="utf-8")
        paths.append(path)
    return paths

"""``heform schema``: regenerate (or check) the protocol's JSON Schemas and golden vectors."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Final

NAME: Final = "schema"
HELP: Final = "write or check docs/schema/*.json and the golden vectors in tests/golden"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register this sub-command's options."""
    parser.add_argument("--schema-dir", type=Path, default=Path("docs/schema"))
    parser.add_argument("--golden-dir", type=Path, default=Path("tests/golden"))
    parser.add_argument("--no-golden", action="store_true", help="only the JSON Schemas")
    parser.add_argument(
        "--check", action="store_true", help="compare with the files on disk; exit 1 if stale"
    )


def _expected(args: argparse.Namespace) -> dict[Path, bytes]:
    """Every generated file's path and content."""
    from protocol.schema import render, schema_documents

    files = {
        args.schema_dir / name: render(doc).encode() for name, doc in schema_documents().items()
    }
    if not args.no_golden:
        from protocol.golden import golden_files

        files.update({args.golden_dir / name: data for name, data in golden_files().items()})
    return files


def run(args: argparse.Namespace) -> int:
    """Write the files, or with --check report the stale ones."""
    files = _expected(args)
    if args.check:
        stale = [p for p, data in files.items() if not p.is_file() or p.read_bytes() != data]
        for path in stale:
            print(f"stale: {path}")
        return 1 if stale else 0
    for path, data in files.items():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
        print(f"wrote {path}")
    return 0

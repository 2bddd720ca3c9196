"""`heform vectors`: export known-answer test vectors, verify them with Python ints only."""

from __future__ import annotations

import argparse
import sys
from typing import Final

NAME: Final = "vectors"
HELP: Final = "export or verify LWE test vectors (vectors.json)"

_EXIT_FAIL: Final = 1
_EXIT_MALFORMED: Final = 2


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register `export DIR --preset NAME --seed S` and `verify PATH`."""
    sub = parser.add_subparsers(dest="vectors_command", metavar="ACTION", required=True)
    exp = sub.add_parser(
        "export",
        help="write DIR/vectors.json",
        description="Write DIR/vectors.json: parameters, secret key and enc/enc2/add/mult cases.",
    )
    exp.add_argument("dir", metavar="DIR", help="output directory (created if missing)")
    exp.add_argument(
        "--preset",
        default="paper",
        help="preset name, e.g. paper, fast@N16, or of the ring family rlwe-4096@N16",
    )
    exp.add_argument("--seed", default="0", help="seed of CryptoRng.from_seed (int or text)")
    exp.add_argument("--enc", type=int, default=4, help="number of enc cases (>= 2)")
    exp.add_argument("--enc2", type=int, default=2, help="number of enc2 cases")
    exp.add_argument("--add", type=int, default=2, help="number of add cases")
    exp.add_argument("--mult", type=int, default=2, help="number of mult cases")
    exp.add_argument(
        "--max-entries",
        type=int,
        default=None,
        help="Enc2 entries the file may hold in total (default 400000); fewer enc2 cases "
        "are written above it",
    )
    ver = sub.add_parser(
        "verify",
        help="check a vectors file with Python-int equations",
        description="Check every equation of a vectors file (exit 0 only if all pass, "
        "1 if some fail, 2 if the file is malformed).",
    )
    ver.add_argument("path", metavar="DIR", help="directory holding vectors.json (or the file)")
    ver.add_argument("-v", "--verbose", action="store_true", help="print every check")


def _seed(text: str) -> int | str:
    return int(text) if text.lstrip("-").isdigit() else text


def _export(args: argparse.Namespace) -> int:
    from protocol.crypto.rlwe.params import is_ring_preset

    if is_ring_preset(args.preset):
        return _export_ring(args)
    from protocol.crypto.params import get_preset
    from protocol.crypto.vectors import (
        DEFAULT_MAX_ENTRIES,
        CaseCounts,
        export_vectors,
        write_vectors,
    )

    ps = get_preset(args.preset)
    counts = CaseCounts(enc=args.enc, enc2=args.enc2, add=args.add, mult=args.mult)
    budget = DEFAULT_MAX_ENTRIES if args.max_entries is None else args.max_entries
    doc = export_vectors(ps, _seed(args.seed), counts=counts, max_entries=budget)
    path = write_vectors(args.dir, doc)
    cases = doc["cases"]
    told = ", ".join(f"{len(cases[k])} {k}" for k in ("enc", "enc2", "add", "mult"))
    print(f"wrote {path}: {ps.name}, seed {args.seed}: {told}")
    if "omitted" in doc:
        print(f"note: {doc['omitted']}")
    print(ps.security_note)
    return 0


def _export_ring(args: argparse.Namespace) -> int:
    """The RLWE/RGSW family (protocol.crypto.rlwe.vectors): enc, rgsw, add, extprod cases."""
    from protocol.crypto.rlwe.params import get_ring_preset
    from protocol.crypto.rlwe.vectors import DEFAULT_MAX_ENTRIES, export_vectors
    from protocol.crypto.vectors import write_vectors

    ps = get_ring_preset(args.preset)
    budget = DEFAULT_MAX_ENTRIES if args.max_entries is None else args.max_entries
    doc = export_vectors(
        ps,
        _seed(args.seed),
        enc=args.enc,
        rgsw=args.enc2,
        add=args.add,
        extprod=args.mult,
        max_entries=budget,
    )
    path = write_vectors(args.dir, doc)
    cases = doc["cases"]
    told = ", ".join(f"{len(cases[k])} {k}" for k in ("enc", "rgsw", "add", "extprod"))
    print(f"wrote {path}: {ps.name}, seed {args.seed}: {told}")
    if "omitted" in doc:
        print(f"note: {doc['omitted']}")
    print(ps.security_note)
    return 0


def _verify(args: argparse.Namespace) -> int:
    from protocol.crypto.rlwe import vectors as ring_vectors
    from protocol.crypto.vectors import load_vectors, verify_vectors

    doc = load_vectors(args.path)
    verify = ring_vectors.verify_vectors if ring_vectors.is_ring_document(doc) else verify_vectors
    report = verify(doc)
    shown = report.checks if args.verbose else report.failures
    for check in shown:
        status = "ok  " if check.ok else "FAIL"
        detail = f" ({check.detail})" if check.detail and not check.ok else ""
        print(f"{status} {check.name}{detail}")
    name = doc.get("params", {}).get("name", "?")
    print(f"{report.summary()} [{name}]")
    return 0 if report.ok else _EXIT_FAIL


def run(args: argparse.Namespace) -> int:
    """Dispatch `export` / `verify`; malformed files and bad presets return 2."""
    from protocol.crypto.errors import CryptoError

    try:
        if args.vectors_command == "export":
            return _export(args)
        return _verify(args)
    except CryptoError as exc:
        # VectorFormatError and ParameterError are both CryptoErrors: typed, no traceback.
        print(f"heform vectors: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return _EXIT_MALFORMED
    except ValueError as exc:
        print(f"heform vectors: error: {exc}", file=sys.stderr)
        return _EXIT_MALFORMED

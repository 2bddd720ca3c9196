"""`heform params`: list the parameter presets, show one in full (or as JSON)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import TYPE_CHECKING, Final

if TYPE_CHECKING:
    from protocol.crypto.params import ParamSet

NAME: Final = "params"
HELP: Final = "list the LWE and Ring-LWE/RGSW parameter presets or show one of them"

_EXIT_USAGE: Final = 2


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register `list` and `show NAME [--json]`."""
    sub = parser.add_subparsers(dest="params_command", metavar="ACTION", required=True)
    sub.add_parser("list", help="table of the presets", description="Table of the presets.")
    show = sub.add_parser(
        "show",
        help="every field of one preset",
        description="Every field of one preset; NAME may be PRESET@N<n> for another key length.",
    )
    show.add_argument(
        "name", metavar="NAME", help="preset name, e.g. paper, fast, paper@N30, rlwe-4096"
    )
    show.add_argument("--json", action="store_true", help="print ParamSet.summary() as JSON")


def _error_text(ps: ParamSet) -> str:
    if ps.error == "uniform":
        return f"U[-{ps.error_bound},{ps.error_bound}]"
    return f"DG σ={ps.sigma:g}"


def _flags(ps: ParamSet) -> str:
    # The same rule as ParamSet.security_note: flagged sets are toys, whatever their name says.
    return "DEMONSTRATION" if ps.demonstration or ps.security.bits < 64 else ""


def _list() -> int:
    from protocol.crypto.params import PRESETS

    header = ("NAME", "N", "log2 q", "base", "digits", "l", "error", "secret", "bits", "HE-std")
    rows = [header]
    flags = []
    for ps in PRESETS.values():
        sec = ps.security
        rows.append(
            (
                ps.name,
                str(ps.n),
                f"{math.log2(ps.q):.1f}",
                str(ps.base),
                ps.digits,
                str(ps.n_digits),
                _error_text(ps),
                ps.secret,
                f"{sec.bits:.1f}",
                f"{sec.bits_he_standard:.1f}",
            )
        )
        flags.append(_flags(ps))
    _print_table(rows, flags, numeric={1, 2, 3, 5, 8, 9})
    print()
    print("bits: core-SVP estimate 0.292·β (primal uSVP); HE-std: the HomomorphicEncryption.org")
    print("cost model. Any preset takes another key length as NAME@N<n>, e.g. paper@N30.")
    print()
    _list_ring()
    return 0


def _print_table(rows: list[tuple[str, ...]], flags: list[str], numeric: set[int]) -> None:
    """Aligned columns (numbers right-aligned), a FLAGS column last."""
    widths = [max(len(r[k]) for r in rows) for k in range(len(rows[0]))]
    for r, flag in zip(rows, ["FLAGS", *flags], strict=True):
        cells = [
            c.rjust(w) if k in numeric else c.ljust(w)
            for k, (c, w) in enumerate(zip(r, widths, strict=True))
        ]
        print("  ".join(cells) + "  " + flag)


def _list_ring() -> None:
    """The Ring-LWE/RGSW family (protocol.crypto.rlwe), both cost models and the HE row."""
    from protocol.crypto.rlwe.params import RING_PRESETS

    print("Ring-LWE/RGSW family (R_Q = Z_Q[X]/(X^n + 1), RNS primes, no special modulus):")
    header = ("NAME", "n", "log2 Q", "primes", "t", "B", "d", "secret", "bits", "HE-std", "HE row")
    rows = [header]
    flags = []
    for ps in RING_PRESETS.values():
        sec = ps.security
        cap = ps.he_standard_max_log_q
        rows.append(
            (
                ps.name,
                str(ps.n),
                f"{ps.log2_q:.1f}",
                "+".join(f"{math.log2(q):.1f}" for q in ps.primes),
                f"2^{math.log2(ps.t):g}" if ps.t & (ps.t - 1) == 0 else str(ps.t),
                f"2^{ps.base_bits}",
                str(ps.digits),
                f"{ps.secret} σ={ps.sigma:g}",
                f"{sec.bits:.1f}",
                f"{sec.bits_he_standard:.1f}",
                f"<= {cap}" if cap else "—",
            )
        )
        flags.append("DEMONSTRATION" if ps.demonstration else "")
    _print_table(rows, flags, numeric={1, 2, 6, 8, 9})
    print()
    print("bits: core-SVP; HE-std: the HomomorphicEncryption.org model; HE row: the standard's")
    print("largest log2 Q at 128 bits for this n (ternary secret). NAME@N<n> keeps the primes and")
    print("gadget at another degree (tests only: flagged DEMONSTRATION).")


def _show_ring(name: str, as_json: bool) -> int:
    from protocol.crypto.rlwe import noise as rn
    from protocol.crypto.rlwe import wire
    from protocol.crypto.rlwe.params import get_ring_preset

    ps = get_ring_preset(name)
    if as_json:
        print(json.dumps(ps.summary(), indent=2))
        return 0
    sec = ps.security
    chain = rn.law_chain(ps)
    sizes = wire.sizes(ps)
    fields: list[tuple[str, object]] = [
        ("name", ps.name),
        ("ring", f"Z_Q[X]/(X^{ps.n} + 1)"),
        ("ring degree n", ps.n),
        ("RNS primes q_j", ", ".join(str(q) for q in ps.primes)),
        ("ciphertext modulus Q", ps.Q),
        ("log2 Q", f"{ps.log2_q:.2f}"),
        ("plaintext modulus t", ps.t),
        ("scale Δ = ⌊Q/t⌋", ps.delta),
        ("gadget base B", f"2^{ps.base_bits}"),
        ("gadget digits d", ps.digits),
        ("RGSW rows 2d", ps.rows),
        ("largest |digit|", ps.digit_max),
        ("error", f"discrete Gaussian σ = {ps.sigma:g}, cut at {ps.error_max}"),
        ("secret", ps.secret),
        ("security (core-SVP)", f"{sec.bits:.1f} bits, β = {sec.beta}, m = {sec.samples}"),
        ("security (HE-standard model)", f"{sec.bits_he_standard:.1f} bits"),
        ("HE-standard 128-bit row", f"log2 Q <= {ps.he_standard_max_log_q}"),
        ("within the HE-standard row", ps.within_he_standard),
        ("law chain worst-case noise", f"2^{math.log2(max(chain.worst, 1)):.1f}"),
        ("noise margin below Δ/2", f"{rn.margin_bits(ps, chain):.2f} bits"),
        ("RLWE bytes (full / seeded)", f"{sizes['rlwe']} / {sizes['rlwe_seeded']}"),
        ("RGSW bytes (full / seeded)", f"{sizes['rgsw']} / {sizes['rgsw_seeded']}"),
        ("note", ps.security_note),
        ("description", ps.description),
    ]
    width = max(len(k) for k, _ in fields)
    for key, value in fields:
        print(f"{key.ljust(width)}  {value}")
    return 0


def _show(name: str, as_json: bool) -> int:
    from protocol.crypto.params import get_preset
    from protocol.crypto.rlwe.params import is_ring_preset

    if is_ring_preset(name):
        return _show_ring(name, as_json)
    ps = get_preset(name)
    if as_json:
        print(json.dumps(ps.summary(), indent=2))
        return 0
    sec = ps.security
    fields: list[tuple[str, object]] = [
        ("name", ps.name),
        ("key length N", ps.n),
        ("plaintext modulus p", ps.p),
        ("scale L", ps.L),
        ("ciphertext modulus q = L·p", ps.q),
        ("log2 q", f"{math.log2(ps.q):.2f}"),
        ("gadget base B", ps.base),
        ("digits", ps.digits),
        ("gadget length l", ps.n_digits),
        ("Enc2 rows l·(N+1)", ps.rows),
        ("largest |digit|", ps.digit_max),
        ("E[digit²]", f"{ps.digit_mean_square:.6g}"),
        ("error", _error_text(ps)),
        ("error bound (fresh |e| max)", ps.error_max),
        ("error σ", f"{ps.error_sigma:.6g}"),
        ("secret", ps.secret),
        ("secret σ", f"{ps.secret_width:.6g}"),
        ("security (core-SVP)", f"{sec.bits:.1f} bits, β = {sec.beta}, m = {sec.samples}"),
        ("security (HE-standard model)", f"{sec.bits_he_standard:.1f} bits"),
        ("demonstration", ps.demonstration),
        ("note", ps.security_note),
        ("description", ps.description),
    ]
    width = max(len(k) for k, _ in fields)
    for key, value in fields:
        print(f"{key.ljust(width)}  {value}")
    return 0


def run(args: argparse.Namespace) -> int:
    """Dispatch `list` / `show`; unknown names print an error and return 2."""
    from protocol.crypto.errors import CryptoError

    try:
        if args.params_command == "list":
            return _list()
        return _show(args.name, args.json)
    except CryptoError as exc:
        print(f"heform params: error: {exc}", file=sys.stderr)
        return _EXIT_USAGE

"""The rows of ``heform bench crypto``: what each measures, the record, and how it prints."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Final

OPS: Final = ("enc", "enc2", "enc2_pooled", "add_mR", "dec", "mult", "mult_cold")
#: messages: Enc/Dec of M, and ×_C of Enc2(M1) with Enc(M2)
M: Final = 3
M1: Final = 5
M2: Final = -7


@dataclass
class Row:
    """One measured operation; None where not measured."""

    op: str
    N: int
    preset: str
    ring: str
    seconds_median: float | None
    samples: int
    reference_seconds_median: float | None
    reference_samples: int
    #: reference_seconds_median / seconds_median: how many times faster the fast path is
    ratio: float | None
    eclib_seconds_median: float | None
    #: the fast path's decryptions agree with the plaintext and with the reference
    agrees: bool | None
    note: str = ""


class Progress:
    """One line per finished row on stderr."""

    def __init__(self, total: int) -> None:
        self.total = total
        self.done = 0

    def row(self, r: Row) -> None:
        """Report ``r`` as finished."""
        self.done += 1
        ours = ms(r.seconds_median)
        ref = ms(r.reference_seconds_median)
        print(
            f"[{self.done:3d}/{self.total}] {r.preset:>16} N={r.N:<5d} {r.op:<12} "
            f"ours {ours:>10}  reference {ref:>10}",
            file=sys.stderr,
            flush=True,
        )

    def say(self, text: str) -> None:
        """A note between the row lines."""
        print(f"          {text}", file=sys.stderr, flush=True)


def ms(seconds: float | None) -> str:
    """Seconds as milliseconds (seconds from 10 s up), "—" when not measured."""
    if seconds is None:
        return "—"
    return f"{seconds * 1e3:.3f} ms" if seconds < 10 else f"{seconds:.1f} s"


def table(rows: list[Row], env: dict[str, str]) -> str:
    """The rows as a fixed-width table."""
    head = ("preset", "N", "op", "ours", "reference", "× faster", "eclib", "agrees")
    lines = [head]
    for r in rows:
        lines.append(
            (
                r.preset,
                str(r.N),
                r.op,
                ms(r.seconds_median),
                ms(r.reference_seconds_median),
                f"{r.ratio:.1f}" if r.ratio is not None else "—",
                ms(r.eclib_seconds_median),
                {True: "yes", False: "NO", None: "—"}[r.agrees],
            )
        )
    widths = [max(len(line[i]) for line in lines) for i in range(len(head))]
    text = [
        "  ".join(
            cell.rjust(w) if i in (1, 3, 4, 5, 6) else cell.ljust(w)
            for i, (cell, w) in enumerate(zip(line, widths, strict=True))
        )
        for line in lines
    ]
    text.insert(1, "  ".join("-" * w for w in widths))
    info = ", ".join(f"{k} {v}" for k, v in env.items())
    return "\n".join([*text, "", f"medians; {info}"])

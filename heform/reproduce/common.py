"""Shared plumbing of the reproductions: progress bar, CSV/JSON output, matplotlib, quieting.

tqdm is not a dependency, so :class:`Progress` is a tiny bar on stderr: redrawn in place on a
terminal, one line per 10 % otherwise (CI logs).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import sys
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import IO, Any, Final

import numpy as np

__all__ = [
    "Progress",
    "json_safe",
    "load_average",
    "pyplot",
    "quiet",
    "write_csv",
    "write_json",
]

BAR_WIDTH: Final[int] = 28
# Non-terminal streams get a line at each of these fractions of the work, and at least this
# often while work goes on (units of work can take very different times).
LOG_STEP: Final[float] = 0.1
LOG_EVERY_S: Final[float] = 30.0


class Progress:
    """Tiny progress bar: redrawn on a terminal, else a line per 10 % of work or per 30 s."""

    def __init__(self, total: float, label: str, stream: IO[str] | None = None) -> None:
        """Start the clock; nothing is drawn until the first advance."""
        self.total = max(float(total), 1e-9)
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.done = 0.0
        self.started = time.monotonic()
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._logged = -1
        self._last_line = self.started

    def advance(self, n: float = 1.0, note: str = "") -> None:
        """Count ``n`` units of work done and redraw."""
        self.done = min(self.total, self.done + n)
        frac = self.done / self.total
        elapsed = time.monotonic() - self.started
        filled = round(BAR_WIDTH * frac)
        line = (
            f"{self.label} [{'#' * filled}{'.' * (BAR_WIDTH - filled)}] {100 * frac:3.0f}% "
            f"{_clock(elapsed)} {note}"
        )
        if self._tty:
            self.stream.write("\r" + line[:120].ljust(120))
            self.stream.flush()
        elif (
            int(frac / LOG_STEP) > self._logged or time.monotonic() - self._last_line > LOG_EVERY_S
        ):
            self._logged = int(frac / LOG_STEP)
            self._last_line = time.monotonic()
            print(line, file=self.stream, flush=True)

    def close(self, note: str = "done") -> None:
        """Finish the bar with a final line."""
        elapsed = time.monotonic() - self.started
        if self._tty:
            self.stream.write("\r" + " " * 120 + "\r")
        print(f"{self.label}: {note} in {_clock(elapsed)}", file=self.stream, flush=True)


def _clock(seconds: float) -> str:
    """m:ss."""
    m, s = divmod(int(seconds), 60)
    return f"{m}:{s:02d}"


def quiet() -> None:
    """Silence what the runs would otherwise print many times over (kept in the summaries)."""
    # The agents log the demonstration-parameter note and noise-watch warnings per agent.
    logging.getLogger("heform").setLevel(logging.ERROR)


def pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def json_safe(x: Any) -> Any:
    """Numbers and containers with inf/NaN turned into None and numpy scalars into Python."""
    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [json_safe(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_json(path: Path, obj: Any) -> None:
    """Pretty JSON, inf/NaN as null."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(json_safe(obj), indent=1, sort_keys=True) + "\n")


def write_csv(path: Path, header: Sequence[str], rows: Iterable[Sequence[Any]]) -> None:
    """A CSV with a header row; floats written with repr precision, inf/NaN as empty."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for row in rows:
            w.writerow(["" if _is_bad(v) else v for v in row])


def _is_bad(v: Any) -> bool:
    """inf, NaN or None."""
    return v is None or (isinstance(v, float) and not math.isfinite(v))


def load_average() -> list[float] | None:
    """1/5/15-minute load average (other work on the machine inflates measured times)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None

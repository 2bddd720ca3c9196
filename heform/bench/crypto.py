"""`heform bench crypto`: the scheme's operations on one integer, beside pure-Python and eclib.

For each key length N and each of two preset families — the paper's modulus (``paper`` family:
q = 10^24 at N = 10, 10^25 from N = 30; base 10, uniform secret) and the power-of-two preset
(``fast@N..``: q = 2^96 on limbs, base 2^16 balanced, ternary secret) — it times, on one integer:

* ``enc``: Enc; ``dec``: Dec;
* ``enc2``: fresh Enc2 (draws O = l·(N+1) encryptions of zero); ``enc2_pooled``: Enc2 with O
  from a :class:`~protocol.crypto.pool.ZeroPool` filled beforehand; ``add_mR``: adding m·R to
  a block O alone (what a pooled Enc2 should cost);
* ``mult``: ×_C on a prepared Enc2 ciphertext (an evaluation key: its packed form is built
  once by ``Context.prepare_multiplier`` and cached); ``mult_cold``: ×_C on an Enc2
  ciphertext used once, read in one pass (the agent's per-step Enc2 at the edge).

Beside each, in the same run, the same equations on Python ints
(:class:`protocol.crypto.reference.Reference`, randomness from :mod:`secrets`), and eclib's
Regev/GSW (public-key, base-2 gadget) where it is installed. A reference or eclib call that
would take longer than ``--deadline`` (predicted from the smaller N already measured, or cut
by an alarm) is skipped and reported as null. Every row also records whether the fast path's
decryptions agree with the expected plaintext and with the reference's.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import asdict
from types import ModuleType
from typing import Any, Final

# The rows and timing helpers load no numpy (run sets the BLAS threads first); OPS and Row are
# this kind's public figures.
from heform.bench._rows import OPS, Progress, Row, table
from heform.bench._timing import OURS_BUDGET, Predictor

__all__ = ["OPS", "Row", "add_arguments", "preset_name", "run"]

NAME: Final = "crypto"
HELP: Final = (
    "time Enc, Enc2 (fresh and pooled), Dec and ×_C against the pure-Python reference and eclib"
)

FULL_N: Final = (10, 30, 60, 90, 120, 256, 512, 1024)
QUICK_N: Final = (10, 30)
FAMILIES: Final = ("paper", "fast")
#: the Ring-LWE/RGSW family (heform.bench._ring), run when named in --family
RING_FAMILY: Final = "rlwe"
#: how one call grows with N at fixed q (predicts a slow call from the smaller N measured)
REF_GROWTH: Final = {
    "enc": 1,
    "dec": 1,
    "enc2": 2,
    "enc2_pooled": 2,
    "add_mR": 1,
    "mult": 2,
}
ECLIB_GROWTH: Final = {"keygen": 2, "enc": 2, "dec": 1, "enc2": 3, "mult": 2}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `heform bench crypto`."""
    parser.add_argument("--json", action="store_true", help="print the rows as a JSON list")
    parser.add_argument(
        "--quick", action="store_true", help=f"only N in {QUICK_N}, fewer samples (tests)"
    )
    parser.add_argument(
        "--samples", type=int, default=None, metavar="K", help="samples per median (15; quick 3)"
    )
    parser.add_argument(
        "--n", type=int, nargs="+", default=None, metavar="N", help=f"key lengths {FULL_N}"
    )
    parser.add_argument(
        "--family",
        choices=(*FAMILIES, RING_FAMILY),
        nargs="+",
        default=None,
        help="preset families (default: paper and fast; rlwe: the Ring-LWE/RGSW presets)",
    )
    parser.add_argument(
        "--deadline",
        type=float,
        default=None,
        metavar="S",
        help="longest single reference/eclib call in seconds (60; quick 5)",
    )
    parser.add_argument("--no-eclib", action="store_true", help="do not time eclib")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        metavar="T",
        help="BLAS threads (default 1: one core, like the reference; 0: the library's default)",
    )


def preset_name(family: str, n: int) -> str:
    """The preset of a family at key length N (named presets first, else ``NAME@N<n>``)."""
    from protocol.crypto.params import PRESETS

    if family == "paper":
        named = "paper" if n == 10 else f"paper-N{n}"
        # Beyond the paper's N the modulus stays that of its largest set (q = 10^25).
        return named if named in PRESETS else f"paper-N120@N{n}"
    return f"fast@N{n}"


def _load_eclib() -> tuple[ModuleType, ModuleType] | None:
    """eclib's Regev and GSW modules, or None when eclib is not installed."""
    try:
        from eclib import gsw, regev
    except ImportError:
        return None
    return regev, gsw


def _environment() -> dict[str, str]:
    """What the table's footer says about this run's host and libraries."""
    import numpy as np

    from heform.bench._host import host_info

    host = host_info()
    return {
        "python": str(host["python"]),
        "numpy": np.__version__,
        "cpus": str(host["cpus"]),
        "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "default"),
        "kernels": "on" if host["kernels"] else "off",
        "speed gauge ms": str(host["speed_gauge_ms"]),
    }


def _set_blas_threads(threads: int) -> str:
    """Fix the BLAS thread count before numpy loads it; a note when that is too late."""
    if threads <= 0:
        return ""
    if "numpy" in sys.modules:
        return "numpy was already loaded: BLAS threads left as they are"
    # One thread per call: multithreaded BLAS on small products mostly spins, and on a busy
    # machine (or beside other workers) it is many times slower than one core.
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(threads)
    return ""


def run(args: argparse.Namespace) -> int:
    """Measure every (family, N, op) row; print a table, or JSON with --json."""
    late = _set_blas_threads(args.threads)
    ns = tuple(args.n) if args.n else (QUICK_N if args.quick else FULL_N)
    samples = args.samples or (3 if args.quick else 15)
    deadline = args.deadline or (5.0 if args.quick else 60.0)
    families = tuple(args.family) if args.family else FAMILIES
    ring = RING_FAMILY in families
    families = tuple(f for f in families if f != RING_FAMILY)
    # Imported only now: numpy (which they load) must see the BLAS thread count set above.
    from heform.bench import _ring
    from heform.bench._lwe import bench_preset

    eclib = None if args.no_eclib or not families else _load_eclib()

    ring_presets = _ring_presets()
    progress = Progress(
        len(families) * len(ns) * len(OPS) + (len(ring_presets) * len(_ring.OPS) if ring else 0)
    )
    if eclib is None and not args.no_eclib and families:
        progress.say("eclib is not installed: its column stays empty")
    if late:
        progress.say(late)
    rows: list[Row] = []
    for family in families:
        ref_pred, ec_pred = Predictor(REF_GROWTH), Predictor(ECLIB_GROWTH)
        for n in sorted(ns):
            preset = preset_name(family, n)
            rows += bench_preset(
                preset, n, max(1, samples), deadline, ref_pred, ec_pred, eclib, progress
            )
    figures: list[dict[str, Any]] = []
    if ring:
        ring_rows, figures = _ring.bench_ring(
            ring_presets, max(1, samples), OURS_BUDGET, Row, progress
        )
        rows += ring_rows
    if args.json:
        json.dump([asdict(r) for r in rows], sys.stdout, indent=1)
        print()
    else:
        print(table(rows, _environment()))
        if figures:
            print()
            print(_ring.figures_table(figures))
    return 0 if all(r.agrees is not False for r in rows) else 1


def _ring_presets() -> tuple[str, ...]:
    """The family's presets, measured side by side."""
    from protocol.crypto.rlwe.params import RING_PRESETS

    return tuple(RING_PRESETS)

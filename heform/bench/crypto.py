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
import contextlib
import gc
import json
import math
import signal
import statistics
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from typing import Any, Final

NAME: Final = "crypto"
HELP: Final = (
    "time Enc, Enc2 (fresh and pooled), Dec and ×_C against the pure-Python reference and eclib"
)

FULL_N: Final = (10, 30, 60, 90, 120, 256, 512, 1024)
QUICK_N: Final = (10, 30)
FAMILIES: Final = ("paper", "fast")
#: the Ring-LWE/RGSW family (heform.bench._ring), run when named in --family
RING_FAMILY: Final = "rlwe"
OPS: Final = ("enc", "enc2", "enc2_pooled", "add_mR", "dec", "mult", "mult_cold")
#: seconds of repeated samples per row for the fast path and for the reference
OURS_BUDGET: Final = 10.0
REF_BUDGET: Final = 20.0
#: bytes of precomputed Enc2 blocks a pooled measurement may hold at once
POOL_MEMORY: Final = 1_500_000_000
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
#: messages: Enc/Dec of M, and ×_C of Enc2(M1) with Enc(M2)
M: Final = 3
M1: Final = 5
M2: Final = -7
ECLIB_SIGMA: Final = 3.2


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


class _Deadline(Exception):
    """A reference or eclib call ran past its deadline."""


@contextlib.contextmanager
def _deadline(seconds: float) -> Iterator[None]:
    """Raise _Deadline in the main thread after ``seconds`` (no-op where alarms are absent)."""
    if (
        not hasattr(signal, "setitimer")
        or threading.current_thread() is not threading.main_thread()
    ):
        yield
        return

    def _alarm(signum: int, frame: object) -> None:
        raise _Deadline

    old = signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _timed(fn: Callable[[], object]) -> tuple[float, object]:
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def _median(
    fn: Callable[[], object],
    samples: int,
    budget: float,
    setup: Callable[[], Callable[[], object]] | None = None,
) -> tuple[float, int]:
    """Median of up to ``samples`` timed calls within ``budget`` seconds (at least one).

    With ``setup``, each sample times the callable that ``setup()`` returns (setup untimed).
    """
    times: list[float] = []
    while len(times) < samples and (not times or sum(times) < budget):
        call = setup() if setup else fn
        times.append(_timed(call)[0])
    return statistics.median(times), len(times)


class _Predictor:
    """Predicts a call's duration from the same call at the largest smaller N measured."""

    def __init__(self, growth: dict[str, int]) -> None:
        self.growth = growth
        self.last: dict[str, tuple[int, float]] = {}

    def predict(self, op: str, n: int) -> float | None:
        seen = self.last.get(op)
        if seen is None:
            return None
        n0, t0 = seen
        return t0 * (n / n0) ** self.growth[op]

    def record(self, op: str, n: int, seconds: float) -> None:
        self.last[op] = (n, seconds)

    def skip(self, op: str, n: int, deadline: float) -> str:
        """A reason to skip the call, or ''."""
        est = self.predict(op, n)
        if est is not None and est > deadline:
            self.last[op] = (n, est)  # keep extrapolating from the estimate
            return f"{op}: one call ≈ {est:.0f} s > {deadline:.0f} s"
        return ""


@dataclass
class _Slow:
    """A reference/eclib timing: median and samples, or None and why."""

    seconds: float | None = None
    samples: int = 0
    note: str = ""


def _slow_time(
    op: str,
    n: int,
    fn: Callable[[], object],
    pred: _Predictor,
    deadline: float,
    samples: int,
    setup: Callable[[], Callable[[], object]] | None = None,
) -> tuple[_Slow, object]:
    """Time a slow-path call: skip if predicted past the deadline, else one call under an alarm,
    then more samples while the budget lasts. Returns the timing and the first call's result."""
    why = pred.skip(op, n, deadline)
    if why:
        return _Slow(note=why), None
    call = setup() if setup else fn
    try:
        with _deadline(deadline):
            first, out = _timed(call)
    except _Deadline:
        pred.record(op, n, deadline * 1.01)
        return _Slow(note=f"{op}: cut at the {deadline:.0f} s deadline"), None
    pred.record(op, n, first)
    times = [first]
    budget = min(REF_BUDGET, deadline)
    while len(times) < samples and sum(times) + first < budget:
        times.append(_timed(setup() if setup else fn)[0])
    return _Slow(statistics.median(times), len(times)), out


class _Progress:
    """One line per finished row on stderr."""

    def __init__(self, total: int) -> None:
        self.total = total
        self.done = 0

    def row(self, r: Row) -> None:
        self.done += 1
        ours = _ms(r.seconds_median)
        ref = _ms(r.reference_seconds_median)
        print(
            f"[{self.done:3d}/{self.total}] {r.preset:>16} N={r.N:<5d} {r.op:<12} "
            f"ours {ours:>10}  reference {ref:>10}",
            file=sys.stderr,
            flush=True,
        )

    def say(self, text: str) -> None:
        print(f"          {text}", file=sys.stderr, flush=True)


def _ms(seconds: float | None) -> str:
    if seconds is None:
        return "—"
    return f"{seconds * 1e3:.3f} ms" if seconds < 10 else f"{seconds:.1f} s"


def _load_eclib() -> tuple[Any, Any] | None:
    """eclib's Regev and GSW modules, or None when eclib is not installed."""
    try:
        from eclib import gsw, regev
    except ImportError:
        return None
    return regev, gsw


def _bench_family_n(
    family: str,
    n: int,
    samples: int,
    deadline: float,
    ref_pred: _Predictor,
    ec_pred: _Predictor,
    eclib: tuple[Any, Any] | None,
    progress: _Progress,
) -> list[Row]:
    """Every op of one preset at one key length."""
    import numpy as np

    from protocol.crypto.lwe import Enc2Ciphertext
    from protocol.crypto.params import get_preset
    from protocol.crypto.pool import ZeroPool
    from protocol.crypto.reference import Reference, cmod
    from protocol.crypto.rng import CryptoRng
    from protocol.crypto.secret import SecretContext

    ps = get_preset(preset_name(family, n))
    ctx = SecretContext(ps)
    q = ps.q
    rng = CryptoRng()
    sk = ctx.keygen(rng)
    ref = Reference(ps)
    sk_ref = [cmod(v, q) for v in sk.ints(ctx.ring)]
    ring = type(ctx.ring).__name__
    seconds: dict[str, tuple[float, int]] = {}
    agrees: dict[str, bool] = {}
    notes: dict[str, list[str]] = {op: [] for op in OPS}

    def ints(c: Any) -> list[int]:
        return [int(v) for v in ctx.to_ints(c).reshape(-1)]

    def ours(
        op: str,
        fn: Callable[[], object] = lambda: None,
        setup: Callable[[], Callable[[], object]] | None = None,
    ) -> None:
        # One untimed warm-up call (plans and packed forms get cached), then the samples.
        warm, _ = _timed(setup() if setup else fn)
        if warm > OURS_BUDGET:
            seconds[op] = (warm, 1)
        else:
            seconds[op] = _median(fn, samples, OURS_BUDGET, setup=setup)

    # -- the fast path ------------------------------------------------------------------
    ours("enc", lambda: ctx.enc(sk, M, rng))
    c = ctx.enc(sk, M, rng)
    ours("dec", lambda: ctx.dec(sk, c))
    ref_c_dec = ref.dec(sk_ref, ints(c))
    agrees["enc"] = agrees["dec"] = int(ctx.dec(sk, c)) == M and ref_c_dec == M
    ours("enc2", lambda: ctx.enc2(sk, M1, rng))
    mat = ctx.enc2(sk, M1, rng)
    c2 = ctx.enc(sk, M2, rng)
    prod = ctx.mult(ctx.prepare_multiplier(mat), c2)  # packs mat once
    ok_prod = int(ctx.dec(sk, prod)) == M1 * M2 and ref.dec(sk_ref, ints(prod)) == M1 * M2
    agrees["enc2"] = agrees["mult"] = agrees["mult_cold"] = ok_prod
    ours("mult", lambda: ctx.mult(mat, c2))
    # A new Enc2Ciphertext object has no cached packed form: the edge's first use of it.
    ours("mult_cold", setup=lambda: lambda: ctx.mult(Enc2Ciphertext(ps, mat.data), c2))
    block_bytes = int(mat.data.nbytes)
    mat = prod = None  # free the matrix and its packed form before the pool fills
    gc.collect()
    k_pool = max(1, min(samples, POOL_MEMORY // max(1, block_bytes)))
    fresh_s = seconds["enc2"][0]
    with ZeroPool(ctx, sk, capacity=k_pool, rng=rng.spawn("pool"), batch=1) as pool:
        pool.wait_filled(k_pool, timeout=30.0 + 4 * k_pool * fresh_s)
        pool.close()  # time the takes alone: the filler must not compete for the CPU
        times = []
        for i in range(k_pool):
            t, pooled = _timed(lambda: ctx.enc2(sk, M1, pool=pool))
            times.append(t)
            if i == 0:
                ok = int(ctx.dec(sk, ctx.mult(pooled, c2))) == M1 * M2  # type: ignore[arg-type]
                agrees["enc2_pooled"] = agrees["add_mR"] = ok
            del pooled
        seconds["enc2_pooled"] = (statistics.median(times), len(times))
        if pool.misses:
            notes["enc2_pooled"].append(f"{pool.misses} of {k_pool} pooled Enc2 missed the pool")
    block = ctx.enc_zero_block(sk, 1, rng)
    m_arr = np.array([M1], dtype=np.int64)

    def fresh_block() -> Callable[[], object]:
        o = block.copy()
        return lambda: ctx._add_mr(o, m_arr)

    seconds["add_mR"] = _median(lambda: None, samples, OURS_BUDGET, setup=fresh_block)
    block = None
    gc.collect()

    # -- the pure-Python reference ------------------------------------------------------
    slow: dict[str, _Slow] = {}
    slow["enc"], c_ref = _slow_time(
        "enc", n, lambda: ref.enc(sk_ref, M), ref_pred, deadline, samples
    )
    if c_ref is not None:
        slow["dec"], _ = _slow_time(
            "dec", n, lambda: ref.dec(sk_ref, c_ref), ref_pred, deadline, samples
        )
        mine = ctx.ciphertext_from_ints([c_ref])
        agrees["enc"] = agrees["enc"] and int(ctx.dec(sk, mine)[0]) == M
        agrees["dec"] = agrees["enc"]
    slow["enc2"], m_ref = _slow_time(
        "enc2", n, lambda: ref.enc2(sk_ref, M1), ref_pred, deadline, samples
    )
    if m_ref is not None:
        c2_ref = ints(c2)
        slow["mult"], p_ref = _slow_time(
            "mult", n, lambda: ref.mult(m_ref, c2_ref), ref_pred, deadline, samples
        )
        # Python ints keep no per-ciphertext state: a first ×_C costs what any ×_C costs.
        slow["mult_cold"] = slow["mult"]
        if p_ref is not None:
            # the reference's product of its Enc2 and the fast path's Enc decrypts here too
            cross = int(ctx.dec(sk, ctx.ciphertext_from_ints([p_ref]))[0]) == M1 * M2
            for op in ("enc2", "mult", "mult_cold"):
                agrees[op] = agrees[op] and cross
        # Pooled: O precomputed (its entries do not change the cost), copy it, add m·R.
        slow["enc2_pooled"], _ = _slow_time(
            "enc2_pooled", n, lambda: _ref_pooled(ps, m_ref, M1), ref_pred, deadline, samples
        )
        slow["add_mR"], _ = _slow_time(
            "add_mR",
            n,
            lambda: None,
            ref_pred,
            deadline,
            samples,
            setup=lambda: _ref_add_setup(ps, m_ref, M1),
        )
        m_ref = None
    gc.collect()

    # -- eclib ----------------------------------------------------------------------------
    ec: dict[str, _Slow] = {}
    if eclib is not None:
        ec = _bench_eclib(eclib, ps, ec_pred, deadline, samples, progress)

    rows = []
    for op in OPS:
        s = seconds.get(op)
        r = slow.get(op, _Slow(note="reference: not run (its input was skipped)"))
        e = ec.get(op)
        note = "; ".join(
            [*notes[op], *([r.note] if r.note else []), *([e.note] if e and e.note else [])]
        )
        row = Row(
            op=op,
            N=n,
            preset=ps.name,
            ring=ring,
            seconds_median=s[0] if s else None,
            samples=s[1] if s else 0,
            reference_seconds_median=r.seconds,
            reference_samples=r.samples,
            ratio=(r.seconds / s[0]) if (s and r.seconds is not None and s[0] > 0) else None,
            eclib_seconds_median=e.seconds if e else None,
            agrees=agrees.get(op),
            note=note,
        )
        progress.row(row)
        rows.append(row)
    return rows


def _ref_pooled(ps: Any, o: list[list[int]], m: int) -> list[list[int]]:
    """Enc2 from a precomputed O on Python ints: copy O, add m·B^i at the entries of R."""
    from protocol.crypto.reference import cmod

    q, n1, base = ps.q, ps.n + 1, ps.base
    rows = [row[:] for row in o]
    for r in range(ps.rows):
        i, j = divmod(r, n1)
        rows[r][j] = cmod(rows[r][j] + m * base**i, q)
    return rows


def _ref_add_setup(ps: Any, o: list[list[int]], m: int) -> Callable[[], object]:
    """A copy of O (untimed) and the m·R additions on it (timed)."""
    from protocol.crypto.reference import cmod

    q, n1, base = ps.q, ps.n + 1, ps.base
    rows = [row[:] for row in o]

    def add() -> object:
        for r in range(ps.rows):
            i, j = divmod(r, n1)
            rows[r][j] = cmod(rows[r][j] + m * base**i, q)
        return rows

    return add


def _bench_eclib(
    eclib: tuple[Any, Any],
    ps: Any,
    pred: _Predictor,
    deadline: float,
    samples: int,
    progress: _Progress,
) -> dict[str, _Slow]:
    """eclib's Regev Enc/Dec, GSW encryption and GSW×Regev product at this N and q."""
    import secrets

    import numpy as np

    regev, gsw = eclib
    n, q = ps.n, ps.q
    out: dict[str, _Slow] = {}
    why = pred.skip("keygen", n, deadline)
    if why:
        return {op: _Slow(note=f"eclib {why}") for op in ("enc", "dec", "enc2", "mult")}
    try:
        with _deadline(deadline):
            t_key, (params, pk, esk) = _timed(lambda: regev.keygen(n, ps.p, q, ECLIB_SIGMA))
    except _Deadline:
        pred.record("keygen", n, deadline * 1.01)
        return {op: _Slow(note="eclib keygen cut at the deadline") for op in ("enc", "dec")}
    pred.record("keygen", n, t_key)
    params.l = math.ceil(math.log2(q))
    params.N = (n + 1) * params.l
    out["enc"], ce = _slow_time(
        "enc", n, lambda: regev.encrypt(params, pk, M), pred, deadline, samples
    )
    if ce is not None:
        out["dec"], _ = _slow_time(
            "dec", n, lambda: regev.decrypt(params, esk, ce), pred, deadline, samples
        )
    out["enc2"], cg = _slow_time(
        "enc2", n, lambda: gsw.encrypt(params, pk, M1), pred, deadline, samples
    )
    if ce is not None:
        if cg is None:
            # The product's cost does not depend on the entries: time it on a uniformly random
            # GSW-shaped matrix where eclib's own GSW encryption is out of reach.
            cg = np.array(
                [[secrets.randbelow(q) for _ in range(params.N)] for _ in range(n + 1)],
                dtype=object,
            )
        out["mult"], _ = _slow_time(
            "mult", n, lambda: gsw.mult(params, cg, ce), pred, deadline, samples
        )
        if out["enc2"].seconds is None:
            out["mult"].note = "eclib mult on a random GSW-shaped matrix"
        out["mult_cold"] = out["mult"]  # eclib caches nothing either
    for s in out.values():
        if s.note and not s.note.startswith("eclib"):
            s.note = f"eclib {s.note}"
    progress.say(f"eclib N={n}: keygen {t_key:.2f} s")
    return out


def _table(rows: list[Row], env: dict[str, str]) -> str:
    """The rows as a fixed-width table."""
    head = ("preset", "N", "op", "ours", "reference", "× faster", "eclib", "agrees")
    lines = [head]
    for r in rows:
        lines.append(
            (
                r.preset,
                str(r.N),
                r.op,
                _ms(r.seconds_median),
                _ms(r.reference_seconds_median),
                f"{r.ratio:.1f}" if r.ratio is not None else "—",
                _ms(r.eclib_seconds_median),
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


def _environment() -> dict[str, str]:
    import os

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
    import os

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
    eclib = None if args.no_eclib or not families else _load_eclib()
    from heform.bench import _ring

    ring_presets = _ring_presets()
    progress = _Progress(
        len(families) * len(ns) * len(OPS) + (len(ring_presets) * len(_ring.OPS) if ring else 0)
    )
    if eclib is None and not args.no_eclib and families:
        progress.say("eclib is not installed: its column stays empty")
    if late:
        progress.say(late)
    rows: list[Row] = []
    for family in families:
        ref_pred, ec_pred = _Predictor(REF_GROWTH), _Predictor(ECLIB_GROWTH)
        for n in sorted(ns):
            rows += _bench_family_n(
                family, n, max(1, samples), deadline, ref_pred, ec_pred, eclib, progress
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
        print(_table(rows, _environment()))
        if figures:
            print()
            print(_ring.figures_table(figures))
    return 0 if all(r.agrees is not False for r in rows) else 1


def _ring_presets() -> tuple[str, ...]:
    """The family's presets, measured side by side."""
    from protocol.crypto.rlwe.params import RING_PRESETS

    return tuple(RING_PRESETS)

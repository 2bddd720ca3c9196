"""The paper's Fig. "run-time of Enc, Enc2, Dec and Mult on one integer against N".

Three implementations of the same four operations on one integer:

* this project's :class:`protocol.crypto.lwe.Context` (vectorised, limbs through BLAS);
* the pure-Python integers of :class:`protocol.crypto.reference.Reference` (the paper's style);
* eclib (PyPI ``eclib``, Teranishi) where installed: public-key Regev for Enc/Dec, GSW for
  Enc2 and GSW × Regev for ×_C, with ``eclib.regev``/``eclib.gsw`` imported directly (its
  ``gsw_lwe`` imports its siblings as top-level modules). eclib's own design differs: a
  public-key scheme (m = 2N⌈log2 q⌉ samples) and a base-2 gadget, on the same N, q and p.

N = 10 (``paper``), 30…120 (``paper-N``, q ≈ 10^24–10^25) and 256…1024 (``fast@N``, q = 2^96,
base 2^16). Each point is up to ``samples`` calls, fewer where a per-point time budget runs
out; a call predicted (from the previous N and the operation's cost model) to take longer than
``skip_call_s`` is skipped.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import math
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np

from heform.reproduce.common import Progress, load_average, pyplot, quiet, write_csv, write_json

__all__ = ["OPS", "TimingConfig", "run_timing"]

OPS: Final[tuple[str, ...]] = ("Enc", "Enc2", "Dec", "Mult")
IMPLS: Final[tuple[str, ...]] = ("project", "python", "eclib")
IMPL_LABELS: Final[dict[str, str]] = {
    "project": "this project (Context)",
    "python": "pure-Python ints (Reference)",
    "eclib": "eclib (Regev/GSW, public key, base 2)",
}
MESSAGE: Final[int] = 12345
MULTIPLIER: Final[int] = 678
ECLIB_SIGMA: Final[float] = 3.2
# Cost exponents (a, b) with cost ∝ N^a · l^b (l: digits of q in the gadget base), per op;
# used only to predict whether the next N's call would exceed the skip threshold.
COST_MODEL: Final[dict[str, dict[str, tuple[float, float]]]] = {
    "project": {"keygen": (2, 1), "Enc": (1, 0), "Enc2": (2, 1), "Dec": (1, 0), "Mult": (2, 1)},
    "python": {"keygen": (2, 1), "Enc": (1, 0), "Enc2": (2, 1), "Dec": (1, 0), "Mult": (2, 1)},
    "eclib": {"keygen": (2, 1), "Enc": (2, 1), "Enc2": (3, 2), "Dec": (1, 0), "Mult": (2, 1)},
}


@dataclass(frozen=True)
class TimingConfig:
    """Key lengths, samples per point, budgets."""

    paper_ns: tuple[int, ...] = (10, 30, 60, 90, 120)
    fast_ns: tuple[int, ...] = (256, 512, 1024)
    samples: int = 50
    budget_s: float = 15.0
    min_samples: int = 3
    skip_call_s: float = 30.0
    seed: int = 0
    eclib: bool = True
    quick: bool = False

    @property
    def ns(self) -> tuple[int, ...]:
        """All key lengths in order."""
        return self.paper_ns + self.fast_ns


def quick_timing(samples: int | None = None, seed: int = 0) -> TimingConfig:
    """CI-sized: four key lengths, a few samples, short budgets."""
    return TimingConfig(
        paper_ns=(10, 30, 120),
        fast_ns=(256,),
        samples=samples or 5,
        budget_s=1.5,
        min_samples=1,
        skip_call_s=2.0,
        seed=seed,
        quick=True,
    )


def preset_for(n: int) -> str:
    """paper (N = 10), paper-N for 30…120, fast@N beyond."""
    if n == 10:
        return "paper"
    return f"paper-N{n}" if n <= 120 else f"fast@N{n}"


@dataclass
class PointResult:
    """One (implementation, operation, N)."""

    impl: str
    op: str
    n: int
    preset: str
    seconds: list[float] = field(default_factory=list)
    skipped: str | None = None

    def stats(self) -> dict[str, Any]:
        """Median, 2.5/97.5 percentiles, mean, count."""
        if not self.seconds:
            return {"samples": 0, "skipped": self.skipped}
        x = np.asarray(self.seconds)
        return {
            "samples": len(x),
            "median_s": float(np.median(x)),
            "p2_5_s": float(np.percentile(x, 2.5)),
            "p97_5_s": float(np.percentile(x, 97.5)),
            "mean_s": float(x.mean()),
            "skipped": None,
        }


Ops = dict[str, Callable[[], object]]
Built = tuple[Ops, float]  # the operations and the seconds key generation took


def _project_ops(n: int, seed: int) -> Built:
    """This project's four operations at N, keys and operands made outside the timed calls."""
    from protocol.crypto.params import get_preset
    from protocol.crypto.rng import CryptoRng
    from protocol.crypto.secret import SecretContext

    ctx = SecretContext(get_preset(preset_for(n)))
    rng = CryptoRng.from_seed(seed)
    t0 = time.perf_counter()
    sk = ctx.keygen(rng)
    keygen = time.perf_counter() - t0
    c = ctx.enc(sk, MESSAGE, rng)
    m = ctx.enc2(sk, MULTIPLIER, rng)
    assert int(ctx.dec(sk, ctx.mult(m, c))) == MESSAGE * MULTIPLIER
    return {
        "Enc": lambda: ctx.enc(sk, MESSAGE, rng),
        "Enc2": lambda: ctx.enc2(sk, MULTIPLIER, rng),
        "Dec": lambda: ctx.dec(sk, c),
        "Mult": lambda: ctx.mult(m, c),
    }, keygen


def _python_ops(n: int, seed: int) -> Built:
    """The pure-Python reference's four operations at N."""
    from protocol.crypto.params import get_preset
    from protocol.crypto.reference import Reference

    ref = Reference(get_preset(preset_for(n)), random.Random(seed))
    t0 = time.perf_counter()
    sk = ref.keygen()
    keygen = time.perf_counter() - t0
    c = ref.enc(sk, MESSAGE)
    m = ref.enc2(sk, MULTIPLIER)
    assert ref.dec(sk, ref.mult(m, c)) == MESSAGE * MULTIPLIER
    return {
        "Enc": lambda: ref.enc(sk, MESSAGE),
        "Enc2": lambda: ref.enc2(sk, MULTIPLIER),
        "Dec": lambda: ref.dec(sk, c),
        "Mult": lambda: ref.mult(m, c),
    }, keygen


def eclib_version() -> str | None:
    """Installed eclib version, or None when it is not importable."""
    try:
        importlib.import_module("eclib.regev")
        importlib.import_module("eclib.gsw")
    except Exception:  # any import failure means "not available"
        return None
    try:
        return importlib.metadata.version("eclib")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _eclib_ops(n: int, seed: int, with_gsw: bool) -> Built:
    """eclib's Regev/GSW at the same N, q, p; the GSW operand is random when GSW Enc is skipped."""
    regev = importlib.import_module("eclib.regev")
    gsw = importlib.import_module("eclib.gsw")
    from protocol.crypto.params import get_preset

    ps = get_preset(preset_for(n))
    np.random.seed(seed)  # eclib draws its key error from numpy's global generator
    t0 = time.perf_counter()
    params, pk, sk = regev.keygen(n, ps.p, ps.q, ECLIB_SIGMA)
    keygen = time.perf_counter() - t0
    # What eclib.gsw_lwe.keygen adds to the Regev parameters for GSW.
    params.l = math.ceil(math.log2(ps.q))
    params.N = (n + 1) * params.l
    c = regev.encrypt(params, pk, MESSAGE)
    if with_gsw:
        big = gsw.encrypt(params, pk, MULTIPLIER)
    else:
        # ×_C costs the same on any matrix of the GSW shape (Python-int products either way).
        r = random.Random(seed)
        big = np.array(
            [[r.randrange(ps.q) for _ in range(params.N)] for _ in range(n + 1)], dtype=object
        )
    ops: Ops = {
        "Enc": lambda: regev.encrypt(params, pk, MESSAGE),
        "Dec": lambda: regev.decrypt(params, sk, c),
        "Mult": lambda: gsw.mult(params, big, c),
    }
    if with_gsw:
        ops["Enc2"] = lambda: gsw.encrypt(params, pk, MULTIPLIER)
    return ops, keygen


def _digits(n: int, impl: str) -> int:
    """Gadget length l of the preset at N (eclib: base 2)."""
    from protocol.crypto.params import get_preset

    ps = get_preset(preset_for(n))
    return math.ceil(math.log2(ps.q)) if impl == "eclib" else ps.n_digits


def _predict(impl: str, op: str, prev: tuple[int, float] | None, n: int) -> float:
    """Predicted seconds of one call at N from the previous measured N (0 if unknown)."""
    if prev is None:
        return 0.0
    a, b = COST_MODEL[impl][op]
    n0, s0 = prev
    return s0 * (n / n0) ** a * (_digits(n, impl) / _digits(n0, impl)) ** b


def _sample(fn: Callable[[], object], cfg: TimingConfig) -> list[float]:
    """Up to cfg.samples timed calls, fewer once the point's budget is spent."""
    out: list[float] = []
    started = time.perf_counter()
    while len(out) < cfg.samples:
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
        spent = time.perf_counter() - started
        if out[-1] > cfg.skip_call_s or (spent > cfg.budget_s and len(out) >= cfg.min_samples):
            break
    return out


def _run_impl(
    impl: str, cfg: TimingConfig, bar: Progress
) -> tuple[list[PointResult], dict[int, float]]:
    """Every N and op of one implementation; skip what would take too long."""
    results: list[PointResult] = []
    keygen: dict[int, float] = {}
    last: dict[str, tuple[int, float]] = {}
    for n in cfg.ns:
        pred = {op: _predict(impl, op, last.get(op), n) for op in (*OPS, "keygen")}
        if pred["keygen"] > cfg.skip_call_s or (impl == "eclib" and pred["Enc"] > cfg.skip_call_s):
            for op in OPS:
                results.append(
                    PointResult(
                        impl,
                        op,
                        n,
                        preset_for(n),
                        skipped=f"key generation predicted {pred['keygen']:.0f} s",
                    )
                )
            bar.advance(len(OPS), f"{impl} N={n} skipped")
            continue
        if impl == "project":
            ops, keygen[n] = _project_ops(n, cfg.seed)
        elif impl == "python":
            ops, keygen[n] = _python_ops(n, cfg.seed)
        else:
            ops, keygen[n] = _eclib_ops(n, cfg.seed, with_gsw=pred["Enc2"] <= cfg.skip_call_s)
        last["keygen"] = (n, keygen[n])
        for op in OPS:
            pr = PointResult(impl, op, n, preset_for(n))
            if op not in ops or pred[op] > cfg.skip_call_s:
                pr.skipped = f"one call predicted {pred[op]:.0f} s > {cfg.skip_call_s:g} s"
            else:
                pr.seconds = _sample(ops[op], cfg)
                last[op] = (n, float(np.median(pr.seconds)))
            results.append(pr)
            bar.advance(1, f"{impl} {op} N={n}")
    return results, keygen


def run_timing(cfg: TimingConfig, out_dir: Path) -> dict[str, Any]:
    """Time everything, write timing.{png,csv,json}."""
    quiet()
    version = eclib_version() if cfg.eclib else None
    impls = [i for i in IMPLS if i != "eclib" or version is not None]
    bar = Progress(len(impls) * len(cfg.ns) * len(OPS), "timing")
    load_before = load_average()
    results: list[PointResult] = []
    keygens: dict[str, dict[int, float]] = {}
    for impl in impls:
        r, kg = _run_impl(impl, cfg, bar)
        results += r
        keygens[impl] = kg
    bar.close()
    table: dict[str, Any] = {}
    for r in results:
        table.setdefault(r.impl, {}).setdefault(r.op, {})[f"N{r.n}"] = {
            "preset": r.preset,
            **r.stats(),
        }
    speedups = _speedups(results)
    summary = {
        "figure": "timing",
        "quick": cfg.quick,
        "ns": list(cfg.ns),
        "presets": {f"N{n}": preset_for(n) for n in cfg.ns},
        "samples_per_point_max": cfg.samples,
        "budget_per_point_s": cfg.budget_s,
        "skip_call_s": cfg.skip_call_s,
        "intervals": "median and 2.5–97.5 percentiles of the samples",
        "eclib": {
            "version": version,
            "included": version is not None,
            "note": None if version else "eclib not installed: skipped",
        },
        "keygen_s": keygens,
        "results": table,
        "speedup_project_vs_python_median": speedups,
        "load_average": {"start": load_before, "end": load_average()},
    }
    write_csv(
        out_dir / "timing.csv",
        [
            "implementation",
            "op",
            "N",
            "preset",
            "samples",
            "median_s",
            "p2_5_s",
            "p97_5_s",
            "mean_s",
            "skipped",
        ],
        [
            [
                r.impl,
                r.op,
                r.n,
                r.preset,
                *(
                    r.stats().get(k)
                    for k in ("samples", "median_s", "p2_5_s", "p97_5_s", "mean_s", "skipped")
                ),
            ]
            for r in results
        ],
    )
    write_csv(
        out_dir / "timing_samples.csv",
        ["implementation", "op", "N", "seconds"],
        [[r.impl, r.op, r.n, s] for r in results for s in r.seconds],
    )
    _plot(out_dir / "timing.png", results, impls, cfg, version)
    write_json(out_dir / "timing.json", summary)
    return summary


def _speedups(results: list[PointResult]) -> dict[str, dict[str, float]]:
    """median(python) / median(project) per op and N where both were measured."""
    med = {(r.impl, r.op, r.n): float(np.median(r.seconds)) for r in results if r.seconds}
    out: dict[str, dict[str, float]] = {}
    for (impl, op, n), v in med.items():
        if impl == "project" and ("python", op, n) in med:
            out.setdefault(op, {})[f"N{n}"] = med[("python", op, n)] / v
    return out


def _plot(
    path: Path, results: list[PointResult], impls: list[str], cfg: TimingConfig, version: str | None
) -> None:
    """2×2: one panel per operation, median and 2.5–97.5 % per implementation against N."""
    plt = pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(12, 9))
    style = {"project": ("C0", "o"), "python": ("C3", "s"), "eclib": ("C2", "^")}
    for ax, op in zip(axes.flat, OPS, strict=True):
        for impl in impls:
            pts = [r for r in results if r.impl == impl and r.op == op and r.seconds]
            if not pts:
                continue
            n = np.array([r.n for r in pts], dtype=float)
            med = np.array([np.median(r.seconds) for r in pts])
            lo = np.array([np.percentile(r.seconds, 2.5) for r in pts])
            hi = np.array([np.percentile(r.seconds, 97.5) for r in pts])
            c, m = style[impl]
            label = IMPL_LABELS[impl] + (f" {version}" if impl == "eclib" and version else "")
            ax.errorbar(
                n, med, yerr=[med - lo, hi - med], color=c, marker=m, capsize=3, label=label
            )
            skipped = [r.n for r in results if r.impl == impl and r.op == op and r.skipped]
            if skipped:
                ax.plot(skipped, [ax.get_ylim()[1]] * len(skipped), color=c, marker="x", ls="none")
        ax.axvline(180, color="0.5", ls=":", lw=0.8)
        ax.axhline(0.1, color="0.7", ls="--", lw=0.8)
        ax.text(
            0.02,
            0.97,
            "paper-N: q ≈ 10^24–10^25, base 10 | fast: q = 2^96, base 2^16\n"
            "dashed: Ts = 0.1 s; ×: skipped (one call > threshold)",
            transform=ax.transAxes,
            fontsize=6.5,
            va="top",
        )
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("key length N")
        ax.set_ylabel("seconds per call (median, 2.5–97.5 %)")
        ax.set_title(f"{op}" + (" (×_C)" if op == "Mult" else ""), fontsize=10)
        ax.legend(fontsize=7, loc="best")
    fig.suptitle(
        f"Run time of one operation on one integer against N (up to {cfg.samples} "
        "samples per point)",
        fontsize=11,
    )
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)

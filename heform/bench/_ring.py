"""The Ring-LWE/RGSW family in `heform bench crypto --family rlwe` (protocol.crypto.rlwe).

Per preset of the family it times, on one integer:

* ``ntt`` / ``intt``: one negacyclic transform at the preset's n, one prime;
* ``enc`` (seeded RLWE) and ``dec``;
* ``rgsw_zero``: one RGSW of zero Z (the pool's offline work), also stated as the fraction of
  one core an agent needs at 10 Hz for its per-step RGSWs (3 per incident edge: z̄_x, z̄_y, z̃̄);
* ``enc2``: a fresh RGSW (Z on the spot); ``enc2_pooled``: Z + m·G with Z from a filled pool;
* ``extprod``: RGSW ×_C RLWE at the preset's (n, Q, B, d); ``chain``: the law's deepest chain
  (three external products).

Beside each, in the same run, the Python-int reference (Kronecker-substitution products) where
one call stays below the deadline. Every timed call is measured in wall time (the Row's
median) and in the thread's CPU time (the note): on a shared host the CPU time is what the code
costs, the wall time what the host gave it.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any, Final

#: per-step RGSWs of an agent per incident edge (Enc2 of z̄_x, z̄_y and z̃̄)
RGSW_PER_EDGE: Final = 3
RATE_HZ: Final = 10.0
EDGES: Final = (1, 2, 4)
OPS: Final = (
    "ntt",
    "intt",
    "enc",
    "dec",
    "rgsw_zero",
    "enc2",
    "enc2_pooled",
    "extprod",
    "chain",
)
#: the reference's external product (Kronecker products on Python ints) runs up to this n;
#: at n = 8192 one call takes ≈ 25 s
REFERENCE_MAX_N: Final = 4096
#: messages: Enc/Dec of M, RGSW(M1) ×_C RLWE(M2), and the chain's multipliers
M: Final = 3
M1: Final = 5
M2: Final = -7
CHAIN: Final = (999, -9999, 10)


def _time(fn: Callable[[], object], samples: int, budget: float) -> tuple[float, float, int]:
    """(median wall s, median CPU s, samples) after one untimed warm-up call."""
    fn()
    walls, cpus = [], []
    while len(walls) < samples and (not walls or sum(walls) < budget):
        w0, c0 = time.perf_counter(), time.thread_time()
        fn()
        cpus.append(time.thread_time() - c0)
        walls.append(time.perf_counter() - w0)
    return statistics.median(walls), statistics.median(cpus), len(walls)


def _one(
    name: str, samples: int, budget: float, row_type: Any, progress: Any
) -> tuple[list[Any], dict[str, Any]]:
    """Every op of one preset."""
    import numpy as np

    from protocol.crypto.rlwe import evaluator as ev
    from protocol.crypto.rlwe import keys, ntt, wire
    from protocol.crypto.rlwe.params import get_ring_preset
    from protocol.crypto.rlwe.reference import RingReference
    from protocol.crypto.rlwe.rns import RnsContext
    from protocol.crypto.rng import CryptoRng

    rows: list[Any] = []
    ps = get_ring_preset(name)
    ctx = RnsContext.of(ps)
    rng = CryptoRng()
    sk = keys.keygen(ps, rng)
    ref = RingReference.of(ps, fast_mul=True)
    s_ref = [int(v) for v in sk.s]
    timed: dict[str, tuple[float, float, int]] = {}
    agrees: dict[str, bool] = {}
    ref_s: dict[str, float | None] = {}
    notes: dict[str, str] = {}

    one = ntt.tables(ps.primes[:1], ps.n)
    poly = np.ascontiguousarray(
        (rng.uniform_below(ps.primes[0], ps.n).astype(np.uint64)).reshape(1, 1, ps.n)
    )
    orig = poly.copy()
    timed["ntt"] = _time(lambda: ntt.forward(poly, one), samples * 20, budget)
    timed["intt"] = _time(lambda: ntt.inverse(poly, one), samples * 20, budget)
    check = orig.copy()
    ntt.forward(check, one)
    agrees["ntt"] = [int(v) for v in check[0, 0]] == ntt.ntt_py(
        [int(v) for v in orig[0, 0]], ps.primes[0]
    )
    ntt.inverse(check, one)
    agrees["intt"] = bool(np.array_equal(check, orig))

    timed["enc"] = _time(lambda: keys.enc(sk, M, rng), samples, budget)
    c = keys.enc(sk, M, rng)
    timed["dec"] = _time(lambda: keys.dec(sk, c), samples, budget)
    c_ref = (ctx.to_ints(c.data[0]), ctx.to_ints(c.data[1]))
    t0 = time.perf_counter()
    ref_dec = ref.dec(s_ref, c_ref)[0]
    ref_s["dec"] = time.perf_counter() - t0
    agrees["enc"] = agrees["dec"] = keys.dec(sk, c) == M == ref_dec

    timed["rgsw_zero"] = _time(lambda: keys.rgsw_zero(sk, rng), samples, budget)
    timed["enc2"] = _time(lambda: keys.enc2(sk, M1, rng), samples, budget)
    g = keys.enc2(sk, M1, rng)
    c2 = keys.enc(sk, M2, rng)
    timed["extprod"] = _time(lambda: ev.external_product(g, c2), samples, budget)
    prod = ev.external_product(g, c2)
    ok = keys.dec(sk, prod) == M1 * M2
    # the reference's external product on the same inputs, bit for bit
    if ps.n <= REFERENCE_MAX_N:
        rows_ref = [(ctx.to_ints(r[0]), ctx.to_ints(r[1])) for r in ctx.intt(g.data)]
        c2_ref = (ctx.to_ints(c2.data[0]), ctx.to_ints(c2.data[1]))
        t0 = time.perf_counter()
        want = ref.external_product(rows_ref, c2_ref)
        ref_s["extprod"] = time.perf_counter() - t0
        ok = ok and want == (ctx.to_ints(prod.data[0]), ctx.to_ints(prod.data[1]))
    else:
        notes["extprod"] = f"reference skipped above n = {REFERENCE_MAX_N}"
    agrees["extprod"] = agrees["enc2"] = ok
    agrees["rgsw_zero"] = agrees["enc2"]
    gs = [keys.enc2(sk, m, rng) for m in CHAIN]
    timed["chain"] = _time(lambda: ev.chain(gs, c2), samples, budget)
    agrees["chain"] = keys.dec(sk, ev.chain(gs, c2)) == M2 * CHAIN[0] * CHAIN[1] * CHAIN[2]

    k_pool = max(3, samples)
    with keys.RgswPool(sk, capacity=k_pool, rng=rng.spawn("pool")) as pool:
        pool.wait_filled(k_pool, timeout=30 + 10 * k_pool * timed["rgsw_zero"][0])
        pool.close()  # time the takes alone
        walls, cpus = [], []
        pooled = None
        for _ in range(k_pool):
            w0, c0 = time.perf_counter(), time.thread_time()
            pooled = keys.enc2(sk, M1, pool=pool)
            cpus.append(time.thread_time() - c0)
            walls.append(time.perf_counter() - w0)
        timed["enc2_pooled"] = (statistics.median(walls), statistics.median(cpus), k_pool)
        assert pooled is not None
        agrees["enc2_pooled"] = keys.dec(sk, ev.external_product(pooled, c2)) == M1 * M2
        if pool.misses:
            notes["enc2_pooled"] = f"{pool.misses} of {k_pool} missed the pool"

    z_cpu = timed["rgsw_zero"][1]
    per_edge = RGSW_PER_EDGE * RATE_HZ * z_cpu
    core = ", ".join(f"{e} edge{'s' if e > 1 else ''}: {100 * e * per_edge:.1f} %" for e in EDGES)
    notes["rgsw_zero"] = f"one core at {RATE_HZ:g} Hz, 3 RGSW per edge: {core}"
    sizes = wire.sizes(ps)
    notes["enc"] = f"RLWE {sizes['rlwe']} B, seeded {sizes['rlwe_seeded']} B"
    notes["enc2"] = f"RGSW {sizes['rgsw']} B, seeded {sizes['rgsw_seeded']} B"
    for op in OPS:
        wall, cpu, k = timed[op]
        r_s = ref_s.get(op)
        extra = notes.get(op, "")
        rows.append(
            row_type(
                op=op,
                N=ps.n,
                preset=ps.name,
                ring="RNS-NTT",
                seconds_median=wall,
                samples=k,
                reference_seconds_median=r_s,
                reference_samples=1 if r_s is not None else 0,
                ratio=(r_s / wall) if r_s is not None and wall > 0 else None,
                eclib_seconds_median=None,
                agrees=agrees.get(op),
                note="; ".join(x for x in (f"cpu {cpu * 1e3:.4f} ms", extra) if x),
            )
        )
        progress.row(rows[-1])
    figure = {
        "preset": ps.name,
        "n": ps.n,
        "log2_Q": round(ps.log2_q, 2),
        "base_bits": ps.base_bits,
        "digits": ps.digits,
        "cpu_ms": {op: round(timed[op][1] * 1e3, 4) for op in OPS},
        "wall_ms": {op: round(timed[op][0] * 1e3, 4) for op in OPS},
        "rgsw_zero_core_fraction_per_edge_10hz": round(per_edge, 4),
        "wire_bytes": sizes,
    }
    return rows, figure


def bench_ring(
    names: tuple[str, ...],
    samples: int,
    budget: float,
    row_type: Any,
    progress: Any,
) -> tuple[list[Any], list[dict[str, Any]]]:
    """Rows (``row_type``: heform.bench.crypto.Row) and one figures dict per preset."""
    rows: list[Any] = []
    figures: list[dict[str, Any]] = []
    for name in names:
        got, fig = _one(name, samples, budget, row_type, progress)
        rows += got
        figures.append(fig)
    return rows, figures


def figures_table(figures: list[dict[str, Any]]) -> str:
    """The family's figures side by side: CPU and wall medians, the core fraction, sizes."""
    if not figures:
        return ""
    names = [f["preset"] for f in figures]
    lines = [("figure", *names)]
    for op in OPS:
        lines.append(
            (
                f"{op} ms (cpu / wall)",
                *(f"{f['cpu_ms'][op]:.3f} / {f['wall_ms'][op]:.3f}" for f in figures),
            )
        )
    lines.append(
        (
            "RGSW-of-zero, % core/edge @10 Hz",
            *(f"{100 * f['rgsw_zero_core_fraction_per_edge_10hz']:.1f}" for f in figures),
        )
    )
    for key in ("rlwe", "rlwe_seeded", "rgsw", "rgsw_seeded"):
        lines.append((f"{key} bytes", *(str(f["wire_bytes"][key]) for f in figures)))
    widths = [max(len(line[i]) for line in lines) for i in range(len(lines[0]))]
    out = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in
                     enumerate(zip(line, widths, strict=True))) for line in lines]  # fmt: skip
    return "\n".join(["Ring-LWE/RGSW family:", *out])

"""The LWE presets' rows of ``heform bench crypto``: every op of one preset at one key length.

Each op is timed on the fast path (:class:`~protocol.crypto.secret.SecretContext`) and, in the
same run, on the pure-Python reference (:class:`~protocol.crypto.reference.Reference`) and on
eclib; each row records whether the fast path's decryptions agree with the plaintext and with
the reference's. Only ``run`` imports this module: numpy must load after the BLAS thread count.
"""

from __future__ import annotations

import gc
import statistics
from collections.abc import Callable
from types import ModuleType
from typing import Final

import numpy as np

from heform.bench._eclib import bench_eclib
from heform.bench._rows import M1, M2, OPS, M, Progress, Row
from heform.bench._timing import OURS_BUDGET, Predictor, Setup, Slow, median_time, slow_time, timed
from protocol.crypto.lwe import Ciphertext, Enc2Ciphertext
from protocol.crypto.params import ParamSet, get_preset
from protocol.crypto.pool import ZeroPool
from protocol.crypto.reference import Reference, cmod
from protocol.crypto.rng import CryptoRng
from protocol.crypto.secret import SecretContext

#: bytes of precomputed Enc2 blocks a pooled measurement may hold at once
POOL_MEMORY: Final = 1_500_000_000


class PresetBench:
    """One preset's keys and the timings and agreements measured on it so far."""

    def __init__(self, ps: ParamSet, n: int, samples: int) -> None:
        self.ps = ps
        self.n = n
        self.samples = samples
        self.ctx = SecretContext(ps)
        self.rng = CryptoRng()
        self.sk = self.ctx.keygen(self.rng)
        self.ref = Reference(ps)
        self.sk_ref = [cmod(v, ps.q) for v in self.sk.ints(self.ctx.ring)]
        self.seconds: dict[str, tuple[float, int]] = {}
        self.agrees: dict[str, bool] = {}
        self.notes: dict[str, list[str]] = {op: [] for op in OPS}

    def ints(self, c: Ciphertext | Enc2Ciphertext) -> list[int]:
        """The ciphertext's entries as Python ints (the reference's form)."""
        return [int(v) for v in self.ctx.to_ints(c).reshape(-1)]

    def ours(
        self, op: str, fn: Callable[[], object] = lambda: None, setup: Setup | None = None
    ) -> None:
        """Time ``op`` on the fast path after one untimed warm-up call."""
        # The warm-up call caches plans and packed forms, as the edge's steady state has them.
        warm, _ = timed(setup() if setup else fn)
        if warm > OURS_BUDGET:
            self.seconds[op] = (warm, 1)
        else:
            self.seconds[op] = median_time(fn, self.samples, OURS_BUDGET, setup=setup)

    # -- the fast path ------------------------------------------------------------------
    def fast_path(self) -> tuple[Ciphertext, int]:
        """Enc, Dec, Enc2 and both ×_C; the Enc(M2) the products used and an Enc2's bytes."""
        ctx, sk, rng, ps = self.ctx, self.sk, self.rng, self.ps
        self.ours("enc", lambda: ctx.enc(sk, M, rng))
        c = ctx.enc(sk, M, rng)
        self.ours("dec", lambda: ctx.dec(sk, c))
        ref_c_dec = self.ref.dec(self.sk_ref, self.ints(c))
        self.agrees["enc"] = self.agrees["dec"] = int(ctx.dec(sk, c)) == M and ref_c_dec == M
        self.ours("enc2", lambda: ctx.enc2(sk, M1, rng))
        mat = ctx.enc2(sk, M1, rng)
        c2 = ctx.enc(sk, M2, rng)
        prod = ctx.mult(ctx.prepare_multiplier(mat), c2)  # packs mat once
        want = M1 * M2
        ok_prod = (
            int(ctx.dec(sk, prod)) == want and self.ref.dec(self.sk_ref, self.ints(prod)) == want
        )
        self.agrees["enc2"] = self.agrees["mult"] = self.agrees["mult_cold"] = ok_prod
        self.ours("mult", lambda: ctx.mult(mat, c2))
        # A new Enc2Ciphertext object has no cached packed form: the edge's first use of it.
        self.ours("mult_cold", setup=lambda: lambda: ctx.mult(Enc2Ciphertext(ps, mat.data), c2))
        block_bytes = int(mat.data.nbytes)
        mat = prod = None  # free the matrix and its packed form before the pool fills
        gc.collect()
        return c2, block_bytes

    def pooled(self, c2: Ciphertext, block_bytes: int) -> None:
        """Enc2 with O taken from a filled ZeroPool (the filler stopped while timing)."""
        ctx, sk = self.ctx, self.sk
        k_pool = max(1, min(self.samples, POOL_MEMORY // max(1, block_bytes)))
        fresh_s = self.seconds["enc2"][0]
        with ZeroPool(ctx, sk, capacity=k_pool, rng=self.rng.spawn("pool"), batch=1) as pool:
            pool.wait_filled(k_pool, timeout=30.0 + 4 * k_pool * fresh_s)
            pool.close()  # time the takes alone: the filler must not compete for the CPU
            times = []
            for i in range(k_pool):
                t, pooled = timed(lambda: ctx.enc2(sk, M1, pool=pool))
                times.append(t)
                if i == 0:
                    ok = int(ctx.dec(sk, ctx.mult(pooled, c2))) == M1 * M2  # type: ignore[arg-type]
                    self.agrees["enc2_pooled"] = self.agrees["add_mR"] = ok
                del pooled
            self.seconds["enc2_pooled"] = (statistics.median(times), len(times))
            if pool.misses:
                self.notes["enc2_pooled"].append(
                    f"{pool.misses} of {k_pool} pooled Enc2 missed the pool"
                )

    def add_mr(self) -> None:
        """Adding m·R to a fresh copy of a block O: what a pooled Enc2 should cost."""
        ctx = self.ctx
        block = ctx.enc_zero_block(self.sk, 1, self.rng)
        m_arr = np.array([M1], dtype=np.int64)

        def fresh_block() -> Callable[[], object]:
            o = block.copy()
            return lambda: ctx._add_mr(o, m_arr)

        self.seconds["add_mR"] = median_time(
            lambda: None, self.samples, OURS_BUDGET, setup=fresh_block
        )
        block = None  # the block is a pooled Enc2's size: free it before the next preset
        gc.collect()

    # -- the pure-Python reference ------------------------------------------------------
    def reference(self, c2: Ciphertext, pred: Predictor, deadline: float) -> dict[str, Slow]:
        """Every op on Python ints; cross-decrypts the reference's ciphertexts on the fast path."""
        slow: dict[str, Slow] = {}
        self._reference_enc(slow, pred, deadline)
        self._reference_enc2(slow, c2, pred, deadline)
        gc.collect()
        return slow

    def _time_ref(
        self,
        op: str,
        fn: Callable[[], object],
        pred: Predictor,
        deadline: float,
        setup: Setup | None = None,
    ) -> tuple[Slow, object]:
        """One reference op through the slow-path timer."""
        return slow_time(op, self.n, fn, pred, deadline, self.samples, setup=setup)

    def _reference_enc(self, slow: dict[str, Slow], pred: Predictor, deadline: float) -> None:
        """The reference's Enc and Dec; its Enc must decrypt on the fast path too."""
        ref, sk_ref = self.ref, self.sk_ref
        slow["enc"], c_ref = self._time_ref("enc", lambda: ref.enc(sk_ref, M), pred, deadline)
        if c_ref is None:
            return
        slow["dec"], _ = self._time_ref("dec", lambda: ref.dec(sk_ref, c_ref), pred, deadline)
        mine = self.ctx.ciphertext_from_ints([c_ref])
        self.agrees["enc"] = self.agrees["enc"] and int(self.ctx.dec(self.sk, mine)[0]) == M
        self.agrees["dec"] = self.agrees["enc"]

    def _reference_enc2(
        self, slow: dict[str, Slow], c2: Ciphertext, pred: Predictor, deadline: float
    ) -> None:
        """The reference's Enc2, ×_C (its product must decrypt here), pooled Enc2 and m·R."""
        ref, sk_ref, ps = self.ref, self.sk_ref, self.ps
        slow["enc2"], m_ref = self._time_ref("enc2", lambda: ref.enc2(sk_ref, M1), pred, deadline)
        if m_ref is None:
            return
        c2_ref = self.ints(c2)
        slow["mult"], p_ref = self._time_ref(
            "mult", lambda: ref.mult(m_ref, c2_ref), pred, deadline
        )
        # Python ints keep no per-ciphertext state: a first ×_C costs what any ×_C costs.
        slow["mult_cold"] = slow["mult"]
        if p_ref is not None:
            # the reference's product of its Enc2 and the fast path's Enc decrypts here too
            prod = self.ctx.ciphertext_from_ints([p_ref])
            cross = int(self.ctx.dec(self.sk, prod)[0]) == M1 * M2
            for op in ("enc2", "mult", "mult_cold"):
                self.agrees[op] = self.agrees[op] and cross
        # Pooled: O precomputed (its entries do not change the cost), copy it, add m·R.
        slow["enc2_pooled"], _ = self._time_ref(
            "enc2_pooled", lambda: _ref_pooled(ps, m_ref, M1), pred, deadline
        )
        slow["add_mR"], _ = self._time_ref(
            "add_mR", lambda: None, pred, deadline, setup=lambda: _ref_add_setup(ps, m_ref, M1)
        )

    def rows(self, slow: dict[str, Slow], ec: dict[str, Slow], progress: Progress) -> list[Row]:
        """One row per op from the three paths' timings, reported as each is made."""
        rows = []
        ring = type(self.ctx.ring).__name__
        for op in OPS:
            s = self.seconds.get(op)
            r = slow.get(op, Slow(note="reference: not run (its input was skipped)"))
            e = ec.get(op)
            note = "; ".join(
                [
                    *self.notes[op],
                    *([r.note] if r.note else []),
                    *([e.note] if e and e.note else []),
                ]
            )
            row = Row(
                op=op,
                N=self.n,
                preset=self.ps.name,
                ring=ring,
                seconds_median=s[0] if s else None,
                samples=s[1] if s else 0,
                reference_seconds_median=r.seconds,
                reference_samples=r.samples,
                ratio=(r.seconds / s[0]) if (s and r.seconds is not None and s[0] > 0) else None,
                eclib_seconds_median=e.seconds if e else None,
                agrees=self.agrees.get(op),
                note=note,
            )
            progress.row(row)
            rows.append(row)
        return rows


def bench_preset(
    preset: str,
    n: int,
    samples: int,
    deadline: float,
    ref_pred: Predictor,
    ec_pred: Predictor,
    eclib: tuple[ModuleType, ModuleType] | None,
    progress: Progress,
) -> list[Row]:
    """Every op of one preset at its key length: fast path, reference, eclib."""
    bench = PresetBench(get_preset(preset), n, samples)
    c2, block_bytes = bench.fast_path()
    bench.pooled(c2, block_bytes)
    bench.add_mr()
    slow = bench.reference(c2, ref_pred, deadline)
    ec: dict[str, Slow] = {}
    if eclib is not None:
        ec = bench_eclib(eclib, bench.ps, ec_pred, deadline, samples, progress)
    return bench.rows(slow, ec, progress)


def _ref_pooled(ps: ParamSet, o: list[list[int]], m: int) -> list[list[int]]:
    """Enc2 from a precomputed O on Python ints: copy O, add m·B^i at the entries of R."""
    q, n1, base = ps.q, ps.n + 1, ps.base
    rows = [row[:] for row in o]
    for r in range(ps.rows):
        i, j = divmod(r, n1)
        rows[r][j] = cmod(rows[r][j] + m * base**i, q)
    return rows


def _ref_add_setup(ps: ParamSet, o: list[list[int]], m: int) -> Callable[[], object]:
    """A copy of O (untimed) and the m·R additions on it (timed)."""
    q, n1, base = ps.q, ps.n + 1, ps.base
    rows = [row[:] for row in o]

    def add() -> object:
        for r in range(ps.rows):
            i, j = divmod(r, n1)
            rows[r][j] = cmod(rows[r][j] + m * base**i, q)
        return rows

    return add

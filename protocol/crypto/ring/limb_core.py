"""The limb layout of Z_q for any q: exact reduction, canonical forms, sampling, element-wise ops.

Elements are 16-bit limbs held in ``int64`` (shape ``(..., K)``, little-endian; uint16 as the
storage form of Enc2 matrices). Products go through float64 BLAS where they stay below 2^53;
reduction folds limbs with a table of 2^(16t) mod q (one matrix product) and corrects a
float-estimated quotient's rare off-by-one by exact comparison. :class:`LimbCore` is what the
limb ring's other concerns (:mod:`.limb_keys`, :mod:`.limb_digits`, :mod:`.limb_products`)
build on; :class:`protocol.crypto.ring.LimbRing` puts them together.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from protocol.crypto import kernels
from protocol.crypto.errors import ModulusRangeError, ParameterError
from protocol.crypto.ring.base import (
    F64,
    I64,
    LIMB_BITS,
    LIMB_MASK,
    RNG_CHUNK,
    U16,
    WORD_MASK,
    Elems,
    Ring,
    carry_limbs,
    int_limbs,
    keystream,
    n_limbs,
)
from protocol.crypto.ring.plans import LimbKey, LimbPacked
from protocol.crypto.rng import CryptoRng


class LimbCore(Ring[LimbKey, LimbPacked]):
    """Z_q for arbitrary q on 16-bit limbs: layout, reduction, sampling and element-wise ops."""

    extra_dims = 1

    def __init__(self, q: int) -> None:
        if q < 2:
            raise ParameterError(f"q must be >= 2, got {q}")
        self.q = q
        self.K = n_limbs(q - 1)
        K = self.K
        self.width = 2 * K
        self.pow2 = q & (q - 1) == 0
        self.q_limbs = np.array(int_limbs(q, K + 1), dtype=np.int64)  # q may be 2^(16K)
        self._qk = np.ascontiguousarray(self.q_limbs[:K])
        self._qk_list = [int(v) for v in self._qk]
        self._full = q == 1 << (LIMB_BITS * K)  # every K-limb vector lies below q
        # 32-bit words per element (×_C products run on words: half the floats of limbs)
        self.K32 = -(-K // 2)
        self.top_mask = np.int64(LIMB_MASK)
        self._top32 = np.int64(WORD_MASK)
        if self.pow2:
            k = q.bit_length() - 1
            self.top_mask = np.int64((1 << (k - LIMB_BITS * (K - 1))) - 1)
            self._top32 = np.int64((1 << (k - 32 * (self.K32 - 1))) - 1)
        # Uniform sampling draws the top limb to the bit length of q − 1, then rejects >= q.
        top_bits = (q - 1).bit_length() - LIMB_BITS * (K - 1)
        self._draw_top = (1 << max(top_bits, 0)) - 1
        tmax = 2 * K + 14
        self.table = np.array(
            [int_limbs(pow(2, LIMB_BITS * t, q), K) for t in range(tmax)], dtype=np.float64
        )
        self.limb_weights = np.array(
            [2.0 ** (LIMB_BITS * t) for t in range(tmax)], dtype=np.float64
        )
        self._wts = np.ascontiguousarray(self.limb_weights[:K])
        self._low_wts = np.array([1 << (LIMB_BITS * t) for t in range(4)], dtype=np.uint64)
        self.q_float = float(q)
        self.q_low64 = np.uint64(q % (1 << 64))
        self.half_ceil = (q + 1) // 2
        # H = 2^15·Σ 2^(16i): balanced base-2^16 digits are the limbs of x + H less 2^15
        self._half_digits = sum(1 << (LIMB_BITS * i + LIMB_BITS - 1) for i in range(K))
        self._fold_cache: dict[tuple[int, int], F64] = {}
        self._table_cache: dict[int, I64] = {}
        self._lme_cache: dict[int, F64] = {}

    # -- reduction --------------------------------------------------------------------------
    def _fold_matrix(self, pieces: int, cols: int) -> F64:
        """W (pieces·cols, K): row (s, t) holds the limbs of 2^(16(s+t)) mod q."""
        key = (pieces, cols)
        w = self._fold_cache.get(key)
        if w is None:
            rows = [
                int_limbs(pow(2, LIMB_BITS * (s + t), self.q), self.K)
                for s in range(pieces)
                for t in range(cols)
            ]
            w = np.array(rows, dtype=np.float64).reshape(pieces * cols, self.K)
            self._fold_cache[key] = w
        return w

    def _split_fold(self, z: I64, bits: int) -> F64:
        """Exact float limbs y (M, K), |y| < 2^44, ≡ Σ z_t 2^(16t) (mod q), for |z_t| < 2^bits."""
        rows, cols = z.shape
        pieces = max(1, -(-bits // LIMB_BITS))
        if pieces * cols >= 1 << 12:  # keeps |y| < pieces·cols·2^32 < 2^44
            raise ParameterError(f"limb vector of {cols} limbs is too long to fold exactly")
        w = self._fold_matrix(pieces, cols)
        if pieces == 1:
            return z.astype(np.float64) @ w
        f = np.empty((rows, pieces, cols), dtype=np.float64)
        f[:, 0, :] = z & LIMB_MASK
        for s in range(1, pieces - 1):
            f[:, s, :] = (z >> (LIMB_BITS * s)) & LIMB_MASK
        f[:, -1, :] = z >> (LIMB_BITS * (pieces - 1))  # signed top piece, |.| <= 2^16
        return f.reshape(rows, pieces * cols) @ w

    def _canon_f(self, y: F64) -> I64:
        """Canonical limbs (M, K) of exact float limb vectors y (M, K) with |y| < 2^44."""
        # |Σ y_t 2^(16t)| < 2^44·q, so the float quotient is within 0.02 of the true one and
        # floor() is off by at most one: r below lies in [−q, 2q).
        k = np.floor((y @ self._wts) / self.q_float).astype(np.int64)
        r = y.astype(np.int64)
        r -= k[:, None] * self._qk
        carry_limbs(r)
        self._fix(r)
        return r

    def _fix(self, r: I64) -> None:
        """Bring normalised rows (M, K) with values in [−q, 2q) into [0, q) in place."""
        top = r[:, -1]
        cand = np.flatnonzero((top < 0) | (top >= self._qk_list[-1]))
        if cand.size == 0:
            return
        sub = r[cand]
        corr = self._ge_q(sub).astype(np.int64) - (sub[:, -1] < 0)
        sub -= corr[:, None] * self._qk
        carry_limbs(sub)
        r[cand] = sub

    def _ge_q(self, rows: npt.NDArray, top_mask: int | None = None) -> npt.NDArray[np.bool_]:
        """value(row) >= q for rows (M, K) of limbs (lower limbs in [0, 2^16)), exactly."""
        b = self._qk_list
        t = self.K - 1
        col = rows[:, t] if top_mask is None else rows[:, t] & top_mask
        res = col > b[t]
        tie = np.flatnonzero(col == b[t])
        # Ties on the top limb are rare; resolve them limb by limb on the shrinking subset.
        while tie.size and t > 0:
            t -= 1
            col = rows[tie, t]
            res[tie] = col > b[t]
            tie = tie[col == b[t]]
        res[tie] = True  # equal to q in every limb
        return res

    def _first_ge_q(self, u: U16) -> int:
        """Index of the first row of limbs u (M, K) whose value is >= q, or −1 if none is."""
        even = self.K % 2 == 0 and u.flags.c_contiguous
        if kernels.ready() and not even:
            # (with an even limb count numpy's one pass over the top 32-bit words is as fast)
            return kernels.first_ge_q(u, self._qk)
        if even:
            # One pass over the top 32-bit words; rows that tie q's top word are settled
            # limb by limb (for uniform entries, about one row in 2^(top bits of q)).
            top = u.view(np.uint32)[:, -1]
            qw = (self._qk_list[-1] << LIMB_BITS) | self._qk_list[-2]
            if top.size == 0 or int(top.max()) < qw:
                return -1
            cand = np.flatnonzero(top >= qw)
            bad = cand[self._ge_q(u[cand])]
        else:
            bad = np.flatnonzero(self._ge_q(u))
        return int(bad[0]) if bad.size else -1

    def _below_q_u16(self, c: U16) -> npt.NDArray[np.bool_]:
        """Candidates (M, K) of the sampler (top limb masked on the fly) that lie below q."""
        K, tm = self.K, self._draw_top
        if K % 2:
            return ~self._ge_q(c, top_mask=tm)
        # Compare the top two limbs as one 32-bit word: ties are then ~2^-20 rare.
        top = c.view(np.uint32)[:, -1] & np.uint32((tm << LIMB_BITS) | LIMB_MASK)
        qw = (self._qk_list[-1] << LIMB_BITS) | self._qk_list[-2]
        ok = top < qw
        tie = top == qw
        if tie.any():
            idx = np.flatnonzero(tie)
            ok[idx] = ~self._ge_q(c[idx], top_mask=tm)
        return ok

    def _reduce(self, z: I64, bits: int = 62) -> I64:
        """Canonical limbs of Σ z_t 2^(16t) mod q for int64 limbs (..., T), |z_t| < 2^bits.

        z is scratch: the power-of-two path works in place on it.
        """
        lead, cols = z.shape[:-1], z.shape[-1]
        z2 = z.reshape(-1, cols)
        if self.pow2:
            # 2^(16t) ≡ 0 for t >= K: drop those limbs, carry, mask the top.
            if kernels.ready():
                out = kernels.carry_mask(z2, self.K, int(self.top_mask))
                return out.reshape((*lead, self.K))
            if cols >= self.K:
                x = z2[:, : self.K]
            else:
                x = np.zeros((z2.shape[0], self.K), dtype=np.int64)
                x[:, :cols] = z2
            carry_limbs(x)
            x[:, -1] &= self.top_mask
            return np.ascontiguousarray(x).reshape((*lead, self.K))
        if kernels.ready() and bits <= 62:
            out = kernels.reduce_rows(z2, self._fold_table(cols + 4), self._qk, self.q)
            return out.reshape((*lead, self.K))
        return self._canon_f(self._split_fold(z2, bits)).reshape((*lead, self.K))

    def _fold_table(self, n: int) -> I64:
        """Limbs (n, K) of 2^(16t) mod q for t < n, as int64 (the compiled reduction's table)."""
        w = self._table_cache.get(n)
        if w is None:
            rows = [int_limbs(pow(2, LIMB_BITS * t, self.q), self.K) for t in range(n)]
            w = np.array(rows, dtype=np.int64).reshape(n, self.K)
            self._table_cache[n] = w
        return w

    def _canon_small(self, z: I64) -> I64:
        """Canonicalise limb vectors (a fresh array) whose value lies in (−q, 2q)."""
        lead = z.shape[:-1]
        x = z.reshape(-1, self.K)
        carry_limbs(x)
        if self.pow2:
            x[:, -1] &= self.top_mask
            return x.reshape((*lead, self.K))
        corr = self._ge_q(x).astype(np.int64) - (x[:, -1] < 0)
        if corr.any():
            x -= corr[:, None] * self._qk
            carry_limbs(x)
        return x.reshape((*lead, self.K))

    # -- sampling ---------------------------------------------------------------------------
    def _uniform_u16(self, n: int, rng: CryptoRng) -> U16:
        """n uniform elements as uint16 limbs (n, K), drawing exactly what ``uniform`` draws."""
        K = self.K
        if self.pow2:
            x = keystream(rng, n * K, 2).reshape(n, K)
            if int(self.top_mask) != LIMB_MASK:
                x[:, -1] &= np.uint16(self.top_mask)
            return x
        tm = self._draw_top
        if n == 0:
            return np.zeros((0, K), dtype=np.uint16)
        got: list[U16] = []
        have = 0
        while have < n:
            # Rounds of 2·(missing) + 16 candidates; every candidate of a round is drawn
            # (the stream must not depend on where acceptance happens to stop).
            m = 2 * (n - have) + 16
            block = max(1, RNG_CHUNK // (2 * K))
            for s in range(0, m, block):
                cnt = min(block, m - s)
                c = np.frombuffer(rng.bytes(2 * K * cnt), dtype="<u2").reshape(cnt, K)
                ok = np.compress(self._below_q_u16(c), c, axis=0)
                ok[:, -1] &= np.uint16(tm)
                got.append(ok)
                have += ok.shape[0]
        return (got[0] if len(got) == 1 else np.concatenate(got))[:n]

    # -- element-wise API ---------------------------------------------------------------
    def zeros(self, shape: tuple[int, ...]) -> Elems:
        return np.zeros((*shape, self.K), dtype=np.int64)

    def from_signed(self, x: I64) -> Elems:
        x = np.asarray(x, dtype=np.int64)
        z = np.empty((*x.shape, 4), dtype=np.int64)
        for t in range(3):
            z[..., t] = (x >> (LIMB_BITS * t)) & LIMB_MASK
        z[..., 3] = x >> 48
        return self._reduce(z, LIMB_BITS)

    def from_ints(self, values: object) -> Elems:
        arr = np.array(values, dtype=object)
        flat = [int_limbs(int(v) % self.q, self.K) for v in arr.reshape(-1)]
        return np.array(flat, dtype=np.int64).reshape((*arr.shape, self.K))

    def to_ints(self, x: Elems) -> npt.NDArray[np.object_]:
        shape = x.shape[:-1]
        flat = x.reshape(-1, self.K)
        vals = [sum(int(v) << (LIMB_BITS * t) for t, v in enumerate(row)) for row in flat]
        out = np.empty(len(vals), dtype=object)
        out[:] = vals
        return out.reshape(shape)

    def uniform(self, shape: tuple[int, ...], rng: CryptoRng) -> Elems:
        n = math.prod(shape)
        return self._uniform_u16(n, rng).astype(np.int64).reshape((*shape, self.K))

    def add(self, a: Elems, b: Elems) -> Elems:
        return self._canon_small(np.add(a, b, dtype=np.int64))

    def sub(self, a: Elems, b: Elems) -> Elems:
        return self._canon_small(np.subtract(a, b, dtype=np.int64))

    def mul_small(self, x: Elems, s: I64 | int) -> Elems:
        return self._reduce(self._mul_limbs(x, s, None), 2 * LIMB_BITS + 3)

    def muladd_small(self, x: Elems, g: Elems, s: I64 | int) -> Elems:
        return self._reduce(self._mul_limbs(g, s, x), 2 * LIMB_BITS + 3)

    def _mul_limbs(self, g: Elems, s: I64 | int, x: Elems | None) -> I64:
        """Unreduced limbs of g·s (+ x), each below 5·2^32 in magnitude."""
        s = np.asarray(s, dtype=np.int64)
        shape = np.broadcast_shapes(g.shape[:-1], s.shape)
        if x is not None:
            shape = np.broadcast_shapes(shape, x.shape[:-1])
        smax = max(int(s.max()), -int(s.min())) if s.size else 0
        pieces = n_limbs(smax)  # signed top piece: |s >> 16(P−1)| <= 2^16
        K = self.K
        out = np.zeros((*shape, K + pieces - 1), dtype=np.int64)
        if x is not None:
            out[..., :K] = x
        for j in range(pieces):
            sj = s >> (LIMB_BITS * j)
            if j < pieces - 1:
                sj = sj & LIMB_MASK
            out[..., j : j + K] += g * sj[..., None]
        return out

    # -- storage and bytes --------------------------------------------------------------
    def compact(self, x: Elems) -> U16:
        """Canonical limbs as uint16: a quarter of the memory, and the wire's own layout."""
        return x if x.dtype == np.uint16 else x.astype(np.uint16)

    def to_bytes(self, x: Elems) -> bytes:
        return np.ascontiguousarray(x, dtype="<u2").tobytes()

    def from_bytes(self, data: bytes, shape: tuple[int, ...], compact: bool = False) -> Elems:
        n = math.prod(shape)
        if len(data) != self.width * n:
            raise ModulusRangeError(
                f"expected {self.width * n} bytes for shape {shape}, got {len(data)}"
            )
        u = np.frombuffer(data, dtype="<u2").reshape(n, self.K)
        if self._full:
            idx = -1
        elif self.pow2:
            over = np.flatnonzero(u[:, -1] > int(self.top_mask))
            idx = int(over[0]) if over.size else -1
        else:
            idx = self._first_ge_q(u)
        if idx >= 0:
            value = self.to_ints(u[idx : idx + 1].astype(np.int64))[0]
            raise ModulusRangeError(f"entry {idx} = {value} lies outside Z_q, q = {self.q}")
        if compact:
            return u.reshape((*shape, self.K))
        return u.astype(np.int64).reshape((*shape, self.K))

    def check(self, x: Elems) -> None:
        if (
            not isinstance(x, np.ndarray)
            or x.dtype not in (np.int64, np.uint16)
            or x.shape[-1:] != (self.K,)
        ):
            raise ModulusRangeError(
                f"LimbRing elements must be int64 (or uint16 storage) arrays (..., {self.K})"
            )

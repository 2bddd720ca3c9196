"""RNS polynomials of R_Q: residues, CRT, gadget decomposition, NTT-domain multiply-accumulate.

A polynomial of R_Q is a uint64 array (k, n): row j holds its coefficients (or NTT slots)
mod q_j, canonical in [0, q_j). Batches add leading axes. The kernels (numba, no GIL):

* :func:`decompose_kernel`: per coefficient, Garner's mixed-radix CRT turns the k residues
  into the integer x ∈ [0, Q) as k 64-bit limbs (Horner with 128-bit products), then cuts it
  into d balanced base-2^b digits (lower digits in [−B/2, B/2), the top digit keeps the carry)
  and writes each digit's residues — exactly :func:`protocol.crypto.rlwe.reference.decompose`.
* :func:`mac_kernel`: Σ_r D_r ⊙ G_r for both parts, 128-bit products summed lazily in two
  words (2d·q² < 2^128, checked by the parameter set) and reduced once per slot.
* :func:`mulmod_kernel`: slot-wise products x ⊙ y mod q_j.

>>> from protocol.crypto.rlwe.params import get_ring_preset
>>> ctx = RnsContext.of(get_ring_preset("rlwe-4096@N16"))
>>> x = ctx.from_ints([ctx.params.Q - 1] + [5] * 15)
>>> ctx.to_ints(x)[:2] == [ctx.params.Q - 1, 5]
True
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np
import numpy.typing as npt

from protocol.crypto.rlwe import ntt
from protocol.crypto.rlwe.ntt import _jit, mulhi, shoup
from protocol.crypto.rlwe.params import RingParamSet

U64 = npt.NDArray[np.uint64]
I64 = npt.NDArray[np.int64]


@_jit
def decompose_kernel(
    c: Any, q: Any, one_s: Any, ginv: Any, ginv_s: Any, base_bits: int, d: int, out: Any
) -> None:  # pragma: no cover - compiled
    """c (P, k, n) coefficient residues -> out (P·d, k, n) digit residues (part-major)."""
    parts, k, n = c.shape
    v = np.empty(k, dtype=np.uint64)
    limbs = np.empty(k, dtype=np.uint64)
    mask = np.uint64((1 << base_bits) - 1)
    base = np.int64(1) << base_bits
    half = base >> 1
    one = np.uint64(1)
    for p in range(parts):
        for s in range(n):
            # Garner: x = v_0 + q_0·(v_1 + q_1·(v_2 + …)), v_j ∈ [0, q_j)
            for j in range(k):
                qj = q[j]
                x = c[p, j, s]
                for i in range(j):
                    vi = v[i]
                    vi = vi - mulhi(one_s[j], vi) * qj  # v_i mod q_j, in [0, 2q_j)
                    if vi >= qj:
                        vi -= qj
                    x = x + qj - vi
                    x = ginv[j, i] * x - mulhi(ginv_s[j, i], x) * qj  # · q_i^−1 mod q_j
                    if x >= qj:
                        x -= qj
                v[j] = x
            # Horner over 64-bit limbs
            for lidx in range(k):
                limbs[lidx] = 0
            limbs[0] = v[k - 1]
            for j in range(k - 2, -1, -1):
                carry = v[j]
                qj = q[j]
                for lidx in range(k):
                    lo = limbs[lidx] * qj
                    hi = mulhi(limbs[lidx], qj)
                    sl = lo + carry
                    if sl < lo:
                        hi += one
                    limbs[lidx] = sl
                    carry = hi
            # balanced base-2^b digits, the top one keeps the carry
            carry_d = np.int64(0)
            for i in range(d):
                off = i * base_bits
                li = off >> 6
                sh = off & 63
                val = limbs[li] >> np.uint64(sh)
                if sh + base_bits > 64 and li + 1 < k:
                    val |= limbs[li + 1] << np.uint64(64 - sh)
                dv = np.int64(val & mask) + carry_d
                if i < d - 1 and dv >= half:
                    dv -= base
                    carry_d = np.int64(1)
                else:
                    carry_d = np.int64(0)
                row = p * d + i
                for j in range(k):
                    if dv >= 0:
                        out[row, j, s] = np.uint64(dv)
                    else:
                        out[row, j, s] = q[j] - np.uint64(-dv)


@_jit
def decompose2_kernel(
    c: Any, q: Any, one_s: Any, ginv: Any, ginv_s: Any, base_bits: int, d: int, out: Any
) -> None:  # pragma: no cover - compiled
    """:func:`decompose_kernel` for k = 2 primes, on scalars (the presets' case)."""
    parts = c.shape[0]
    n = c.shape[2]
    q0 = q[0]
    q1 = q[1]
    os1 = one_s[1]
    w = ginv[1, 0]
    ws = ginv_s[1, 0]
    mask = np.uint64((1 << base_bits) - 1)
    base = np.int64(1) << base_bits
    half = base >> 1
    one = np.uint64(1)
    for p in range(parts):
        r0s = c[p, 0]
        r1s = c[p, 1]
        for s in range(n):
            v0 = r0s[s]
            x = r1s[s]
            vi = v0 - mulhi(os1, v0) * q1
            if vi >= q1:
                vi -= q1
            x = x + q1 - vi
            x = w * x - mulhi(ws, x) * q1
            if x >= q1:
                x -= q1
            # X = x·q0 + v0 as (hi, lo)
            lo = x * q0
            hi = mulhi(x, q0)
            lo2 = lo + v0
            if lo2 < lo:
                hi += one
            lo = lo2
            carry_d = np.int64(0)
            for i in range(d):
                off = i * base_bits
                if off >= 64:
                    val = hi >> np.uint64(off - 64)
                else:
                    val = lo >> np.uint64(off)
                    if off + base_bits > 64:
                        val |= hi << np.uint64(64 - off)
                dv = np.int64(val & mask) + carry_d
                if i < d - 1 and dv >= half:
                    dv -= base
                    carry_d = np.int64(1)
                else:
                    carry_d = np.int64(0)
                row = p * d + i
                if dv >= 0:
                    out[row, 0, s] = np.uint64(dv)
                    out[row, 1, s] = np.uint64(dv)
                else:
                    out[row, 0, s] = q0 - np.uint64(-dv)
                    out[row, 1, s] = q1 - np.uint64(-dv)


@_jit
def mac_kernel(
    dig: Any, g: Any, q: Any, r64: Any, r64_s: Any, one_s: Any, out: Any
) -> None:  # pragma: no cover - compiled
    """out[p] = Σ_r dig[r] ⊙ g[r, p] mod q_j for p = 0, 1; dig (R, k, n), g (R, 2, k, n)."""
    rows, k, n = dig.shape
    lo = np.empty(n, dtype=np.uint64)
    hi = np.empty(n, dtype=np.uint64)
    one = np.uint64(1)
    for p in range(g.shape[1]):
        for j in range(k):
            for s in range(n):
                lo[s] = 0
                hi[s] = 0
            for r in range(rows):
                dr = dig[r, j]
                gr = g[r, p, j]
                for s in range(n):
                    x = dr[s]
                    y = gr[s]
                    pl = x * y
                    ph = mulhi(x, y)
                    acc = lo[s] + pl
                    if acc < pl:
                        ph += one
                    lo[s] = acc
                    hi[s] += ph
            qj = q[j]
            rj = r64[j]
            rjs = r64_s[j]
            oj = one_s[j]
            o = out[p, j]
            for s in range(n):
                h = hi[s]
                lw = lo[s]
                a1 = rj * h - mulhi(rjs, h) * qj  # hi·2^64 mod q, in [0, 2q)
                a2 = lw - mulhi(oj, lw) * qj  # lo mod q, in [0, 2q)
                x = a1 + a2
                if x >= qj + qj:
                    x -= qj + qj
                if x >= qj:
                    x -= qj
                o[s] = x


@_jit
def mulmod_kernel(
    x: Any, y: Any, q: Any, r64: Any, r64_s: Any, one_s: Any, out: Any
) -> None:  # pragma: no cover - compiled
    """out[r] = x[r] ⊙ y mod q_j; x, out (R, k, n), y (k, n)."""
    rows, k, n = x.shape
    for r in range(rows):
        for j in range(k):
            qj = q[j]
            xr = x[r, j]
            yr = y[j]
            o = out[r, j]
            for s in range(n):
                a = xr[s]
                b = yr[s]
                h = mulhi(a, b)
                lw = a * b
                a1 = r64[j] * h - mulhi(r64_s[j], h) * qj
                a2 = lw - mulhi(one_s[j], lw) * qj
                v = a1 + a2
                if v >= qj + qj:
                    v -= qj + qj
                if v >= qj:
                    v -= qj
                o[s] = v


@_jit
def from_small_kernel(v: Any, q: Any, out: Any) -> None:  # pragma: no cover - compiled
    """out[r, j, s] = v[r, s] mod q_j for small signed v (|v| < every q_j)."""
    rows, n = v.shape
    for r in range(rows):
        for j in range(q.shape[0]):
            qj = q[j]
            o = out[r, j]
            vr = v[r]
            for s in range(n):
                x = vr[s]
                o[s] = np.uint64(x) if x >= 0 else qj - np.uint64(-x)


@_jit
def addsub_kernel(x: Any, y: Any, q: Any, subtract: bool, out: Any) -> None:  # pragma: no cover
    """out = x ± y mod q_j over (R, k, n)."""
    rows, k, n = x.shape
    for r in range(rows):
        for j in range(k):
            qj = q[j]
            xr = x[r, j]
            yr = y[r, j]
            o = out[r, j]
            for s in range(n):
                a = xr[s]
                b = yr[s]
                if subtract:
                    o[s] = a - b if a >= b else a + (qj - b)
                else:
                    t = a + b
                    o[s] = t - qj if t >= qj else t


@_jit
def sub_mul_kernel(
    e: Any, a: Any, s_hat: Any, q: Any, r64: Any, r64_s: Any, one_s: Any, out: Any
) -> None:  # pragma: no cover - compiled
    """out[r] = e[r] − a[r] ⊙ s_hat mod q_j over (R, k, n): RLWE b parts in the NTT domain."""
    rows, k, n = a.shape
    for r in range(rows):
        for j in range(k):
            qj = q[j]
            ar = a[r, j]
            er = e[r, j]
            sr = s_hat[j]
            o = out[r, j]
            for s in range(n):
                x = ar[s]
                y = sr[s]
                h = mulhi(x, y)
                lw = x * y
                a1 = r64[j] * h - mulhi(r64_s[j], h) * qj
                a2 = lw - mulhi(one_s[j], lw) * qj
                v = a1 + a2
                if v >= qj + qj:
                    v -= qj + qj
                if v >= qj:
                    v -= qj
                ev = er[s]
                o[s] = ev - v if ev >= v else ev + (qj - v)


@_jit
def add_const_kernel(z: Any, consts: Any, q: Any, d: int) -> None:  # pragma: no cover
    """In place on RGSW data z (2d, 2, k, n): row i's b and row d+i's a get consts[i, j]."""
    k = z.shape[2]
    n = z.shape[3]
    for i in range(d):
        for part in range(2):
            row = i if part == 0 else d + i
            for j in range(k):
                c = consts[i, j]
                qj = q[j]
                zr = z[row, part, j]
                for s in range(n):
                    t = zr[s] + c
                    zr[s] = t - qj if t >= qj else t


class RnsContext:
    """Constants and operations of one parameter set's RNS representation."""

    def __init__(self, params: RingParamSet) -> None:
        self.params = params
        self.k = params.k
        self.n = params.n
        self.tables = ntt.tables(params.primes, params.n)
        primes = params.primes
        self.q = np.array(primes, dtype=np.uint64)
        self._q_i64 = np.array(primes, dtype=np.int64)
        self.one_s = np.array([shoup(1, q) for q in primes], dtype=np.uint64)
        self.r64 = np.array([(1 << 64) % q for q in primes], dtype=np.uint64)
        self.r64_s = np.array([shoup((1 << 64) % q, q) for q in primes], dtype=np.uint64)
        k = self.k
        ginv = np.zeros((k, k), dtype=np.uint64)
        ginv_s = np.zeros((k, k), dtype=np.uint64)
        for j in range(k):
            for i in range(j):
                w = pow(primes[i], -1, primes[j])
                ginv[j, i], ginv_s[j, i] = w, shoup(w, primes[j])
        self.ginv, self.ginv_s = ginv, ginv_s
        big_q = params.Q
        # CRT: x = Σ_j r_j·(Q/q_j)·((Q/q_j)^−1 mod q_j) mod Q (Python ints, for tests/export)
        self._crt = [(big_q // q) * pow(big_q // q, -1, q) for q in primes]

    @staticmethod
    @lru_cache(maxsize=16)
    def of(params: RingParamSet) -> RnsContext:
        """The (cached) context of a parameter set."""
        return RnsContext(params)

    # -- conversions ---------------------------------------------------------------------
    def from_small(self, v: I64) -> U64:
        """Signed small integers (..., n) -> residues (..., k, n) (|v| below every prime)."""
        v = np.ascontiguousarray(v, dtype=np.int64)
        out = np.empty((*v.shape[:-1], self.k, self.n), dtype=np.uint64)
        from_small_kernel(v.reshape(-1, self.n), self.q, out.reshape(-1, self.k, self.n))
        return out

    def from_ints(self, values: list[int]) -> U64:
        """Python ints (any sign, length n) -> residues (k, n)."""
        return np.array([[int(v) % q for v in values] for q in self.params.primes], dtype=np.uint64)

    def to_ints(self, x: U64) -> list[int]:
        """Residues (k, n) -> the coefficients as Python ints in [0, Q) (CRT)."""
        big_q = self.params.Q
        rows = [[int(v) for v in x[j]] for j in range(self.k)]
        return [sum(c * r[s] for c, r in zip(self._crt, rows, strict=True)) % big_q
                for s in range(self.n)]  # fmt: skip

    def constant(self, value: int) -> U64:
        """The residues (k,) of one integer."""
        return np.array([int(value) % q for q in self.params.primes], dtype=np.uint64)

    # -- arithmetic ---------------------------------------------------------------------
    def _addsub(self, x: U64, y: U64, subtract: bool) -> U64:
        x = np.ascontiguousarray(x, dtype=np.uint64)
        y = np.ascontiguousarray(np.broadcast_to(y, x.shape), dtype=np.uint64)
        out = np.empty_like(x)
        shape = (-1, self.k, self.n)
        addsub_kernel(x.reshape(shape), y.reshape(shape), self.q, subtract, out.reshape(shape))
        return out

    def add(self, x: U64, y: U64) -> U64:
        """(x + y) mod q_j, slot-wise (either domain)."""
        return self._addsub(x, y, False)

    def sub(self, x: U64, y: U64) -> U64:
        """(x − y) mod q_j."""
        return self._addsub(x, y, True)

    def sub_mul(self, e: U64, a: U64, s_hat: U64) -> U64:
        """e − a ⊙ s_hat mod q_j for (R, k, n) batches (NTT domain): RLWE b = e − a·s."""
        out = np.empty_like(a)
        sub_mul_kernel(e, a, s_hat, self.q, self.r64, self.r64_s, self.one_s, out)
        return out

    def add_gadget(self, z: U64, consts: U64) -> None:
        """In place: consts[i, j] onto row i's b and row d + i's a of RGSW data z."""
        add_const_kernel(z, consts, self.q, self.params.digits)

    def neg(self, x: U64) -> U64:
        """(−x) mod q_j."""
        return np.where(x == 0, x, self.q[:, None] - x)

    def mulmod(self, x: U64, y: U64) -> U64:
        """x ⊙ y mod q_j with x (..., k, n) and y (k, n) (NTT domain: ring products)."""
        xb = np.ascontiguousarray(x).reshape(-1, self.k, self.n)
        out = np.empty_like(xb)
        mulmod_kernel(xb, np.ascontiguousarray(y), self.q, self.r64, self.r64_s, self.one_s, out)
        return out.reshape(x.shape)

    def ntt(self, x: U64) -> U64:
        """A copy of x (..., k, n) in the NTT domain."""
        out = np.array(x, dtype=np.uint64, order="C", copy=True)
        ntt.forward(out, self.tables)
        return out

    def intt(self, x: U64) -> U64:
        """A copy of x (..., k, n) back in the coefficient domain."""
        out = np.array(x, dtype=np.uint64, order="C", copy=True)
        ntt.inverse(out, self.tables)
        return out

    def decompose(self, c: U64) -> U64:
        """Gadget digits of (P, k, n) coefficient residues: (P·d, k, n) residues, part-major."""
        c = np.ascontiguousarray(c, dtype=np.uint64)
        d = self.params.digits
        out = np.empty((c.shape[0] * d, self.k, self.n), dtype=np.uint64)
        kernel = decompose2_kernel if self.k == 2 else decompose_kernel
        kernel(c, self.q, self.one_s, self.ginv, self.ginv_s, self.params.base_bits, d, out)
        return out

    def mac(self, dig_hat: U64, g_hat: U64) -> U64:
        """Σ_r dig_hat[r] ⊙ g_hat[r, p] for both parts p: (2, k, n), NTT domain."""
        out = np.empty((g_hat.shape[1], self.k, self.n), dtype=np.uint64)
        mac_kernel(dig_hat, g_hat, self.q, self.r64, self.r64_s, self.one_s, out)
        return out

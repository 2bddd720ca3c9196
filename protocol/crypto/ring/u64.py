"""Z_{2^k}, k <= 64, on native uint64 wraparound: one ``uint64`` per entry.

Every operation is a ring operation mod 2^64 followed by a mask, and 2^k divides 2^64. numpy
wraps uint64 arrays silently but warns when arithmetic on two numpy *scalars* overflows (a
single ciphertext's b and A·sk are scalars): where an element-wise operation meets two
scalars it wraps under ``np.errstate(over="ignore")``, entered only then (it costs about as
much as the operation itself).
"""

from __future__ import annotations

import math
from typing import Never

import numpy as np
import numpy.typing as npt

from protocol.crypto.errors import ModulusRangeError, ParameterError
from protocol.crypto.ring.base import (
    I64,
    Elems,
    ErrorSampler,
    Ring,
    balance_digits,
    keystream,
)
from protocol.crypto.ring.plans import U64Key
from protocol.crypto.rng import CryptoRng


class U64Ring(Ring[U64Key, Never]):
    """Z_{2^k}, k <= 64, on native uint64 wraparound."""

    extra_dims = 0
    width = 8

    def __init__(self, q: int) -> None:
        k = q.bit_length() - 1
        if q != 1 << k or not 1 <= k <= 64:
            raise ParameterError(f"U64Ring needs q = 2^k with 1 <= k <= 64, got q = {q}")
        self.q = q
        self.k = k
        self.mask = np.uint64((1 << k) - 1)

    def zeros(self, shape: tuple[int, ...]) -> Elems:
        return np.zeros(shape, dtype=np.uint64)

    def from_signed(self, x: I64) -> Elems:
        return np.asarray(x, dtype=np.int64).astype(np.uint64) & self.mask

    def from_ints(self, values: object) -> Elems:
        arr = np.array(values, dtype=object)
        flat = [int(v) % self.q for v in arr.reshape(-1)]
        return np.array(flat, dtype=np.uint64).reshape(arr.shape)

    def to_ints(self, x: Elems) -> npt.NDArray[np.object_]:
        return np.vectorize(int, otypes=[object])(x) if x.size else x.astype(object)

    def uniform(self, shape: tuple[int, ...], rng: CryptoRng) -> Elems:
        x = keystream(rng, math.prod(shape), 8).astype(np.uint64, copy=False)
        x &= self.mask
        return x.reshape(shape)

    def add(self, a: Elems, b: Elems) -> Elems:
        if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
            return (a + b) & self.mask
        with np.errstate(over="ignore"):  # two scalars (one ciphertext's b and A·sk)
            return (a + b) & self.mask

    def sub(self, a: Elems, b: Elems) -> Elems:
        if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
            return (a - b) & self.mask
        with np.errstate(over="ignore"):
            return (a - b) & self.mask

    def mul_small(self, x: Elems, s: I64 | int) -> Elems:
        # (s_u is an array, so the product is array arithmetic: it wraps without a warning)
        s_u = np.asarray(s, dtype=np.int64).astype(np.uint64)
        return (x * s_u) & self.mask

    def dot(self, a: Elems, key: Elems | I64, small_key: bool) -> Elems:
        k = np.asarray(key).astype(np.uint64) if small_key else key
        return np.matmul(a, k) & self.mask

    def muladd_small(self, x: Elems, g: Elems, s: I64 | int) -> Elems:
        gs = g * np.asarray(s, dtype=np.int64).astype(np.uint64)  # array arithmetic
        if isinstance(x, np.ndarray) or isinstance(gs, np.ndarray):
            return (x + gs) & self.mask
        with np.errstate(over="ignore"):
            return (x + gs) & self.mask

    def prepare_key(self, key: Elems | I64, small: bool) -> U64Key:
        # Signed small keys wrap to their residues mod 2^64, which is all matmul needs.
        k = np.asarray(key).astype(np.uint64) if small else np.asarray(key, dtype=np.uint64)
        return U64Key(k)

    def dot_prepared(self, a: Elems, plan: U64Key) -> Elems:
        return np.matmul(a, plan.key) & self.mask

    def enc_rows(
        self,
        shape: tuple[int, ...],
        n: int,
        plan: U64Key,
        m: I64,
        lscale: int,
        errors: ErrorSampler,
        rng: CryptoRng,
        compact: bool = False,
    ) -> Elems:
        count = math.prod(shape)
        a = self.uniform((count, n), rng)
        e = np.asarray(errors(count), dtype=np.int64).reshape(count)
        out = np.empty((count, n + 1), dtype=np.uint64)
        out[:, 1:] = a
        # Every step is a ring operation mod 2^64, and 2^k divides 2^64: mask once at the end.
        b = np.asarray(m, dtype=np.int64).reshape(count).astype(np.uint64) * np.uint64(lscale)
        b += e.astype(np.uint64)
        b -= np.matmul(a, plan.key)
        out[:, 0] = b & self.mask
        return out.reshape((*shape, n + 1))

    def digits(self, x: Elems, base: int, count: int, balanced: bool) -> I64:
        shape = x.shape
        out = np.empty((*shape, count), dtype=np.int64)
        b = np.uint64(base)
        if base & (base - 1) == 0:
            # Power-of-two base: digits are bit fields.
            bits = base.bit_length() - 1
            for i in range(count):
                sh = bits * i
                if sh >= 64:
                    out[..., i] = 0
                else:
                    out[..., i] = ((x >> np.uint64(sh)) & (b - np.uint64(1))).astype(np.int64)
        else:
            rem = x.copy()
            for i in range(count):
                out[..., i] = (rem % b).astype(np.int64)
                rem = rem // b
        if balanced:
            balance_digits(out, base, exact_wrap=base**count == self.q)
        return out

    def combine(self, d: I64, m: Elems) -> Elems:
        du = d.astype(np.uint64)[..., None, :]
        return np.matmul(du, m)[..., 0, :] & self.mask

    def round_div(self, x: Elems, lscale: int, p: int) -> tuple[I64, I64]:
        j = lscale.bit_length() - 1
        if lscale != 1 << j or lscale * p != self.q:
            raise ParameterError(f"U64Ring needs L = 2^j with L·p = q; got L = {lscale}, p = {p}")
        xc = self._centred(x)
        a = xc >> np.int64(j)
        r = xc & np.int64(lscale - 1)
        up = (r >= lscale // 2) if j > 0 else np.zeros_like(r, dtype=bool)
        m = a + up
        noise = r - up.astype(np.int64) * lscale
        m = np.where(2 * m >= p, m - p, m) if p > 1 else m
        return m.astype(np.int64), noise.astype(np.int64)

    def _centred(self, x: Elems) -> I64:
        if self.k == 64:
            return x.view(np.int64)
        s = x.astype(np.int64)
        return np.where(s >= (1 << (self.k - 1)), s - np.int64(self.q), s)

    def to_bytes(self, x: Elems) -> bytes:
        return np.ascontiguousarray(x, dtype="<u8").tobytes()

    def from_bytes(self, data: bytes, shape: tuple[int, ...], compact: bool = False) -> Elems:
        n = math.prod(shape)
        if len(data) != 8 * n:
            raise ModulusRangeError(f"expected {8 * n} bytes for shape {shape}, got {len(data)}")
        x = np.frombuffer(data, dtype="<u8").reshape(shape)
        if not compact:
            x = x.astype(np.uint64)
        if self.k < 64:
            bad = x >= np.uint64(self.q)
            if bad.any():
                idx = int(np.flatnonzero(bad)[0])
                raise ModulusRangeError(
                    f"entry {idx} = {int(x.reshape(-1)[idx])} lies outside Z_q, q = {self.q}"
                )
        return x

    def check(self, x: Elems) -> None:
        if not isinstance(x, np.ndarray) or x.dtype != np.uint64:
            raise ModulusRangeError("U64Ring elements must be a uint64 numpy array")

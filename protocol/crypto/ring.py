"""Exact vectorised arithmetic in Z_q: the two paths behind one API.

* :class:`U64Ring` — q = 2^k with k <= 64: one ``uint64`` per entry, native wraparound.
* :class:`LimbRing` — any q (powers of ten, 2^96, 2^128, ...): 16-bit limbs held in ``int64``
  (shape ``(..., K)``, little-endian), products through float64 BLAS where they stay below 2^53,
  exact reduction by folding high limbs with a table of 2^(16t) mod q and a final
  float-estimated quotient corrected by exact comparison.

Elements are canonical representatives in [0, q). Python-object arrays appear only in
``from_ints``/``to_ints``, which exist for tests, vectors and diagnostics, never for hot paths.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Final

import numpy as np
import numpy.typing as npt

from protocol.crypto.errors import ModulusRangeError, ParameterError
from protocol.crypto.rng import CryptoRng

I64 = npt.NDArray[np.int64]
Elems = npt.NDArray  # uint64 (U64Ring) or int64 limbs (LimbRing)

LIMB_BITS: Final = 16
LIMB_MASK: Final = (1 << LIMB_BITS) - 1
_PAD: Final = 3  # spare limbs so that carries of values < 2^62 never overflow


def _int_limbs(value: int, count: int) -> list[int]:
    """Little-endian 16-bit limbs of a non-negative Python int."""
    return [(value >> (LIMB_BITS * t)) & LIMB_MASK for t in range(count)]


class Ring(ABC):
    """Z_q with vectorised operations on arrays of canonical representatives."""

    q: int
    #: bytes per entry on the wire (little-endian unsigned)
    width: int
    #: trailing axes an element array has beyond its logical shape (0 or 1)
    extra_dims: int

    def shape(self, x: Elems) -> tuple[int, ...]:
        """Logical shape of an element array."""
        return tuple(x.shape[: x.ndim - self.extra_dims])

    @abstractmethod
    def zeros(self, shape: tuple[int, ...]) -> Elems: ...

    @abstractmethod
    def from_signed(self, x: I64) -> Elems:
        """Reduce signed 64-bit integers into Z_q."""

    @abstractmethod
    def from_ints(self, values: object) -> Elems:
        """Reduce (nested sequences of) Python ints into Z_q — slow, not for hot paths."""

    @abstractmethod
    def to_ints(self, x: Elems) -> npt.NDArray[np.object_]:
        """Canonical representatives in [0, q) as Python ints — slow, not for hot paths."""

    @abstractmethod
    def uniform(self, shape: tuple[int, ...], rng: CryptoRng) -> Elems: ...

    @abstractmethod
    def add(self, a: Elems, b: Elems) -> Elems: ...

    @abstractmethod
    def sub(self, a: Elems, b: Elems) -> Elems: ...

    @abstractmethod
    def mul_small(self, x: Elems, s: I64 | int) -> Elems:
        """x·s mod q for signed 64-bit multipliers s (broadcast against x's logical shape)."""

    @abstractmethod
    def dot(self, a: Elems, key: Elems | I64, small_key: bool) -> Elems:
        """Σ_n a[..., n]·key[n] mod q over the last logical axis of ``a``."""

    @abstractmethod
    def digits(self, x: Elems, base: int, count: int, balanced: bool) -> I64:
        """Digits d (..., count) with Σ d_i·base^i ≡ x (mod q)."""

    @abstractmethod
    def combine(self, d: I64, m: Elems) -> Elems:
        """Σ_r d[..., r]·m[..., r, c] mod q: the digit–matrix product of ×_C."""

    @abstractmethod
    def round_div(self, x: Elems, lscale: int, p: int) -> tuple[I64, I64]:
        """Centre x mod q, then m = ⌈x/L⌋ (half up) centred in Z_p, and the noise x − L·m."""

    @abstractmethod
    def to_bytes(self, x: Elems) -> bytes: ...

    @abstractmethod
    def from_bytes(self, data: bytes, shape: tuple[int, ...]) -> Elems:
        """Parse little-endian entries of ``width`` bytes, refusing any entry >= q."""

    def check(self, x: Elems) -> None:
        """Raise if ``x`` is not an element array of this ring (dtype, trailing axis)."""


class U64Ring(Ring):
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
        return rng.uint64(math.prod(shape)).reshape(shape) & self.mask

    def add(self, a: Elems, b: Elems) -> Elems:
        return (a + b) & self.mask

    def sub(self, a: Elems, b: Elems) -> Elems:
        return (a - b) & self.mask

    def mul_small(self, x: Elems, s: I64 | int) -> Elems:
        s_u = np.asarray(s, dtype=np.int64).astype(np.uint64)
        return (x * s_u) & self.mask

    def dot(self, a: Elems, key: Elems | I64, small_key: bool) -> Elems:
        k = np.asarray(key).astype(np.uint64) if small_key else key
        return np.matmul(a, k) & self.mask

    def digits(self, x: Elems, base: int, count: int, balanced: bool) -> I64:
        shape = x.shape
        out = np.empty((*shape, count), dtype=np.int64)
        rem = x.copy()
        b = np.uint64(base)
        for i in range(count):
            out[..., i] = (rem % b).astype(np.int64)
            rem = rem // b
        if balanced:
            _balance(out, base, exact_wrap=base**count == self.q)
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

    def from_bytes(self, data: bytes, shape: tuple[int, ...]) -> Elems:
        n = math.prod(shape)
        if len(data) != 8 * n:
            raise ModulusRangeError(f"expected {8 * n} bytes for shape {shape}, got {len(data)}")
        x = np.frombuffer(data, dtype="<u8").astype(np.uint64).reshape(shape)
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


def _balance(d: I64, base: int, exact_wrap: bool) -> None:
    """Turn unsigned digits into balanced ones in [-⌊base/2⌋, ⌈base/2⌉) in place, carrying up."""
    half = (base + 1) // 2
    carry = np.zeros(d.shape[:-1], dtype=np.int64)
    count = d.shape[-1]
    for i in range(count):
        v = d[..., i] + carry
        if i < count - 1 or exact_wrap:
            # The carry out of the top digit is a multiple of base^count = q ≡ 0: drop it.
            carry = (v >= half).astype(np.int64)
            v = v - carry * base
        d[..., i] = v


class LimbRing(Ring):
    """Z_q for arbitrary q on 16-bit limbs (power-of-two q takes a masking fast path)."""

    extra_dims = 1

    def __init__(self, q: int) -> None:
        if q < 2:
            raise ParameterError(f"q must be >= 2, got {q}")
        self.q = q
        self.K = max(1, ((q - 1).bit_length() + LIMB_BITS - 1) // LIMB_BITS)
        self.width = 2 * self.K
        self.pow2 = q & (q - 1) == 0
        self.q_limbs = np.array(_int_limbs(q, self.K + 1), dtype=np.int64)  # q may be 2^(16K)
        self.top_mask = np.int64(LIMB_MASK)
        if self.pow2:
            k = q.bit_length() - 1
            rem_bits = k - LIMB_BITS * (self.K - 1)
            self.top_mask = np.int64((1 << rem_bits) - 1)
        # 2^(16t) mod q for every limb position a reduction may meet.
        self._tmax = 2 * self.K + 2 * _PAD + 8
        self.table = np.array(
            [_int_limbs(pow(2, LIMB_BITS * t, q), self.K) for t in range(self._tmax)],
            dtype=np.float64,
        )
        self.limb_weights = np.array(
            [2.0 ** (LIMB_BITS * t) for t in range(self._tmax)], dtype=np.float64
        )
        self.q_float = float(q)
        self.q_low64 = np.uint64(q % (1 << 64))
        self.half_ceil = (q + 1) // 2

    # -- representation helpers ------------------------------------------------------------
    @staticmethod
    def _normalize(x: I64) -> I64:
        """Carry-propagate so every limb but the last is in [0, 2^16); the last keeps sign."""
        x = x.copy()
        for t in range(x.shape[-1] - 1):
            c = x[..., t] >> LIMB_BITS
            x[..., t] &= LIMB_MASK
            x[..., t + 1] += c
        return x

    def _pad(self, x: I64, total: int) -> I64:
        if x.shape[-1] >= total:
            return x
        pad = np.zeros((*x.shape[:-1], total - x.shape[-1]), dtype=np.int64)
        return np.concatenate([x, pad], axis=-1)

    def _canon_small(self, x: I64) -> I64:
        """Canonicalise a limb vector whose value lies in (-q, 2q)."""
        x = self._normalize(self._pad(x, self.K + 1))
        if self.pow2:
            return self._mask_pow2(x)
        neg = x[..., -1] < 0
        if neg.any():
            x = self._normalize(x + neg[..., None] * self._pad(self.q_limbs, x.shape[-1]))
        d = self._normalize(x - self._pad(self.q_limbs, x.shape[-1]))
        ge = d[..., -1] >= 0  # no borrow out of the top: x >= q
        x = np.where(ge[..., None], d, x)
        return np.ascontiguousarray(x[..., : self.K])

    def _mask_pow2(self, x: I64) -> I64:
        out = np.ascontiguousarray(x[..., : self.K])
        out[..., -1] &= self.top_mask
        return out

    def _reduce(self, x: I64) -> I64:
        """Canonicalise arbitrary signed limb vectors (|limb| < 2^62) into [0, q)."""
        x = self._normalize(self._pad(x, x.shape[-1] + _PAD))
        if self.pow2:
            return self._mask_pow2(x)
        K = self.K
        while x.shape[-1] > K + 1:
            high = x[..., K:].astype(np.float64)
            folded = high @ self.table[K : x.shape[-1]]
            low = x[..., :K] + folded.astype(np.int64)
            x = self._normalize(self._pad(low, K + _PAD))
            # Trim limbs that are zero everywhere so the loop ends.
            nz = np.flatnonzero(np.any(x != 0, axis=tuple(range(x.ndim - 1))))
            keep = max(K + 1, int(nz[-1]) + 1 if nz.size else K + 1)
            if keep >= x.shape[-1]:
                break
            x = x[..., :keep]
        # Value now < ~2^(16(K+1)): subtract ⌊value/q⌋·q estimated in float, then fix by ±q.
        n = x.shape[-1]
        approx = x.astype(np.float64) @ self.limb_weights[:n]
        k = np.floor(approx / self.q_float).astype(np.int64)
        x = x - k[..., None] * self._pad(self.q_limbs, n)
        x = self._normalize(self._pad(x, n + 1))
        for _ in range(2):
            neg = x[..., -1] < 0
            x = self._normalize(x + neg[..., None] * self._pad(self.q_limbs, x.shape[-1]))
            d = self._normalize(x - self._pad(self.q_limbs, x.shape[-1]))
            x = np.where((d[..., -1] >= 0)[..., None], d, x)
        return np.ascontiguousarray(x[..., :K])

    # -- Ring API -------------------------------------------------------------------------
    def zeros(self, shape: tuple[int, ...]) -> Elems:
        return np.zeros((*shape, self.K), dtype=np.int64)

    def from_signed(self, x: I64) -> Elems:
        x = np.asarray(x, dtype=np.int64)
        limbs = np.stack([(x >> (LIMB_BITS * t)) & LIMB_MASK for t in range(3)] + [x >> 48], -1)
        return self._reduce(limbs)

    def from_ints(self, values: object) -> Elems:
        arr = np.array(values, dtype=object)
        flat = [_int_limbs(int(v) % self.q, self.K) for v in arr.reshape(-1)]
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
        if self.pow2:
            x = rng.uint16(n * self.K).reshape(n, self.K).astype(np.int64)
            x[:, -1] &= self.top_mask
            return x.reshape((*shape, self.K))
        top_bits = (self.q - 1).bit_length() - LIMB_BITS * (self.K - 1)
        top_mask = np.int64((1 << top_bits) - 1)
        got: list[I64] = []
        have = 0
        while have < n:
            m = 2 * (n - have) + 16
            c = rng.uint16(m * self.K).reshape(m, self.K).astype(np.int64)
            c[:, -1] &= top_mask
            d = self._normalize(self._pad(c, self.K + 1) - self.q_limbs)
            ok = c[d[:, -1] < 0]  # exact rejection: keep candidates < q
            got.append(ok)
            have += ok.shape[0]
        return np.concatenate(got)[:n].reshape((*shape, self.K))

    def add(self, a: Elems, b: Elems) -> Elems:
        return self._canon_small(a + b)

    def sub(self, a: Elems, b: Elems) -> Elems:
        return self._canon_small(a - b)

    def mul_small(self, x: Elems, s: I64 | int) -> Elems:
        s = np.asarray(s, dtype=np.int64)
        s_limbs = [(s >> (LIMB_BITS * t)) & LIMB_MASK for t in range(3)] + [s >> 48]
        shape = np.broadcast_shapes(x.shape[:-1], s.shape)
        out = np.zeros((*shape, self.K + 4), dtype=np.int64)
        xb = np.broadcast_to(x, (*shape, self.K))
        for j, sj in enumerate(s_limbs):
            out[..., j : j + self.K] += xb * np.asarray(sj)[..., None]
        return self._reduce(out)

    def dot(self, a: Elems, key: Elems | I64, small_key: bool) -> Elems:
        af = np.swapaxes(a, -1, -2).astype(np.float64)  # (..., K, N)
        if small_key:
            prod = af @ np.asarray(key, dtype=np.float64)  # (..., K): |Σ| < N·2^16·|key|
            return self._reduce(prod.astype(np.int64))
        kf = np.asarray(key, dtype=np.float64)  # (N, K)
        p = af @ kf  # (..., K, K), entries < N·2^32 < 2^53
        K = self.K
        out = np.zeros((*p.shape[:-2], 2 * K), dtype=np.int64)
        pi = p.astype(np.int64)
        for i in range(K):
            out[..., i : i + K] += pi[..., i, :]
        return self._reduce(out)

    def digits(self, x: Elems, base: int, count: int, balanced: bool) -> I64:
        c = max(1, int((62 - LIMB_BITS) / math.log2(base)))
        while base**c * (1 << LIMB_BITS) >= 1 << 62:
            c -= 1
        chunk = base**c
        rem = x.copy()
        n_chunks = -(-count // c)
        parts = []
        pows = np.array([base**i for i in range(c)], dtype=np.int64)
        for _ in range(n_chunks):
            r = np.zeros(x.shape[:-1], dtype=np.int64)
            for t in range(self.K - 1, -1, -1):
                cur = (r << LIMB_BITS) + rem[..., t]
                rem[..., t] = cur // chunk
                r = cur % chunk
            parts.append((r[..., None] // pows) % base)
        d = np.concatenate(parts, axis=-1)[..., :count].copy()
        if balanced:
            _balance(d, base, exact_wrap=base**count == self.q)
        return d

    def combine(self, d: I64, m: Elems) -> Elems:
        mf = m if m.dtype == np.float64 else m.astype(np.float64)
        shape = mf.shape  # (..., R, C, K)
        r, c, k = shape[-3:]
        prod = d.astype(np.float64)[..., None, :] @ mf.reshape((*shape[:-3], r, c * k))
        return self._reduce(prod[..., 0, :].reshape((*shape[:-3], c, k)).astype(np.int64))

    def round_div(self, x: Elems, lscale: int, p: int) -> tuple[I64, I64]:
        if lscale >= 1 << 60 or (p > 1 << 52 and self.q >= 1 << 112):
            raise ParameterError(
                f"exact Dec on the limb path needs L < 2^60 and (p <= 2^52 or q < 2^112); "
                f"got L = {lscale}, p = {p}"
            )
        hi = self._normalize(
            self._pad(x - np.array(_int_limbs(self.half_ceil, self.K)), self.K + 1)
        )
        flag = (hi[..., -1] >= 0).astype(np.int64)  # x >= q/2: centred value is x − q
        approx = x.astype(np.float64) @ self.limb_weights[: self.K] - flag * self.q_float
        m = np.floor(approx / float(lscale) + 0.5).astype(np.int64)
        # The true residual is small, so computing it mod 2^64 is exact.
        xl = np.zeros(x.shape[:-1], dtype=np.uint64)
        for t in range(min(4, self.K)):
            xl += x[..., t].astype(np.uint64) << np.uint64(LIMB_BITS * t)
        lu = np.uint64(lscale)
        r = (xl - flag.astype(np.uint64) * self.q_low64 - m.astype(np.uint64) * lu).view(np.int64)
        # m's float estimate is off by up to p·2^-52; one exact correction step removes that.
        delta = np.floor(r.astype(np.float64) / float(lscale) + 0.5).astype(np.int64)
        m = m + delta
        r = r - delta * np.int64(lscale)
        for _ in range(2):
            up = 2 * r >= lscale
            m = m + up
            r = r - up * lscale
            down = 2 * r < -lscale
            m = m - down
            r = r + down * lscale
        m = np.where(2 * m >= p, m - p, m)
        return m.astype(np.int64), r.astype(np.int64)

    def to_bytes(self, x: Elems) -> bytes:
        return np.ascontiguousarray(x, dtype="<u2").tobytes()

    def from_bytes(self, data: bytes, shape: tuple[int, ...]) -> Elems:
        n = math.prod(shape)
        if len(data) != self.width * n:
            raise ModulusRangeError(
                f"expected {self.width * n} bytes for shape {shape}, got {len(data)}"
            )
        x = np.frombuffer(data, dtype="<u2").astype(np.int64).reshape((*shape, self.K))
        d = self._normalize(self._pad(x, self.K + 1) - self.q_limbs)
        bad = d[..., -1] >= 0
        if bad.any():
            idx = int(np.flatnonzero(bad.reshape(-1))[0])
            value = self.to_ints(x.reshape(-1, self.K)[idx : idx + 1])[0]
            raise ModulusRangeError(f"entry {idx} = {value} lies outside Z_q, q = {self.q}")
        return x

    def check(self, x: Elems) -> None:
        if not isinstance(x, np.ndarray) or x.dtype != np.int64 or x.shape[-1:] != (self.K,):
            raise ModulusRangeError(f"LimbRing elements must be int64 arrays (..., {self.K})")


def make_ring(q: int, prefer_limbs: bool = False) -> Ring:
    """The fastest exact ring for q: uint64 wraparound for 2^k <= 2^64, limbs otherwise."""
    if not prefer_limbs and q & (q - 1) == 0 and 2 <= q <= 1 << 64:
        return U64Ring(q)
    return LimbRing(q)

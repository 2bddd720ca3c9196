"""Exact vectorised arithmetic in Z_q: the two paths behind one API.

* :class:`U64Ring` — q = 2^k with k <= 64: one ``uint64`` per entry, native wraparound.
* :class:`LimbRing` — any q (powers of ten, 2^96, 2^128, ...): 16-bit limbs held in ``int64``
  (shape ``(..., K)``, little-endian), products through float64 BLAS where they stay below 2^53,
  exact reduction by folding limbs with a table of 2^(16t) mod q (one matrix product) and a
  float-estimated quotient whose rare off-by-one is corrected by exact comparison.

Elements are canonical representatives in [0, q). Python-object arrays appear only in
``from_ints``/``to_ints``, which exist for tests, vectors and diagnostics, never for hot paths.

Besides the element-wise API, each ring offers fused forms of the scheme's hot paths (used by
:mod:`protocol.crypto.lwe`): a per-key plan (:meth:`Ring.prepare_key`), whole-row encryption
(:meth:`Ring.enc_rows`), phase and rounding in one pass (:meth:`Ring.phase_round`) and a packed
Enc2 matrix for ×_C (:meth:`Ring.pack_matrix`, :meth:`Ring.combine_packed`). They return
exactly what the element-wise composition returns and draw the same keystream bytes.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

from protocol.crypto import kernels
from protocol.crypto.errors import ModulusRangeError, ParameterError
from protocol.crypto.rng import CryptoRng

I64 = npt.NDArray[np.int64]
F64 = npt.NDArray[np.float64]
U16 = npt.NDArray[np.uint16]
Elems = npt.NDArray  # uint64 (U64Ring) or int64 limbs (LimbRing)

LIMB_BITS: Final = 16
LIMB_MASK: Final = (1 << LIMB_BITS) - 1
_WORD_MASK: Final = (1 << 32) - 1
#: float64 holds every integer of magnitude below 2^53 exactly
_EXACT: Final = 1 << 53
#: keystream bytes per CryptoRng call: reads up to ~256 kB reuse malloc's arena instead of
#: fresh pages, which reads the same stream 2–3× faster than one large call
_RNG_CHUNK: Final = 1 << 17
#: float64 elements per block when converting operands of a matrix product (512 kB)
_MATMUL_BLOCK: Final = 1 << 16
#: draws ``count`` noise values; enc_rows calls it after drawing A (Enc's keystream order)
ErrorSampler = Callable[[int], I64]


def _int_limbs(value: int, count: int) -> list[int]:
    """Little-endian 16-bit limbs of a non-negative Python int."""
    return [(value >> (LIMB_BITS * t)) & LIMB_MASK for t in range(count)]


def _n_limbs(value: int) -> int:
    """Number of 16-bit limbs of a non-negative Python int (at least 1)."""
    return max(1, -(-value.bit_length() // LIMB_BITS))


def _keystream(rng: CryptoRng, count: int, itemsize: int) -> npt.NDArray:
    """``count`` little-endian words of ``itemsize`` bytes, exactly as one large read gives."""
    dtype = np.dtype(f"<u{itemsize}")
    if count * itemsize <= _RNG_CHUNK:
        return np.frombuffer(rng.bytes(count * itemsize), dtype=dtype).copy()
    out = np.empty(count, dtype=dtype)
    step = _RNG_CHUNK // itemsize
    # CTR mode is a stream: consecutive reads are the same bytes as one read of their sum.
    for s in range(0, count, step):
        e = min(count, s + step)
        out[s:e] = np.frombuffer(rng.bytes(itemsize * (e - s)), dtype=dtype)
    return out


def _rows_matmul(src: npt.NDArray, mat: F64) -> F64:
    """``src.astype(float64) @ mat`` for a 2-D ``src``, converting in cache-sized row blocks."""
    rows, width = src.shape
    block = max(1, _MATMUL_BLOCK // max(1, width))
    if rows <= block:
        return np.asarray(src, dtype=np.float64) @ mat
    out = np.empty((rows, mat.shape[1]), dtype=np.float64)
    buf = np.empty((block, width), dtype=np.float64)
    for s in range(0, rows, block):
        e = min(rows, s + block)
        b = buf[: e - s]
        np.copyto(b, src[s:e], casting="unsafe")
        np.matmul(b, mat, out=out[s:e])
    return out


def _digit_pieces(flat: I64, bits: int, dmax: int) -> F64:
    """Digits (..., R) as pieces (..., P, R) of ``bits`` bits, the top one signed: |piece| < 2^bits.

    Products with pieces keep every partial sum of a ×_C below 2^53 (exact in float64);
    :func:`_join_pieces` undoes the split on the integer results.
    """
    n_pieces = 1
    while dmax >> (bits * n_pieces):
        n_pieces += 1
    x = np.empty((*flat.shape[:-1], n_pieces, flat.shape[-1]), dtype=np.float64)
    for i in range(n_pieces - 1):
        x[..., i, :] = (flat >> (bits * i)) & ((1 << bits) - 1)
    x[..., -1, :] = flat >> (bits * (n_pieces - 1))
    return x


def _join_pieces(r: I64, bits: int) -> I64:
    """Σ_i r[..., i, :] · 2^(bits·i): per-piece products (..., P, W) back to one (..., W)."""
    w = r[..., 0, :]
    for i in range(1, r.shape[-2]):
        w += r[..., i, :] << (bits * i)
    return w


def _carry(x: I64) -> I64:
    """Carry-propagate in place: every limb but the last into [0, 2^16), the last keeps sign."""
    for t in range(x.shape[-1] - 1):
        c = x[..., t] >> LIMB_BITS
        x[..., t] &= LIMB_MASK
        x[..., t + 1] += c
    return x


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
    def from_bytes(self, data: bytes, shape: tuple[int, ...], compact: bool = False) -> Elems:
        """Parse little-endian entries of ``width`` bytes, refusing any entry >= q.

        ``compact``: return the storage form of :meth:`compact` as a read-only view of
        ``data`` where the ring can (Enc2 matrices: validated, never copied).
        """

    @abstractmethod
    def check(self, x: Elems) -> None:
        """Raise if ``x`` is not an element array of this ring (dtype, trailing axis)."""

    # -- fused hot paths (defaults compose the element-wise API) ---------------------------
    def muladd_small(self, x: Elems, g: Elems, s: I64 | int) -> Elems:
        """(x + g·s) mod q for signed 64-bit s (broadcast): ``add(x, mul_small(g, s))``."""
        return self.add(x, self.mul_small(g, s))

    def prepare_key(self, key: Elems | I64, small: bool) -> object:
        """A reusable plan for products with one secret key (cache it per key)."""
        return (key, small)

    def dot_prepared(self, a: Elems, plan: object) -> Elems:
        """``dot`` with a key plan from :meth:`prepare_key`."""
        key, small = plan  # type: ignore[misc]
        return self.dot(a, key, small)

    def enc_rows(
        self,
        shape: tuple[int, ...],
        n: int,
        plan: object,
        m: I64,
        lscale: int,
        errors: ErrorSampler,
        rng: CryptoRng,
        compact: bool = False,
    ) -> Elems:
        """Rows [b, A] with b = (−A·sk + L·m + e) mod q for each entry of ``m`` (shape)."""
        count = math.prod(shape)
        a = self.uniform((*shape, n), rng)
        e = np.asarray(errors(count), dtype=np.int64).reshape(shape)
        ask = self.dot_prepared(a, plan)
        lm = self.mul_small(self.from_signed(np.asarray(m, dtype=np.int64)), lscale)
        b = self.sub(self.add(lm, self.from_signed(e)), ask)
        axis = -2 if self.extra_dims else -1
        rows = np.concatenate([np.expand_dims(b, axis), a], axis=axis)
        return self.compact(rows) if compact else rows

    def phase(self, c: Elems, plan: object) -> Elems:
        """(c·s) mod q = b + A·sk for rows c = [b, A] (logical shape (..., N+1))."""
        if self.extra_dims:
            b, a = c[..., 0, :], c[..., 1:, :]
        else:
            b, a = c[..., 0], c[..., 1:]
        return self.add(b, self.dot_prepared(a, plan))

    def phase_round(self, c: Elems, plan: object, lscale: int, p: int) -> tuple[I64, I64]:
        """``round_div(phase(c))``: Dec and the exact noise in one pass."""
        return self.round_div(self.phase(c, plan), lscale, p)

    def compact(self, x: Elems) -> Elems:
        """The storage form of a large, read-mostly element array (Enc2 matrices): x itself."""
        return x

    def mult_cold(self, c: Elems, base: int, count: int, balanced: bool, m: Elems) -> Elems:
        """×_C of every ciphertext of c (..., C) with one Enc2 matrix m (R, C), in one pass.

        For matrices used once (the agent's per-step Enc2): no packed form is built.
        """
        lead = self.shape(c)[:-1]
        d = self.digits(c, base, count, balanced)  # (..., C, l)
        flat = np.swapaxes(d, -1, -2).reshape((-1, d.shape[-1] * d.shape[-2]))
        out = self.combine(flat, m)
        return out.reshape((*lead, *out.shape[1:]))

    def mult_cold_many(
        self,
        cs: Sequence[Elems],
        base: int,
        count: int,
        balanced: bool,
        ms: Sequence[Elems],
    ) -> list[Elems]:
        """``mult_cold(cs[i], …, ms[i])`` for every i; fused where the ring can."""
        return [self.mult_cold(c, base, count, balanced, m) for c, m in zip(cs, ms, strict=True)]

    @property
    def prefers_packed(self) -> bool:
        """Whether a long-lived ×_C matrix is worth a packed copy (else it is read as is)."""
        return True

    def pack_matrix(self, m: Elems, digit_max: int, n_digits: int) -> object | None:
        """A ×_C-ready form of an Enc2 matrix (..., R, C) for |digits| <= digit_max, or None."""
        return None

    def combine_packed(self, d: I64, packed: object) -> Elems:
        """``combine`` against a packed matrix, d as ``digits`` returns it: (..., C, l)."""
        raise NotImplementedError

    def mult_packed(self, c: Elems, base: int, count: int, balanced: bool, packed: object) -> Elems:
        """×_C: ``combine_packed(digits(c), packed)``, fused where the ring can."""
        return self.combine_packed(self.digits(c, base, count, balanced), packed)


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
        x = _keystream(rng, math.prod(shape), 8).astype(np.uint64, copy=False)
        x &= self.mask
        return x.reshape(shape)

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

    def muladd_small(self, x: Elems, g: Elems, s: I64 | int) -> Elems:
        return (x + g * np.asarray(s, dtype=np.int64).astype(np.uint64)) & self.mask

    def prepare_key(self, key: Elems | I64, small: bool) -> object:
        # Signed small keys wrap to their residues mod 2^64, which is all matmul needs.
        return np.asarray(key).astype(np.uint64) if small else np.asarray(key, dtype=np.uint64)

    def dot_prepared(self, a: Elems, plan: object) -> Elems:
        return np.matmul(a, plan) & self.mask  # type: ignore[call-overload]

    def enc_rows(
        self,
        shape: tuple[int, ...],
        n: int,
        plan: object,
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
        b -= np.matmul(a, plan)  # type: ignore[call-overload]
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


@dataclass(frozen=True, eq=False)
class _LimbKey:
    """Toeplitz (limb-shift) matrices of one key: a row of limbs times it is A·sk, unreduced."""

    #: (N·K, T16) for rows of 16-bit limbs; output column t has weight 2^(16t)
    s16: F64
    #: |output| < 2^bits16
    bits16: int
    #: (N·K/2, K/2) for rows of 32-bit words (small keys, even K), output column w at 2^(32w)
    s32: F64 | None
    bits32: int


@dataclass(frozen=True, eq=False)
class _Packed:
    """An Enc2 matrix (..., R, C, K) as 32-bit words in float64, transposed."""

    #: (..., C·K32, R), rows in entry-major order (entry j, digit i) like digits()
    words: F64
    data: I64
    rows: int
    cols: int
    #: digits pieces of ``piece_bits`` keep every partial sum of d·M below 2^53
    piece_bits: int


class LimbRing(Ring):
    """Z_q for arbitrary q on 16-bit limbs (power-of-two q takes a masking fast path)."""

    extra_dims = 1

    def __init__(self, q: int) -> None:
        if q < 2:
            raise ParameterError(f"q must be >= 2, got {q}")
        self.q = q
        self.K = _n_limbs(q - 1)
        K = self.K
        self.width = 2 * K
        self.pow2 = q & (q - 1) == 0
        self.q_limbs = np.array(_int_limbs(q, K + 1), dtype=np.int64)  # q may be 2^(16K)
        self._qk = np.ascontiguousarray(self.q_limbs[:K])
        self._qk_list = [int(v) for v in self._qk]
        self._full = q == 1 << (LIMB_BITS * K)  # every K-limb vector lies below q
        # 32-bit words per element (×_C products run on words: half the floats of limbs)
        self.K32 = -(-K // 2)
        self.top_mask = np.int64(LIMB_MASK)
        self._top32 = np.int64(_WORD_MASK)
        if self.pow2:
            k = q.bit_length() - 1
            self.top_mask = np.int64((1 << (k - LIMB_BITS * (K - 1))) - 1)
            self._top32 = np.int64((1 << (k - 32 * (self.K32 - 1))) - 1)
        # Uniform sampling draws the top limb to the bit length of q − 1, then rejects >= q.
        top_bits = (q - 1).bit_length() - LIMB_BITS * (K - 1)
        self._draw_top = (1 << max(top_bits, 0)) - 1
        tmax = 2 * K + 14
        self.table = np.array(
            [_int_limbs(pow(2, LIMB_BITS * t, q), K) for t in range(tmax)], dtype=np.float64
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
                _int_limbs(pow(2, LIMB_BITS * (s + t), self.q), self.K)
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
        _carry(r)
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
        _carry(sub)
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
            _carry(x)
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
            rows = [_int_limbs(pow(2, LIMB_BITS * t, self.q), self.K) for t in range(n)]
            w = np.array(rows, dtype=np.int64).reshape(n, self.K)
            self._table_cache[n] = w
        return w

    def _canon_small(self, z: I64) -> I64:
        """Canonicalise limb vectors (a fresh array) whose value lies in (−q, 2q)."""
        lead = z.shape[:-1]
        x = z.reshape(-1, self.K)
        _carry(x)
        if self.pow2:
            x[:, -1] &= self.top_mask
            return x.reshape((*lead, self.K))
        corr = self._ge_q(x).astype(np.int64) - (x[:, -1] < 0)
        if corr.any():
            x -= corr[:, None] * self._qk
            _carry(x)
        return x.reshape((*lead, self.K))

    # -- sampling ---------------------------------------------------------------------------
    def _uniform_u16(self, n: int, rng: CryptoRng) -> U16:
        """n uniform elements as uint16 limbs (n, K), drawing exactly what ``uniform`` draws."""
        K = self.K
        if self.pow2:
            x = _keystream(rng, n * K, 2).reshape(n, K)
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
            block = max(1, _RNG_CHUNK // (2 * K))
            for s in range(0, m, block):
                cnt = min(block, m - s)
                c = np.frombuffer(rng.bytes(2 * K * cnt), dtype="<u2").reshape(cnt, K)
                ok = np.compress(self._below_q_u16(c), c, axis=0)
                ok[:, -1] &= np.uint16(tm)
                got.append(ok)
                have += ok.shape[0]
        return (got[0] if len(got) == 1 else np.concatenate(got))[:n]

    # -- Ring API -------------------------------------------------------------------------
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
        pieces = _n_limbs(smax)  # signed top piece: |s >> 16(P−1)| <= 2^16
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

    # -- keys and products ------------------------------------------------------------------
    def prepare_key(self, key: Elems | I64, small: bool) -> _LimbKey:
        K = self.K
        if small:
            s = np.asarray(key, dtype=np.int64).reshape(-1)
            n = s.shape[0]
            smax = max(int(s.max()), -int(s.min())) if n else 0
            bound16 = n * LIMB_MASK * smax
            if bound16 < _EXACT:
                s16 = np.zeros((n, K, K), dtype=np.float64)
                for i in range(K):
                    s16[:, i, i] = s
                s32: F64 | None = None
                bound32 = n * _WORD_MASK * smax
                if K % 2 == 0 and bound32 < _EXACT:
                    s32 = np.zeros((n, K // 2, K // 2), dtype=np.float64)
                    for w in range(K // 2):
                        s32[:, w, w] = s
                    s32 = s32.reshape(n * K // 2, K // 2)
                return _LimbKey(
                    s16.reshape(n * K, K), bound16.bit_length() + 1, s32, bound32.bit_length() + 1
                )
            key = self.from_signed(s)  # too large for the small-key products: use limbs
        sk = np.asarray(key, dtype=np.int64)
        n = sk.shape[0]
        big = np.zeros((n, K, 2 * K - 1), dtype=np.float64)
        for i in range(K):
            big[:, i, i : i + K] = sk
        bound = n * K * LIMB_MASK * LIMB_MASK  # < 2^53 for N·K < 2^21
        if bound >= _EXACT:
            raise ParameterError(f"key of length {n} is too long for exact limb products")
        return _LimbKey(big.reshape(n * K, 2 * K - 1), bound.bit_length() + 1, None, 0)

    def _key_product(self, a: Elems, plan: _LimbKey) -> tuple[F64, int]:
        """Unreduced A·sk (M, T) as exact floats, for rows a (..., N, K), and its bit bound."""
        n, K = a.shape[-2:]
        rows = a.reshape(-1, n * K)  # a view even for the A part of [b, A] rows
        return _rows_matmul(rows, plan.s16), plan.bits16

    def dot(self, a: Elems, key: Elems | I64, small_key: bool) -> Elems:
        return self.dot_prepared(a, self.prepare_key(key, small_key))

    def dot_prepared(self, a: Elems, plan: object) -> Elems:
        assert isinstance(plan, _LimbKey)
        p, bits = self._key_product(a, plan)
        return self._reduce(p.astype(np.int64), bits).reshape((*a.shape[:-2], self.K))

    def _lme_matrix(self, lscale: int) -> F64:
        """(4, T0): the 16-bit pieces of m times it are L·m as limbs (Toeplitz of L's limbs)."""
        mat = self._lme_cache.get(lscale)
        if mat is None:
            ll = _int_limbs(lscale, _n_limbs(lscale))
            mat = np.zeros((4, 4 + len(ll) - 1), dtype=np.float64)
            for s in range(4):
                mat[s, s : s + len(ll)] = ll
            self._lme_cache[lscale] = mat
        return mat

    def enc_rows(
        self,
        shape: tuple[int, ...],
        n: int,
        plan: object,
        m: I64,
        lscale: int,
        errors: ErrorSampler,
        rng: CryptoRng,
        compact: bool = False,
    ) -> Elems:
        assert isinstance(plan, _LimbKey)
        K = self.K
        count = math.prod(shape)
        # Enc2 masks are written straight into their uint16 storage form (no int64 copy).
        out = np.empty((count, n + 1, K), dtype=np.uint16 if compact else np.int64)
        use32 = plan.s32 is not None
        if self.pow2:
            p = self._stream_rows(count, n, plan, rng, out)
            e = np.asarray(errors(count), dtype=np.int64).reshape(count)
        else:
            a16 = self._uniform_u16(count * n, rng)  # same draws as uniform((*shape, n))
            e = np.asarray(errors(count), dtype=np.int64).reshape(count)
            out[:, 1:, :] = a16.reshape(count, n, K)
            flat = a16.reshape(count, n * K)
            p = (
                _rows_matmul(flat.view(np.uint32), plan.s32)
                if use32
                else _rows_matmul(flat, plan.s16)
            )
        # z = e + L·m − A·sk as exact float limbs; L·m from 16-bit pieces of m (< 2^35).
        m = np.asarray(m, dtype=np.int64).reshape(count)
        lm = self._lme_matrix(lscale) if m.any() else None
        cols = max(K if use32 else p.shape[1], lm.shape[1] if lm is not None else 1)
        if use32:
            # Output column w of the word product has weight 2^(32w): limb position 2w.
            z = np.zeros((count, cols), dtype=np.float64)
            np.negative(p, out=z[:, 0 : 2 * p.shape[1] : 2])
            bits = plan.bits32
        else:
            z = np.zeros((count, cols), dtype=np.float64)
            np.negative(p, out=z[:, : p.shape[1]])
            bits = plan.bits16
        if lm is not None:
            pieces = m[:, None] >> np.array([0, 16, 32, 48], dtype=np.int64)
            pieces[:, :3] &= LIMB_MASK
            z[:, : lm.shape[1]] += pieces.astype(np.float64) @ lm
            bits = max(bits, 35)
        zi = z.astype(np.int64)
        zi[:, 0] += e  # in int64: |e| < L/2 < 2^59 could exceed float's exact range
        emax = max(int(e.max()), -int(e.min())) if count else 0
        out[:, 0, :] = self._reduce(zi, max(bits, emax.bit_length()) + 1)
        return out.reshape((*shape, n + 1, K))

    def _stream_rows(
        self, count: int, n: int, plan: _LimbKey, rng: CryptoRng, out: npt.NDArray
    ) -> F64:
        """Power-of-two q: draw A block by block into out[:, 1:, :] and multiply by the key.

        Every K-limb vector is a candidate that is kept, so the keystream is read in order
        exactly as ``uniform`` reads it; each block is converted once while still in cache.
        """
        K = self.K
        row_bytes = 2 * n * K
        block = max(1, _RNG_CHUNK // max(1, row_bytes))
        mat = plan.s32 if plan.s32 is not None else plan.s16
        p = np.empty((count, mat.shape[1]), dtype=np.float64)
        fbuf = np.empty((block, mat.shape[0]), dtype=np.float64)
        masked = int(self.top_mask) != LIMB_MASK
        for s in range(0, count, block):
            e = min(count, s + block)
            u = np.frombuffer(rng.bytes(row_bytes * (e - s)), dtype="<u2").reshape(e - s, n, K)
            if masked:
                u = u.copy()
                u[..., -1] &= np.uint16(self.top_mask)
            out[s:e, 1:, :] = u
            src = u.reshape(e - s, n * K)
            f = fbuf[: e - s]
            np.copyto(f, src.view(np.uint32) if plan.s32 is not None else src, casting="unsafe")
            np.matmul(f, mat, out=p[s:e])
        return p

    def phase(self, c: Elems, plan: object) -> Elems:
        assert isinstance(plan, _LimbKey)
        p, bits = self._key_product(c[..., 1:, :], plan)
        p[:, : self.K] += c[..., 0, :].reshape(-1, self.K)
        return self._reduce(p.astype(np.int64), bits + 1).reshape((*c.shape[:-2], self.K))

    def phase_round(self, c: Elems, plan: object, lscale: int, p: int) -> tuple[I64, I64]:
        assert isinstance(plan, _LimbKey)
        self._check_round(lscale, p)
        lead = c.shape[:-2]
        if self.pow2:
            x = self.phase(c, plan).reshape(-1, self.K)
        else:
            pr, bits = self._key_product(c[..., 1:, :], plan)
            pr[:, : self.K] += c[..., 0, :].reshape(-1, self.K)
            y = self._split_fold(pr.astype(np.int64), bits + 1)
            # Any representative works (rounding commutes with adding multiples of q = L·p):
            # subtract the nearest multiple of q so that |x| <= 0.51·q, no exact compare needed.
            j = np.rint((y @ self._wts) / self.q_float).astype(np.int64)
            x = y.astype(np.int64)
            x -= j[:, None] * self._qk
            _carry(x)
        m, e = self._round_core(x, lscale, p)
        return m.reshape(lead), e.reshape(lead)

    # -- digits -----------------------------------------------------------------------------
    def digits(self, x: Elems, base: int, count: int, balanced: bool) -> I64:
        q = self.q
        if base < 2 or count < 1 or base**count < q:
            return self._digits_legacy(x, base, count, balanced)
        lead = x.shape[:-1]
        x2 = x.reshape(-1, self.K)
        # Balanced digits in [half − B, half) are the unsigned digits of x + H minus off,
        # H = off·Σ B^i: the carries of the sequential rule become one exact addition. The
        # top digit is the whole quotient floor((x + H)/B^(l−1)) — reduced mod B only when
        # B^l = q, where the carry out of it is a multiple of q.
        off = base - (base + 1) // 2 if balanced else 0
        wrap = base**count == q
        h = off * (base**count - 1) // (base - 1)
        bound = q - 1 + h
        bits = base.bit_length() - 1
        if base == 1 << bits and LIMB_BITS % bits == 0:
            u = self._add_const(x2, h, _n_limbs(bound))  # uint16 limbs of x + H
            d = self._digits_bits(u, bits, count, keep_carry=not wrap)
        else:
            if off:
                v = self._add_const(x2, h, _n_limbs(bound)).astype(np.int64)
            else:
                v = np.array(x2, dtype=np.int64, copy=True)
            d = self._digits_longdiv(v, bound, base, count)
            if off and wrap:
                d[:, -1] %= base
        if off:
            d -= off
        return d.reshape((*lead, count))

    def _add_const(self, x2: I64, const: int, limbs: int) -> U16:
        """Limbs (M, limbs) of x + const for canonical rows x2 (M, K), via uint64 carries."""
        words = -(-limbs // 4)
        u = np.zeros((x2.shape[0], 4 * words), dtype=np.uint16)
        u[:, : self.K] = x2
        if const:
            w = u.view(np.uint64)
            carry: npt.NDArray[np.uint64] | None = None
            for j in range(words):
                cj = np.uint64((const >> (64 * j)) & ((1 << 64) - 1))
                s = w[:, j] + cj
                last = j == words - 1  # its carry out lies beyond the limbs returned
                c = None if last else s < cj
                if carry is not None:
                    s += carry
                    if c is not None:
                        c |= s < carry
                w[:, j] = s
                carry = None if c is None else c.astype(np.uint64)
        return u[:, :limbs]

    @staticmethod
    def _digits_bits(u: U16, bits: int, count: int, keep_carry: bool) -> I64:
        """Digits 0..count−1 of v (M, T uint16 limbs) in base 2^bits, the top one unreduced.

        v < 2·B^count, so the quotient above digit count−1 is one bit: with ``keep_carry``
        it is added to the top digit, otherwise (the wrap case) dropped.
        """
        rows, T = u.shape
        per = LIMB_BITS // bits
        if per == 1:
            sl = u
        else:
            shifts = np.arange(0, LIMB_BITS, bits, dtype=np.uint16)
            sl = ((u[:, :, None] >> shifts) & ((1 << bits) - 1)).reshape(rows, T * per)
        total = sl.shape[1]
        if total >= count:
            d = sl[:, :count].astype(np.int64)
        else:
            d = np.zeros((rows, count), dtype=np.int64)
            d[:, :total] = sl
        if keep_carry and total > count:
            d[:, -1] += sl[:, count].astype(np.int64) << bits
        return d

    @staticmethod
    def _digits_longdiv(v: I64, bound: int, base: int, count: int) -> I64:
        """Digits 0..count−2 of v (M, T; v <= bound) in base B, and floor(v / B^(count−1))."""
        rows = v.shape[0]
        c_max = max(1, int(47 / math.log2(base)))
        while base**c_max >= 1 << 47:  # chunk·2^16 stays below 2^63
            c_max -= 1
        if kernels.enabled() and base < 1 << 47:
            return kernels.digits_longdiv(v, base, count, c_max)
        d = np.empty((rows, count), dtype=np.int64)
        pos, need = 0, count - 1
        while need > 0 and bound >= 1 << 62:
            c = min(c_max, need)
            chunk = base**c
            T = _n_limbs(bound)
            r = np.zeros(rows, dtype=np.int64)
            for t in range(T - 1, -1, -1):
                qt, r = np.divmod((r << LIMB_BITS) + v[:, t], chunk)
                v[:, t] = qt
            d[:, pos : pos + c] = (r[:, None] // np.array([base**i for i in range(c)])) % base
            pos += c
            need -= c
            bound //= chunk
        val = np.zeros(rows, dtype=np.int64)
        for t in range(_n_limbs(bound)):
            val += v[:, t] << (LIMB_BITS * t)
        while need > 0:
            c = min(c_max, need)
            val, r = np.divmod(val, base**c)
            d[:, pos : pos + c] = (r[:, None] // np.array([base**i for i in range(c)])) % base
            pos += c
            need -= c
        d[:, -1] = val
        return d

    def _digits_legacy(self, x: Elems, base: int, count: int, balanced: bool) -> I64:
        """Digit by digit with carries: any count, including base^count < q (truncated)."""
        c = max(1, int((62 - LIMB_BITS) / math.log2(base)))
        while base**c * (1 << LIMB_BITS) >= 1 << 62:
            c -= 1
        chunk = base**c
        rem = np.array(x, dtype=np.int64, copy=True)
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

    # -- ×_C ----------------------------------------------------------------------------------
    def combine(self, d: I64, m: Elems) -> Elems:
        mf = m if m.dtype == np.float64 else m.astype(np.float64)
        shape = mf.shape  # (..., R, C, K)
        r, c, k = shape[-3:]
        prod = d.astype(np.float64)[..., None, :] @ mf.reshape((*shape[:-3], r, c * k))
        lead = prod.shape[:-2]
        dmax = max(int(d.max()), -int(d.min())) if d.size else 0
        bits = (r * dmax * LIMB_MASK).bit_length() + 1
        z = prod[..., 0, :].reshape((*lead, c, k)).astype(np.int64)
        return self._reduce(z, bits)

    def compact(self, x: Elems) -> U16:
        """Canonical limbs as uint16: a quarter of the memory, and the wire's own layout."""
        return x if x.dtype == np.uint16 else x.astype(np.uint16)

    def mult_cold(self, c: Elems, base: int, count: int, balanced: bool, m: Elems) -> Elems:
        if kernels.enabled():
            return self._kernel_products([c], base, count, balanced, [m])[0]
        rows, cols, K = m.shape[-3:]
        lead = c.shape[:-2]
        d = self.digits(c, base, count, balanced)  # (..., C, l)
        flat = np.swapaxes(d, -1, -2).reshape(-1, rows)  # digit-major: the row order of R
        n_ct = flat.shape[0]
        dmax = max(int(flat.max()), -int(flat.min())) if flat.size else 0
        u = np.ascontiguousarray(m if m.dtype == np.uint16 else m.astype(np.uint16))
        # Two limbs per float halve the conversions, while Σ d·word still fits int64 and
        # one-bit digit pieces keep the float sums exact.
        if K % 2 == 0 and rows * dmax * _WORD_MASK < 1 << 62 and rows * 2 * _WORD_MASK < _EXACT:
            width, vmax = K // 2, _WORD_MASK
            src = u.view(np.uint32).reshape(rows, cols * width)
        else:
            width, vmax = K, LIMB_MASK
            src = u.reshape(rows, cols * K)
            if rows * dmax * vmax >= 1 << 62 or rows * 2 * vmax >= _EXACT:
                raise ParameterError(f"×_C with digits up to {dmax} over {rows} rows overflows")
        # Digit pieces of b bits (top one signed) keep every partial sum below 2^53.
        b = 1
        while rows * (1 << (b + 1)) * vmax < _EXACT:
            b += 1
        x = _digit_pieces(flat, b, dmax)
        n_pieces = x.shape[1]
        xs = x.reshape(n_ct * n_pieces, rows)
        # The matrix is read once, converted to float64 a cache-sized row block at a time.
        span = cols * width
        block = max(1, _MATMUL_BLOCK // max(1, span))
        acc = np.zeros((n_ct * n_pieces, span), dtype=np.float64)
        tmp = np.empty_like(acc)
        buf = np.empty((min(block, rows), span), dtype=np.float64)
        for s in range(0, rows, block):
            e = min(rows, s + block)
            f = buf[: e - s]
            np.copyto(f, src[s:e], casting="unsafe")
            np.matmul(xs[:, s:e], f, out=tmp)
            acc += tmp
        w = _join_pieces(acc.astype(np.int64).reshape(n_ct, n_pieces, span), b)
        bits = (rows * max(dmax, 1) * vmax).bit_length() + 1
        if vmax == _WORD_MASK:
            out = self._from_words32(w.reshape(n_ct, cols, width), bits)
        else:
            out = self._reduce(w.reshape(n_ct, cols, K), bits)
        return out.reshape((*lead, cols, K))

    def mult_cold_many(
        self,
        cs: Sequence[Elems],
        base: int,
        count: int,
        balanced: bool,
        ms: Sequence[Elems],
    ) -> list[Elems]:
        if not cs or not kernels.enabled():
            return super().mult_cold_many(cs, base, count, balanced, ms)
        rows, cols, K = ms[0].shape[-3:]
        if any(m.shape[-3:] != (rows, cols, K) for m in ms) or any(
            c.shape[-2:] != (cols, K) for c in cs
        ):
            return super().mult_cold_many(cs, base, count, balanced, ms)
        return self._kernel_products(cs, base, count, balanced, ms)

    def _kernel_products(
        self,
        cs: Sequence[Elems],
        base: int,
        count: int,
        balanced: bool,
        ms: Sequence[Elems],
    ) -> list[Elems]:
        """×_C of cs[i] (..., C, K) with matrix ms[i] (R, C, K) by the compiled kernels.

        One digit decomposition and one reduction serve every product of the batch: at
        N = 10 a product's own arithmetic is a few µs, and the fixed cost of those two steps
        was most of each ×_C. Limbs are multiplied by digits where they lie.
        """
        rows, cols, K = ms[0].shape[-3:]
        leads = [c.shape[:-2] for c in cs]
        sizes = [math.prod(lead) for lead in leads]
        flats = [c.reshape(-1, cols, K) for c in cs]
        every = flats[0] if len(flats) == 1 else np.concatenate(flats)
        d = self.digits(every, base, count, balanced)  # (M, C, l)
        flat = np.swapaxes(d, -1, -2).reshape(-1, rows)  # digit-major: the row order of R
        dmax = max(int(flat.max()), -int(flat.min())) if flat.size else 0
        # Σ d·limb < R·dmax·2^16 must fit int64.
        if rows * max(dmax, 1) * LIMB_MASK >= 1 << 62:
            raise ParameterError(f"×_C with digits up to {dmax} over {rows} rows overflows")
        w16 = np.empty((flat.shape[0], cols * K), dtype=np.int64)
        at = 0
        for m, size in zip(ms, sizes, strict=True):
            u = np.ascontiguousarray(m if m.dtype == np.uint16 else m.astype(np.uint16))
            w16[at : at + size] = kernels.limb_gemv(
                u.reshape(rows, cols * K), flat[at : at + size], dmax
            )
            at += size
        bits = (rows * max(dmax, 1) * LIMB_MASK).bit_length() + 1
        red = self._reduce(w16.reshape(-1, cols, K), bits)
        out: list[Elems] = []
        at = 0
        for lead, size in zip(leads, sizes, strict=True):
            out.append(red[at : at + size].reshape((*lead, cols, K)))
            at += size
        return out

    @property
    def prefers_packed(self) -> bool:
        # The compiled one-pass product reads the uint16 limbs (4.4 MB per paper-N120 key) at
        # least as fast as BLAS reads a packed float64 copy of twice the size, which would
        # also cost 35 MB per agent at the edge.
        return not kernels.enabled()

    def pack_matrix(self, m: Elems, digit_max: int, n_digits: int) -> _Packed | None:
        rows, cols, K = m.shape[-3:]
        # Σ_r d_r·word < R·digit_max·2^32 must fit int64 once the digit pieces are recombined.
        if rows * max(digit_max, 1) * _WORD_MASK >= 1 << 62 or rows % n_digits:
            return None
        piece_bits = 0
        while rows * (1 << (piece_bits + 1)) * _WORD_MASK < _EXACT:
            piece_bits += 1
        if piece_bits < 4:
            return None
        lead = m.shape[:-3]
        K32 = self.K32
        if K == 2 * K32:
            u = m.astype(np.uint16)
        else:  # pad an odd limb count to whole 32-bit words
            u = np.zeros((*m.shape[:-1], 2 * K32), dtype=np.uint16)
            u[..., :K] = m
        # Rows in entry-major order (entry j, digit i) to match digits()' layout, stored
        # transposed: the product is then a contiguous matrix times a thin one.
        w = u.view(np.uint32).reshape((*lead, n_digits, rows // n_digits, cols * K32))
        wt = np.ascontiguousarray(np.swapaxes(w, -1, -3), dtype=np.float64)
        return _Packed(wt.reshape((*lead, cols * K32, rows)), m, rows, cols, piece_bits)

    def mult_packed(self, c: Elems, base: int, count: int, balanced: bool, packed: object) -> Elems:
        assert isinstance(packed, _Packed)
        rows, cols, K = packed.rows, packed.cols, self.K
        # Base 2^16 with B^l = q = 2^(16K): digit i of an entry is limb i of (entry + H) less
        # off = 2^15, i.e. bytes (lo, hi − 128) — exact pieces, R·2^8·2^32 < 2^53.
        if (
            base != 1 << LIMB_BITS
            or not self._full
            or count != K
            or rows * 255 * _WORD_MASK >= _EXACT
            or c.shape[-2] * count != rows
        ):
            return super().mult_packed(c, base, count, balanced, packed)
        lead = c.shape[:-2]
        x2 = c.reshape(-1, K)
        # (the carry out of limb K−1 of x + H is a multiple of q: it drops)
        u = self._add_const(x2, self._half_digits, K) if balanced else x2.astype(np.uint16)
        pairs = u.view(np.uint8).reshape((*lead, rows, 2))  # (lo, hi) byte of every digit
        x = np.ascontiguousarray(np.swapaxes(pairs, -1, -2), dtype=np.float64)
        if balanced:
            x[..., 1, :] -= 1 << 7
        r = self._packed_product(x, packed)
        w = r[..., 0, :]
        w += r[..., 1, :] << 8
        bits = (rows * LIMB_MASK * _WORD_MASK).bit_length() + 1
        return self._from_words32(w.reshape(-1, cols, self.K32), bits).reshape((*lead, cols, K))

    def combine_packed(self, d: I64, packed: object) -> Elems:
        assert isinstance(packed, _Packed)
        rows, cols, b = packed.rows, packed.cols, packed.piece_bits
        lead = d.shape[:-2]
        flat = d.reshape((*lead, rows))
        dmax = max(int(flat.max()), -int(flat.min())) if flat.size else 0
        if rows * dmax * _WORD_MASK >= 1 << 62:
            digit_major = np.swapaxes(d, -1, -2).reshape((*lead, rows))
            return self.combine(digit_major, packed.data)
        # Pieces of b bits (top one signed) keep each product's partial sums below 2^53.
        ri = self._packed_product(_digit_pieces(flat, b, dmax), packed)
        w = _join_pieces(ri, b).reshape(-1, cols, self.K32)
        bits = (rows * dmax * _WORD_MASK).bit_length() + 1
        return self._from_words32(w, bits).reshape((*lead, cols, self.K))

    @staticmethod
    def _packed_product(x: F64, packed: _Packed) -> I64:
        """x·W as int64 (..., pieces, C·K32) for C-ordered digit pieces x (..., pieces, R)."""
        # W is stored transposed (C·K32, R): with x C-ordered, BLAS streams W once; both the
        # thin right-hand side and a transposed x are up to 2× slower.
        return (x @ np.swapaxes(packed.words, -1, -2)).astype(np.int64)

    def _from_words32(self, w: I64, bits: int) -> I64:
        """Canonical limbs (M, C, K) of 32-bit-word vectors w (M, C, K32), |w| < 2^bits."""
        K, K32 = self.K, self.K32
        if self.pow2:
            for j in range(K32 - 1):
                c = w[..., j] >> 32
                w[..., j] &= _WORD_MASK
                w[..., j + 1] += c
            w[..., -1] &= self._top32
            # Canonical 32-bit words, little-endian: their uint16 halves are the limbs.
            limbs = w.astype(np.uint32).view(np.uint16)[..., :K]
            return limbs.astype(np.int64)
        m_, c_ = w.shape[:2]
        z = np.zeros((m_ * c_, 2 * K32), dtype=np.int64)
        z[:, 0::2] = w.reshape(m_ * c_, K32)
        return self._reduce(z, bits).reshape(m_, c_, K)

    # -- Dec --------------------------------------------------------------------------------
    def _check_round(self, lscale: int, p: int) -> None:
        if lscale >= 1 << 60 or (p > 1 << 52 and self.q >= 1 << 112):
            raise ParameterError(
                f"exact Dec on the limb path needs L < 2^60 and (p <= 2^52 or q < 2^112); "
                f"got L = {lscale}, p = {p}"
            )

    def _round_core(self, x: I64, lscale: int, p: int) -> tuple[I64, I64]:
        """m = ⌈x/L⌋ (half up) centred in Z_p and x − L·m, for normalised rows x (M, K).

        x is any representative of the phase with |x| <= q (lower limbs in [0, 2^16), top
        signed): m is the same mod p and the noise the same for every representative.
        """
        approx = x.astype(np.float64) @ self._wts
        m = np.floor(approx / float(lscale) + 0.5).astype(np.int64)
        # The true residual x − m·L is small (m's float error is at most p·2^-50), so it is
        # exact when computed mod 2^64 (uint64 products wrap; limbs >= 4 are multiples of 2^64).
        k4 = min(4, self.K)
        low = x[:, :k4].astype(np.uint64) @ self._low_wts[:k4]
        r = (low - m.astype(np.uint64) * np.uint64(lscale)).view(np.int64)
        delta = np.floor(r.astype(np.float64) / float(lscale) + 0.5).astype(np.int64)
        m += delta
        r -= delta * np.int64(lscale)
        twice = 2 * r
        if ((twice >= lscale) | (twice < -lscale)).any():
            # The float rounding of delta can be one off next to a half: settle it exactly.
            for _ in range(2):
                up = 2 * r >= lscale
                m += up
                r -= up * np.int64(lscale)
                down = 2 * r < -lscale
                m -= down
                r += down * np.int64(lscale)
        h = p // 2
        m = (m + h) % p - h
        return m, r

    def round_div(self, x: Elems, lscale: int, p: int) -> tuple[I64, I64]:
        self._check_round(lscale, p)
        lead = x.shape[:-1]
        m, r = self._round_core(np.asarray(x, dtype=np.int64).reshape(-1, self.K), lscale, p)
        return m.reshape(lead), r.reshape(lead)

    # -- bytes ------------------------------------------------------------------------------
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


def make_ring(q: int, prefer_limbs: bool = False) -> Ring:
    """The fastest exact ring for q: uint64 wraparound for 2^k <= 2^64, limbs otherwise."""
    if not prefer_limbs and q & (q - 1) == 0 and 2 <= q <= 1 << 64:
        return U64Ring(q)
    return LimbRing(q)

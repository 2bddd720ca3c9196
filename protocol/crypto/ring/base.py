"""The ring interface every Z_q path implements, and the helpers the paths share.

:class:`Ring` is generic in its two plan kinds (:mod:`protocol.crypto.ring.plans`): the key
plan :meth:`Ring.prepare_key` builds and the packed ×_C form :meth:`Ring.pack_matrix` builds.
Its fused defaults compose the element-wise API; the concrete rings override them with
single-pass forms that return exactly the same values and draw the same keystream bytes.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from typing import Final, Generic, TypeVar

import numpy as np
import numpy.typing as npt

from protocol.crypto.rng import CryptoRng

I64 = npt.NDArray[np.int64]
F64 = npt.NDArray[np.float64]
U16 = npt.NDArray[np.uint16]
U64 = npt.NDArray[np.uint64]
Elems = npt.NDArray  # uint64 (U64Ring) or int64 limbs (LimbRing)

LIMB_BITS: Final = 16
LIMB_MASK: Final = (1 << LIMB_BITS) - 1
WORD_MASK: Final = (1 << 32) - 1
#: float64 holds every integer of magnitude below 2^53 exactly
EXACT: Final = 1 << 53
#: keystream bytes per CryptoRng call: reads up to ~256 kB reuse malloc's arena instead of
#: fresh pages, which reads the same stream 2–3× faster than one large call
RNG_CHUNK: Final = 1 << 17
#: float64 elements per block when converting operands of a matrix product (512 kB)
MATMUL_BLOCK: Final = 1 << 16
#: draws ``count`` noise values; enc_rows calls it after drawing A (Enc's keystream order)
ErrorSampler = Callable[[int], I64]

#: a ring's key plan (:meth:`Ring.prepare_key`)
KeyT = TypeVar("KeyT")
#: a ring's packed ×_C form of an Enc2 matrix (:meth:`Ring.pack_matrix`)
PackedT = TypeVar("PackedT")


def int_limbs(value: int, count: int) -> list[int]:
    """Little-endian 16-bit limbs of a non-negative Python int."""
    return [(value >> (LIMB_BITS * t)) & LIMB_MASK for t in range(count)]


def n_limbs(value: int) -> int:
    """Number of 16-bit limbs of a non-negative Python int (at least 1)."""
    return max(1, -(-value.bit_length() // LIMB_BITS))


def keystream(rng: CryptoRng, count: int, itemsize: int) -> npt.NDArray:
    """``count`` little-endian words of ``itemsize`` bytes, exactly as one large read gives."""
    dtype = np.dtype(f"<u{itemsize}")
    if count * itemsize <= RNG_CHUNK:
        return np.frombuffer(rng.bytes(count * itemsize), dtype=dtype).copy()
    out = np.empty(count, dtype=dtype)
    step = RNG_CHUNK // itemsize
    # CTR mode is a stream: consecutive reads are the same bytes as one read of their sum.
    for s in range(0, count, step):
        e = min(count, s + step)
        out[s:e] = np.frombuffer(rng.bytes(itemsize * (e - s)), dtype=dtype)
    return out


def rows_matmul(src: npt.NDArray, mat: F64) -> F64:
    """``src.astype(float64) @ mat`` for a 2-D ``src``, converting in cache-sized row blocks."""
    rows, width = src.shape
    block = max(1, MATMUL_BLOCK // max(1, width))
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


def digit_pieces(flat: I64, bits: int, dmax: int) -> F64:
    """Digits (..., R) as pieces (..., P, R) of ``bits`` bits, the top one signed: |piece| < 2^bits.

    Products with pieces keep every partial sum of a ×_C below 2^53 (exact in float64);
    :func:`join_pieces` undoes the split on the integer results.
    """
    n_pieces = 1
    while dmax >> (bits * n_pieces):
        n_pieces += 1
    x = np.empty((*flat.shape[:-1], n_pieces, flat.shape[-1]), dtype=np.float64)
    for i in range(n_pieces - 1):
        x[..., i, :] = (flat >> (bits * i)) & ((1 << bits) - 1)
    x[..., -1, :] = flat >> (bits * (n_pieces - 1))
    return x


def join_pieces(r: I64, bits: int) -> I64:
    """Σ_i r[..., i, :] · 2^(bits·i): per-piece products (..., P, W) back to one (..., W)."""
    w = r[..., 0, :]
    for i in range(1, r.shape[-2]):
        w += r[..., i, :] << (bits * i)
    return w


def carry_limbs(x: I64) -> I64:
    """Carry-propagate in place: every limb but the last into [0, 2^16), the last keeps sign."""
    for t in range(x.shape[-1] - 1):
        c = x[..., t] >> LIMB_BITS
        x[..., t] &= LIMB_MASK
        x[..., t + 1] += c
    return x


def balance_digits(d: I64, base: int, exact_wrap: bool) -> None:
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


class Ring(ABC, Generic[KeyT, PackedT]):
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

    @abstractmethod
    def prepare_key(self, key: Elems | I64, small: bool) -> KeyT:
        """A reusable plan for products with one secret key (cache it per key)."""

    @abstractmethod
    def dot_prepared(self, a: Elems, plan: KeyT) -> Elems:
        """``dot`` with a key plan from :meth:`prepare_key`."""

    # -- fused hot paths (defaults compose the element-wise API) ---------------------------
    def muladd_small(self, x: Elems, g: Elems, s: I64 | int) -> Elems:
        """(x + g·s) mod q for signed 64-bit s (broadcast): ``add(x, mul_small(g, s))``."""
        return self.add(x, self.mul_small(g, s))

    def enc_rows(
        self,
        shape: tuple[int, ...],
        n: int,
        plan: KeyT,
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

    def phase(self, c: Elems, plan: KeyT) -> Elems:
        """(c·s) mod q = b + A·sk for rows c = [b, A] (logical shape (..., N+1))."""
        if self.extra_dims:
            b, a = c[..., 0, :], c[..., 1:, :]
        else:
            b, a = c[..., 0], c[..., 1:]
        return self.add(b, self.dot_prepared(a, plan))

    def phase_round(self, c: Elems, plan: KeyT, lscale: int, p: int) -> tuple[I64, I64]:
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

    def pack_matrix(self, m: Elems, digit_max: int, n_digits: int) -> PackedT | None:
        """A ×_C-ready form of an Enc2 matrix (..., R, C) for |digits| <= digit_max, or None."""
        return None

    def combine_packed(self, d: I64, packed: PackedT) -> Elems:
        """``combine`` against a packed matrix, d as ``digits`` returns it: (..., C, l)."""
        raise NotImplementedError

    def mult_packed(
        self, c: Elems, base: int, count: int, balanced: bool, packed: PackedT
    ) -> Elems:
        """×_C: ``combine_packed(digits(c), packed)``, fused where the ring can."""
        return self.combine_packed(self.digits(c, base, count, balanced), packed)

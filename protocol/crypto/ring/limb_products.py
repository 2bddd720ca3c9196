"""×_C on limbs: the digit–matrix products Σ_r d_r·M[r] mod q, cold and packed.

* cold (:func:`mult_cold`): the Enc2 matrix is read once as it lies — by the compiled kernels
  on its uint16 limbs (one digit decomposition and one reduction for a whole batch), or
  through float64 BLAS on pairs of limbs (32-bit words) converted a cache-sized block at a
  time, with digits split into pieces that keep every partial sum below 2^53;
* packed (:func:`pack_matrix`, :func:`mult_packed`): a long-lived matrix (evaluation keys)
  kept as transposed float64 words, for the numpy path.

Every path returns the same canonical limbs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from protocol.crypto import kernels
from protocol.crypto.errors import ParameterError
from protocol.crypto.ring.base import (
    EXACT,
    F64,
    I64,
    LIMB_BITS,
    LIMB_MASK,
    MATMUL_BLOCK,
    WORD_MASK,
    Elems,
    digit_pieces,
    join_pieces,
)
from protocol.crypto.ring.limb_core import LimbCore
from protocol.crypto.ring.limb_digits import add_const, digits
from protocol.crypto.ring.plans import LimbPacked


def combine(ring: LimbCore, d: I64, m: Elems) -> Elems:
    """Σ_r d[..., r]·m[..., r, c] mod q through float64 BLAS (the general form)."""
    mf = m if m.dtype == np.float64 else m.astype(np.float64)
    shape = mf.shape  # (..., R, C, K)
    r, c, k = shape[-3:]
    prod = d.astype(np.float64)[..., None, :] @ mf.reshape((*shape[:-3], r, c * k))
    lead = prod.shape[:-2]
    dmax = max(int(d.max()), -int(d.min())) if d.size else 0
    bits = (r * dmax * LIMB_MASK).bit_length() + 1
    z = prod[..., 0, :].reshape((*lead, c, k)).astype(np.int64)
    return ring._reduce(z, bits)


def mult_cold(ring: LimbCore, c: Elems, base: int, count: int, balanced: bool, m: Elems) -> Elems:
    """×_C of every ciphertext of c (..., C, K) with one Enc2 matrix m (R, C, K), read once."""
    if kernels.enabled():
        return _kernel_products(ring, [c], base, count, balanced, [m])[0]
    rows, cols, K = m.shape[-3:]
    lead = c.shape[:-2]
    d = digits(ring, c, base, count, balanced)  # (..., C, l)
    flat = np.swapaxes(d, -1, -2).reshape(-1, rows)  # digit-major: the row order of R
    n_ct = flat.shape[0]
    dmax = max(int(flat.max()), -int(flat.min())) if flat.size else 0
    u = np.ascontiguousarray(m if m.dtype == np.uint16 else m.astype(np.uint16))
    # Two limbs per float halve the conversions, while Σ d·word still fits int64 and
    # one-bit digit pieces keep the float sums exact.
    if K % 2 == 0 and rows * dmax * WORD_MASK < 1 << 62 and rows * 2 * WORD_MASK < EXACT:
        width, vmax = K // 2, WORD_MASK
        src = u.view(np.uint32).reshape(rows, cols * width)
    else:
        width, vmax = K, LIMB_MASK
        src = u.reshape(rows, cols * K)
        if rows * dmax * vmax >= 1 << 62 or rows * 2 * vmax >= EXACT:
            raise ParameterError(f"×_C with digits up to {dmax} over {rows} rows overflows")
    # Digit pieces of b bits (top one signed) keep every partial sum below 2^53.
    b = 1
    while rows * (1 << (b + 1)) * vmax < EXACT:
        b += 1
    x = digit_pieces(flat, b, dmax)
    n_pieces = x.shape[1]
    xs = x.reshape(n_ct * n_pieces, rows)
    # The matrix is read once, converted to float64 a cache-sized row block at a time.
    span = cols * width
    block = max(1, MATMUL_BLOCK // max(1, span))
    acc = np.zeros((n_ct * n_pieces, span), dtype=np.float64)
    tmp = np.empty_like(acc)
    buf = np.empty((min(block, rows), span), dtype=np.float64)
    for s in range(0, rows, block):
        e = min(rows, s + block)
        f = buf[: e - s]
        np.copyto(f, src[s:e], casting="unsafe")
        np.matmul(xs[:, s:e], f, out=tmp)
        acc += tmp
    w = join_pieces(acc.astype(np.int64).reshape(n_ct, n_pieces, span), b)
    bits = (rows * max(dmax, 1) * vmax).bit_length() + 1
    if vmax == WORD_MASK:
        out = _from_words32(ring, w.reshape(n_ct, cols, width), bits)
    else:
        out = ring._reduce(w.reshape(n_ct, cols, K), bits)
    return out.reshape((*lead, cols, K))


def mult_cold_many(
    ring: LimbCore,
    cs: Sequence[Elems],
    base: int,
    count: int,
    balanced: bool,
    ms: Sequence[Elems],
) -> list[Elems]:
    """``mult_cold(cs[i], …, ms[i])`` for every i: one kernel pass where the shapes agree."""
    if cs and kernels.enabled():
        rows, cols, K = ms[0].shape[-3:]
        if all(m.shape[-3:] == (rows, cols, K) for m in ms) and all(
            c.shape[-2:] == (cols, K) for c in cs
        ):
            return _kernel_products(ring, cs, base, count, balanced, ms)
    return [mult_cold(ring, c, base, count, balanced, m) for c, m in zip(cs, ms, strict=True)]


def _kernel_products(
    ring: LimbCore,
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
    d = digits(ring, every, base, count, balanced)  # (M, C, l)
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
    red = ring._reduce(w16.reshape(-1, cols, K), bits)
    out: list[Elems] = []
    at = 0
    for lead, size in zip(leads, sizes, strict=True):
        out.append(red[at : at + size].reshape((*lead, cols, K)))
        at += size
    return out


def pack_matrix(ring: LimbCore, m: Elems, digit_max: int, n_digits: int) -> LimbPacked | None:
    """The packed form of an Enc2 matrix (..., R, C, K), or None where it would not be exact."""
    rows, cols, K = m.shape[-3:]
    # Σ_r d_r·word < R·digit_max·2^32 must fit int64 once the digit pieces are recombined.
    if rows * max(digit_max, 1) * WORD_MASK >= 1 << 62 or rows % n_digits:
        return None
    piece_bits = 0
    while rows * (1 << (piece_bits + 1)) * WORD_MASK < EXACT:
        piece_bits += 1
    if piece_bits < 4:
        return None
    lead = m.shape[:-3]
    K32 = ring.K32
    if K == 2 * K32:
        u = m.astype(np.uint16)
    else:  # pad an odd limb count to whole 32-bit words
        u = np.zeros((*m.shape[:-1], 2 * K32), dtype=np.uint16)
        u[..., :K] = m
    # Rows in entry-major order (entry j, digit i) to match digits()' layout, stored
    # transposed: the product is then a contiguous matrix times a thin one.
    w = u.view(np.uint32).reshape((*lead, n_digits, rows // n_digits, cols * K32))
    wt = np.ascontiguousarray(np.swapaxes(w, -1, -3), dtype=np.float64)
    return LimbPacked(wt.reshape((*lead, cols * K32, rows)), m, rows, cols, piece_bits)


def mult_packed(
    ring: LimbCore, c: Elems, base: int, count: int, balanced: bool, packed: LimbPacked
) -> Elems:
    """×_C against a packed matrix; base-2^16 digits of q = 2^(16K) straight from the bytes."""
    rows, cols, K = packed.rows, packed.cols, ring.K
    # Base 2^16 with B^l = q = 2^(16K): digit i of an entry is limb i of (entry + H) less
    # off = 2^15, i.e. bytes (lo, hi − 128) — exact pieces, R·2^8·2^32 < 2^53.
    if (
        base != 1 << LIMB_BITS
        or not ring._full
        or count != K
        or rows * 255 * WORD_MASK >= EXACT
        or c.shape[-2] * count != rows
    ):
        return combine_packed(ring, digits(ring, c, base, count, balanced), packed)
    lead = c.shape[:-2]
    x2 = c.reshape(-1, K)
    # (the carry out of limb K−1 of x + H is a multiple of q: it drops)
    u = add_const(ring, x2, ring._half_digits, K) if balanced else x2.astype(np.uint16)
    pairs = u.view(np.uint8).reshape((*lead, rows, 2))  # (lo, hi) byte of every digit
    x = np.ascontiguousarray(np.swapaxes(pairs, -1, -2), dtype=np.float64)
    if balanced:
        x[..., 1, :] -= 1 << 7
    r = _packed_product(x, packed)
    w = r[..., 0, :]
    w += r[..., 1, :] << 8
    bits = (rows * LIMB_MASK * WORD_MASK).bit_length() + 1
    return _from_words32(ring, w.reshape(-1, cols, ring.K32), bits).reshape((*lead, cols, K))


def combine_packed(ring: LimbCore, d: I64, packed: LimbPacked) -> Elems:
    """Digits d (..., C, l) as ``digits`` returns them, times a packed matrix, mod q."""
    rows, cols, b = packed.rows, packed.cols, packed.piece_bits
    lead = d.shape[:-2]
    flat = d.reshape((*lead, rows))
    dmax = max(int(flat.max()), -int(flat.min())) if flat.size else 0
    if rows * dmax * WORD_MASK >= 1 << 62:
        digit_major = np.swapaxes(d, -1, -2).reshape((*lead, rows))
        return combine(ring, digit_major, packed.data)
    # Pieces of b bits (top one signed) keep each product's partial sums below 2^53.
    ri = _packed_product(digit_pieces(flat, b, dmax), packed)
    w = join_pieces(ri, b).reshape(-1, cols, ring.K32)
    bits = (rows * dmax * WORD_MASK).bit_length() + 1
    return _from_words32(ring, w, bits).reshape((*lead, cols, ring.K))


def _packed_product(x: F64, packed: LimbPacked) -> I64:
    """x·W as int64 (..., pieces, C·K32) for C-ordered digit pieces x (..., pieces, R)."""
    # W is stored transposed (C·K32, R): with x C-ordered, BLAS streams W once; both the
    # thin right-hand side and a transposed x are up to 2× slower.
    return (x @ np.swapaxes(packed.words, -1, -2)).astype(np.int64)


def _from_words32(ring: LimbCore, w: I64, bits: int) -> I64:
    """Canonical limbs (M, C, K) of 32-bit-word vectors w (M, C, K32), |w| < 2^bits."""
    K, K32 = ring.K, ring.K32
    if ring.pow2:
        for j in range(K32 - 1):
            c = w[..., j] >> 32
            w[..., j] &= WORD_MASK
            w[..., j + 1] += c
        w[..., -1] &= ring._top32
        # Canonical 32-bit words, little-endian: their uint16 halves are the limbs.
        limbs = w.astype(np.uint32).view(np.uint16)[..., :K]
        return limbs.astype(np.int64)
    m_, c_ = w.shape[:2]
    z = np.zeros((m_ * c_, 2 * K32), dtype=np.int64)
    z[:, 0::2] = w.reshape(m_ * c_, K32)
    return ring._reduce(z, bits).reshape(m_, c_, K)

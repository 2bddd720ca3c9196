"""Digit decomposition on limbs, the first half of ×_C: d with Σ d_i·B^i ≡ x (mod q).

Three algorithms, chosen by the base: bit fields of x + H for power-of-two bases dividing 16
bits, exact long division by B^c over the limbs for any other base with B^l >= q (compiled
where the kernels are on), and the digit-by-digit rule with carries for the rest (B^l < q:
truncated). Balanced digits in [half − B, half) are the unsigned digits of x + H less
off = B − ⌈B/2⌉, H = off·Σ B^i: the carries of the sequential rule become one addition.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from protocol.crypto import kernels
from protocol.crypto.ring.base import (
    I64,
    LIMB_BITS,
    U16,
    U64,
    Elems,
    balance_digits,
    n_limbs,
)
from protocol.crypto.ring.limb_core import LimbCore


def digits(ring: LimbCore, x: Elems, base: int, count: int, balanced: bool) -> I64:
    """Digits (..., count) of canonical limbs x (..., K) in base B, balanced or unsigned."""
    q = ring.q
    if base < 2 or count < 1 or base**count < q:
        return _digits_legacy(ring, x, base, count, balanced)
    lead = x.shape[:-1]
    x2 = x.reshape(-1, ring.K)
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
        u = add_const(ring, x2, h, n_limbs(bound))  # uint16 limbs of x + H
        d = _digits_bits(u, bits, count, keep_carry=not wrap)
    else:
        if off:
            v = add_const(ring, x2, h, n_limbs(bound)).astype(np.int64)
        else:
            v = np.array(x2, dtype=np.int64, copy=True)
        d = _digits_longdiv(v, bound, base, count)
        if off and wrap:
            d[:, -1] %= base
    if off:
        d -= off
    return d.reshape((*lead, count))


def add_const(ring: LimbCore, x2: I64, const: int, limbs: int) -> U16:
    """Limbs (M, limbs) of x + const for canonical rows x2 (M, K), via uint64 carries."""
    words = -(-limbs // 4)
    u = np.zeros((x2.shape[0], 4 * words), dtype=np.uint16)
    u[:, : ring.K] = x2
    if const:
        w = u.view(np.uint64)
        carry: U64 | None = None
        for j in range(words):
            cj = np.uint64((const >> (64 * j)) & ((1 << 64) - 1))
            s = w[:, j] + cj  # wraps mod 2^64 on purpose (arrays: numpy does not warn)
            last = j == words - 1  # its carry out lies beyond the limbs returned
            c = None if last else s < cj
            if carry is not None:
                s += carry
                if c is not None:
                    c |= s < carry
            w[:, j] = s
            carry = None if c is None else c.astype(np.uint64)
    return u[:, :limbs]


def _digits_bits(u: U16, bits: int, count: int, keep_carry: bool) -> I64:
    """Digits 0..count−1 of v (M, T uint16 limbs) in base 2^bits, the top one unreduced.

    v < 2·B^count, so the quotient above digit count−1 is one bit: with ``keep_carry``
    it is added to the top digit, otherwise (the wrap case) dropped.
    """
    rows, T = u.shape
    per = LIMB_BITS // bits
    sl: npt.NDArray[np.integer]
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
        T = n_limbs(bound)
        r = np.zeros(rows, dtype=np.int64)
        for t in range(T - 1, -1, -1):
            qt, r = np.divmod((r << LIMB_BITS) + v[:, t], chunk)
            v[:, t] = qt
        d[:, pos : pos + c] = (r[:, None] // np.array([base**i for i in range(c)])) % base
        pos += c
        need -= c
        bound //= chunk
    val = np.zeros(rows, dtype=np.int64)
    for t in range(n_limbs(bound)):
        val += v[:, t] << (LIMB_BITS * t)
    while need > 0:
        c = min(c_max, need)
        val, r = np.divmod(val, base**c)
        d[:, pos : pos + c] = (r[:, None] // np.array([base**i for i in range(c)])) % base
        pos += c
        need -= c
    d[:, -1] = val
    return d


def _digits_legacy(ring: LimbCore, x: Elems, base: int, count: int, balanced: bool) -> I64:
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
        for t in range(ring.K - 1, -1, -1):
            cur = (r << LIMB_BITS) + rem[..., t]
            rem[..., t] = cur // chunk
            r = cur % chunk
        parts.append((r[..., None] // pows) % base)
    d = np.concatenate(parts, axis=-1)[..., :count].copy()
    if balanced:
        balance_digits(d, base, exact_wrap=base**count == ring.q)
    return d

"""The limb ring's secret-key arithmetic: key plans, Enc rows, the phase and Dec's rounding.

A key plan (:class:`~protocol.crypto.ring.plans.LimbKey`) holds Toeplitz (limb-shift) matrices
of the key, so that a row of limbs times it is A·sk unreduced, as exact float64 sums; Enc
draws A, multiplies and reduces b in one pass; Dec rounds the phase exactly on limbs.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from protocol.crypto.errors import ParameterError
from protocol.crypto.ring.base import (
    EXACT,
    F64,
    I64,
    LIMB_MASK,
    RNG_CHUNK,
    WORD_MASK,
    Elems,
    ErrorSampler,
    carry_limbs,
    int_limbs,
    n_limbs,
    rows_matmul,
)
from protocol.crypto.ring.limb_core import LimbCore
from protocol.crypto.ring.plans import LimbKey
from protocol.crypto.rng import CryptoRng


def prepare_key(ring: LimbCore, key: Elems | I64, small: bool) -> LimbKey:
    """The Toeplitz matrices of a key: small signed entries, or canonical limbs."""
    K = ring.K
    if small:
        s = np.asarray(key, dtype=np.int64).reshape(-1)
        n = s.shape[0]
        smax = max(int(s.max()), -int(s.min())) if n else 0
        bound16 = n * LIMB_MASK * smax
        if bound16 < EXACT:
            s16 = np.zeros((n, K, K), dtype=np.float64)
            for i in range(K):
                s16[:, i, i] = s
            s32: F64 | None = None
            bound32 = n * WORD_MASK * smax
            if K % 2 == 0 and bound32 < EXACT:
                s32 = np.zeros((n, K // 2, K // 2), dtype=np.float64)
                for w in range(K // 2):
                    s32[:, w, w] = s
                s32 = s32.reshape(n * K // 2, K // 2)
            return LimbKey(
                s16.reshape(n * K, K), bound16.bit_length() + 1, s32, bound32.bit_length() + 1
            )
        key = ring.from_signed(s)  # too large for the small-key products: use limbs
    sk = np.asarray(key, dtype=np.int64)
    n = sk.shape[0]
    big = np.zeros((n, K, 2 * K - 1), dtype=np.float64)
    for i in range(K):
        big[:, i, i : i + K] = sk
    bound = n * K * LIMB_MASK * LIMB_MASK  # < 2^53 for N·K < 2^21
    if bound >= EXACT:
        raise ParameterError(f"key of length {n} is too long for exact limb products")
    return LimbKey(big.reshape(n * K, 2 * K - 1), bound.bit_length() + 1, None, 0)


def _key_product(ring: LimbCore, a: Elems, plan: LimbKey) -> tuple[F64, int]:
    """Unreduced A·sk (M, T) as exact floats, for rows a (..., N, K), and its bit bound."""
    n, K = a.shape[-2:]
    rows = a.reshape(-1, n * K)  # a view even for the A part of [b, A] rows
    return rows_matmul(rows, plan.s16), plan.bits16


def dot_prepared(ring: LimbCore, a: Elems, plan: LimbKey) -> Elems:
    """A·sk mod q for rows of limbs a (..., N, K)."""
    p, bits = _key_product(ring, a, plan)
    return ring._reduce(p.astype(np.int64), bits).reshape((*a.shape[:-2], ring.K))


def _lme_matrix(ring: LimbCore, lscale: int) -> F64:
    """(4, T0): the 16-bit pieces of m times it are L·m as limbs (Toeplitz of L's limbs)."""
    mat = ring._lme_cache.get(lscale)
    if mat is None:
        ll = int_limbs(lscale, n_limbs(lscale))
        mat = np.zeros((4, 4 + len(ll) - 1), dtype=np.float64)
        for s in range(4):
            mat[s, s : s + len(ll)] = ll
        ring._lme_cache[lscale] = mat
    return mat


def enc_rows(
    ring: LimbCore,
    shape: tuple[int, ...],
    n: int,
    plan: LimbKey,
    m: I64,
    lscale: int,
    errors: ErrorSampler,
    rng: CryptoRng,
    compact: bool = False,
) -> Elems:
    """Rows [b, A] (shape, N+1, K), b = (−A·sk + L·m + e) mod q, in Enc's keystream order."""
    K = ring.K
    count = math.prod(shape)
    # Enc2 masks are written straight into their uint16 storage form (no int64 copy).
    out = np.empty((count, n + 1, K), dtype=np.uint16 if compact else np.int64)
    use32 = plan.s32 is not None
    if ring.pow2:
        p = _stream_rows(ring, count, n, plan, rng, out)
        e = np.asarray(errors(count), dtype=np.int64).reshape(count)
    else:
        a16 = ring._uniform_u16(count * n, rng)  # same draws as uniform((*shape, n))
        e = np.asarray(errors(count), dtype=np.int64).reshape(count)
        out[:, 1:, :] = a16.reshape(count, n, K)
        flat = a16.reshape(count, n * K)
        p = (
            rows_matmul(flat.view(np.uint32), plan.s32)
            if plan.s32 is not None
            else rows_matmul(flat, plan.s16)
        )
    # z = e + L·m − A·sk as exact float limbs; L·m from 16-bit pieces of m (< 2^35).
    m = np.asarray(m, dtype=np.int64).reshape(count)
    lm = _lme_matrix(ring, lscale) if m.any() else None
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
    out[:, 0, :] = ring._reduce(zi, max(bits, emax.bit_length()) + 1)
    return out.reshape((*shape, n + 1, K))


def _stream_rows(
    ring: LimbCore, count: int, n: int, plan: LimbKey, rng: CryptoRng, out: npt.NDArray
) -> F64:
    """Power-of-two q: draw A block by block into out[:, 1:, :] and multiply by the key.

    Every K-limb vector is a candidate that is kept, so the keystream is read in order
    exactly as ``uniform`` reads it; each block is converted once while still in cache.
    """
    K = ring.K
    row_bytes = 2 * n * K
    block = max(1, RNG_CHUNK // max(1, row_bytes))
    mat = plan.s32 if plan.s32 is not None else plan.s16
    p = np.empty((count, mat.shape[1]), dtype=np.float64)
    fbuf = np.empty((block, mat.shape[0]), dtype=np.float64)
    masked = int(ring.top_mask) != LIMB_MASK
    for s in range(0, count, block):
        e = min(count, s + block)
        u = np.frombuffer(rng.bytes(row_bytes * (e - s)), dtype="<u2").reshape(e - s, n, K)
        if masked:
            u = u.copy()
            u[..., -1] &= np.uint16(ring.top_mask)
        out[s:e, 1:, :] = u
        src = u.reshape(e - s, n * K)
        f = fbuf[: e - s]
        np.copyto(f, src.view(np.uint32) if plan.s32 is not None else src, casting="unsafe")
        np.matmul(f, mat, out=p[s:e])
    return p


def phase(ring: LimbCore, c: Elems, plan: LimbKey) -> Elems:
    """b + A·sk mod q for rows c = [b, A] (..., N+1, K)."""
    p, bits = _key_product(ring, c[..., 1:, :], plan)
    p[:, : ring.K] += c[..., 0, :].reshape(-1, ring.K)
    return ring._reduce(p.astype(np.int64), bits + 1).reshape((*c.shape[:-2], ring.K))


def phase_round(ring: LimbCore, c: Elems, plan: LimbKey, lscale: int, p: int) -> tuple[I64, I64]:
    """Dec's rounding of the phase of rows c and the exact noise, in one pass."""
    _check_round(ring, lscale, p)
    lead = c.shape[:-2]
    if ring.pow2:
        x = phase(ring, c, plan).reshape(-1, ring.K)
    else:
        pr, bits = _key_product(ring, c[..., 1:, :], plan)
        pr[:, : ring.K] += c[..., 0, :].reshape(-1, ring.K)
        y = ring._split_fold(pr.astype(np.int64), bits + 1)
        # Any representative works (rounding commutes with adding multiples of q = L·p):
        # subtract the nearest multiple of q so that |x| <= 0.51·q, no exact compare needed.
        j = np.rint((y @ ring._wts) / ring.q_float).astype(np.int64)
        x = y.astype(np.int64)
        x -= j[:, None] * ring._qk
        carry_limbs(x)
    m, e = _round_core(ring, x, lscale, p)
    return m.reshape(lead), e.reshape(lead)


def _check_round(ring: LimbCore, lscale: int, p: int) -> None:
    """Refuse the (L, p) for which the rounding below would not be exact."""
    if lscale >= 1 << 60 or (p > 1 << 52 and ring.q >= 1 << 112):
        raise ParameterError(
            f"exact Dec on the limb path needs L < 2^60 and (p <= 2^52 or q < 2^112); "
            f"got L = {lscale}, p = {p}"
        )


def _round_core(ring: LimbCore, x: I64, lscale: int, p: int) -> tuple[I64, I64]:
    """m = ⌈x/L⌋ (half up) centred in Z_p and x − L·m, for normalised rows x (M, K).

    x is any representative of the phase with |x| <= q (lower limbs in [0, 2^16), top
    signed): m is the same mod p and the noise the same for every representative.
    """
    approx = x.astype(np.float64) @ ring._wts
    m = np.floor(approx / float(lscale) + 0.5).astype(np.int64)
    # The true residual x − m·L is small (m's float error is at most p·2^-50), so it is
    # exact when computed mod 2^64 (uint64 products wrap; limbs >= 4 are multiples of 2^64).
    k4 = min(4, ring.K)
    low = x[:, :k4].astype(np.uint64) @ ring._low_wts[:k4]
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


def round_div(ring: LimbCore, x: Elems, lscale: int, p: int) -> tuple[I64, I64]:
    """m = ⌈x/L⌋ (half up) centred in Z_p and the noise x − L·m, for canonical limbs x."""
    _check_round(ring, lscale, p)
    lead = x.shape[:-1]
    m, r = _round_core(ring, np.asarray(x, dtype=np.int64).reshape(-1, ring.K), lscale, p)
    return m.reshape(lead), r.reshape(lead)

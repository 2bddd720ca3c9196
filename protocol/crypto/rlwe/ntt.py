"""Negacyclic NTT/INTT over each RNS prime: numba kernels, and a legible pure-Python loop.

Convention (as SEAL and Longa–Naehrig): ψ is a primitive 2n-th root of unity mod q
(:func:`protocol.crypto.rlwe.primes.primitive_root_2n`), ``psi[i] = ψ^brv(i)`` and
``ipsi[i] = ψ^(−brv(i))`` with brv the bit reversal of log2 n bits. The forward transform is
Cooley–Tukey from standard order to bit-reversed order; slot i of NTT(a) is a(ψ^(2·brv(i)+1)),
the polynomial evaluated at the i-th odd power of ψ, so that NTT(a·b mod X^n + 1) =
NTT(a) ⊙ NTT(b). The inverse is Gentleman–Sande back to standard order, times n^(−1).

The kernels multiply by twiddles with Shoup's method (w' = ⌊w·2^64/q⌋ precomputed, one
128-bit high product and two low products, result in [0, 2q)) and keep Harvey's lazy ranges:
forward values in [0, 4q), inverse values in [0, 2q), one final reduction to [0, q). Primes
below 2^62 keep 4q inside a uint64. The 128-bit high product is an LLVM intrinsic (``mulhi``),
a single ``mul`` instruction on x86-64.

>>> import numpy as np
>>> t = tables((97,), 4)  # 97 ≡ 1 mod 8
>>> a = np.array([[[1, 2, 3, 4]]], dtype=np.uint64)
>>> forward(a, t); inverse(a, t); a.tolist()
[[[1, 2, 3, 4]]]
>>> ntt_py([1, 2, 3, 4], 97) == [int(v) for v in _fwd_copy([1, 2, 3, 4], t)]
True
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, cast

import numpy as np
import numpy.typing as npt
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

from protocol.crypto.rlwe.primes import primitive_root_2n

U64 = npt.NDArray[np.uint64]

_jit = njit(cache=True, nogil=True, boundscheck=False)


def _mulhi(typingctx: Any, a: Any, b: Any) -> Any:  # pragma: no cover - compiled
    """Typing and codegen of :data:`mulhi`."""
    if a != types.uint64 or b != types.uint64:
        return None
    sig = types.uint64(types.uint64, types.uint64)

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        wide = ir.IntType(128)
        prod = builder.mul(builder.zext(args[0], wide), builder.zext(args[1], wide))
        return builder.trunc(builder.lshr(prod, ir.Constant(wide, 64)), ir.IntType(64))

    return sig, codegen


#: High 64 bits of the 128-bit product of two uint64 (numba intrinsic; callable only from
#: compiled code). numba's own stub (numba/core/extending.pyi) types ``_Intrinsic.__call__``
#: with the typing function's signature, ``typingctx`` included, and returns ``Never``; the
#: compiled function takes (a, b) — hence the cast, which is the identity at run time.
mulhi = cast("Callable[[np.uint64, np.uint64], np.uint64]", intrinsic(_mulhi))


def bit_reverse(i: int, bits: int) -> int:
    """i with its ``bits`` low bits reversed."""
    return int(format(i, f"0{bits}b")[::-1], 2) if bits else 0


def shoup(w: int, q: int) -> int:
    """Shoup's companion ⌊w·2^64/q⌋ of a constant w < q."""
    return (w << 64) // q


@dataclass(frozen=True, eq=False)
class NttTables:
    """Twiddles of every prime, bit-reversed, with Shoup companions; shape (k, n)."""

    n: int
    primes: tuple[int, ...]
    q: U64
    psi: U64
    psi_shoup: U64
    ipsi: U64
    ipsi_shoup: U64
    n_inv: U64
    n_inv_shoup: U64


@lru_cache(maxsize=32)
def tables(primes: tuple[int, ...], n: int) -> NttTables:
    """The (cached) twiddle tables of these primes at degree n."""
    bits = n.bit_length() - 1
    k = len(primes)
    psi = np.empty((k, n), dtype=np.uint64)
    psi_s = np.empty((k, n), dtype=np.uint64)
    ipsi = np.empty((k, n), dtype=np.uint64)
    ipsi_s = np.empty((k, n), dtype=np.uint64)
    n_inv = np.empty(k, dtype=np.uint64)
    n_inv_s = np.empty(k, dtype=np.uint64)
    for j, q in enumerate(primes):
        root = primitive_root_2n(q, n)
        iroot = pow(root, -1, q)
        pw, ipw = [1] * n, [1] * n
        for i in range(1, n):
            pw[i] = pw[i - 1] * root % q
            ipw[i] = ipw[i - 1] * iroot % q
        for i in range(n):
            r = bit_reverse(i, bits)
            psi[j, i], psi_s[j, i] = pw[r], shoup(pw[r], q)
            ipsi[j, i], ipsi_s[j, i] = ipw[r], shoup(ipw[r], q)
        ni = pow(n, -1, q)
        n_inv[j], n_inv_s[j] = ni, shoup(ni, q)
    q_arr = np.array(primes, dtype=np.uint64)
    for arr in (q_arr, psi, psi_s, ipsi, ipsi_s, n_inv, n_inv_s):
        arr.setflags(write=False)
    return NttTables(n, tuple(primes), q_arr, psi, psi_s, ipsi, ipsi_s, n_inv, n_inv_s)


# -- compiled kernels --------------------------------------------------------------------------
@_jit
def ntt_row(a: Any, psi: Any, psis: Any, q: Any) -> None:  # pragma: no cover - compiled
    """In place: one polynomial (n,) mod q, standard order -> bit-reversed NTT, in [0, q)."""
    n = a.shape[0]
    two_q = q + q
    t = n
    m = 1
    while m < n:
        t >>= 1
        for i in range(m):
            w = psi[m + i]
            wp = psis[m + i]
            # Slices index from 0 with non-negative offsets: no wraparound checks, and the
            # butterflies of a long half vectorise (measured 4× faster than a[j], a[j + t]).
            xs = a[2 * i * t : 2 * i * t + t]
            ys = a[2 * i * t + t : 2 * i * t + 2 * t]
            for j in range(t):
                x = xs[j]
                if x >= two_q:
                    x -= two_q
                y = ys[j]
                u = w * y - mulhi(wp, y) * q  # Shoup: w·y mod q in [0, 2q)
                xs[j] = x + u
                ys[j] = x - u + two_q
        m <<= 1
    for j in range(n):
        x = a[j]
        if x >= two_q:
            x -= two_q
        if x >= q:
            x -= q
        a[j] = x


@_jit
def intt_row(
    a: Any, ipsi: Any, ipsis: Any, q: Any, ninv: Any, ninvs: Any
) -> None:  # pragma: no cover - compiled
    """In place: bit-reversed NTT (values < 2q) -> standard-order coefficients in [0, q)."""
    n = a.shape[0]
    two_q = q + q
    t = 1
    m = n
    while m > 1:
        h = m >> 1
        for i in range(h):
            w = ipsi[h + i]
            wp = ipsis[h + i]
            xs = a[2 * i * t : 2 * i * t + t]
            ys = a[2 * i * t + t : 2 * i * t + 2 * t]
            for j in range(t):
                x = xs[j]
                y = ys[j]
                s = x + y
                if s >= two_q:
                    s -= two_q
                d = x - y + two_q
                xs[j] = s
                ys[j] = w * d - mulhi(wp, d) * q
        t <<= 1
        m = h
    for j in range(n):
        x = a[j]
        x = ninv * x - mulhi(ninvs, x) * q
        if x >= q:
            x -= q
        a[j] = x


@_jit
def ntt_batch(a: Any, psi: Any, psis: Any, q: Any) -> None:  # pragma: no cover - compiled
    """In place over a (R, k, n) batch: row r, prime j with the tables of prime j."""
    for r in range(a.shape[0]):
        for j in range(a.shape[1]):
            ntt_row(a[r, j], psi[j], psis[j], q[j])


@_jit
def intt_batch(
    a: Any, ipsi: Any, ipsis: Any, q: Any, ninv: Any, ninvs: Any
) -> None:  # pragma: no cover - compiled
    """In place inverse over a (R, k, n) batch."""
    for r in range(a.shape[0]):
        for j in range(a.shape[1]):
            intt_row(a[r, j], ipsi[j], ipsis[j], q[j], ninv[j], ninvs[j])


def _as_batch(a: U64, t: NttTables) -> U64:
    if a.dtype != np.uint64 or a.ndim < 2 or a.shape[-2:] != (len(t.primes), t.n):
        raise ValueError(f"expected uint64 (..., {len(t.primes)}, {t.n}), got {a.dtype} {a.shape}")
    if not a.flags.c_contiguous:
        raise ValueError("NTT arrays must be C-contiguous (transformed in place)")
    return a.reshape(-1, len(t.primes), t.n)


def forward(a: U64, t: NttTables) -> None:
    """In place: every (k, n) RNS polynomial of ``a`` (..., k, n) to the NTT domain."""
    ntt_batch(_as_batch(a, t), t.psi, t.psi_shoup, t.q)


def inverse(a: U64, t: NttTables) -> None:
    """In place: every (k, n) NTT-domain polynomial of ``a`` back to coefficients."""
    intt_batch(_as_batch(a, t), t.ipsi, t.ipsi_shoup, t.q, t.n_inv, t.n_inv_shoup)


def _fwd_copy(coeffs: list[int], t: NttTables) -> U64:
    a = np.array([[coeffs]], dtype=np.uint64)
    forward(a, t)
    return a[0, 0]


# -- the legible loop (Python ints) --------------------------------------------------------
def ntt_py(a: list[int], q: int) -> list[int]:
    """Forward negacyclic NTT of a (length n) mod q, the same convention, on Python ints."""
    n = len(a)
    bits = n.bit_length() - 1
    psi = primitive_root_2n(q, n)
    tw = [pow(psi, bit_reverse(i, bits), q) for i in range(n)]
    out = [x % q for x in a]
    t, m = n, 1
    while m < n:
        t //= 2
        for i in range(m):
            w = tw[m + i]
            for j in range(2 * i * t, 2 * i * t + t):
                x, y = out[j], out[j + t] * w % q
                out[j], out[j + t] = (x + y) % q, (x - y) % q
        m *= 2
    return out


def intt_py(a: list[int], q: int) -> list[int]:
    """Inverse of :func:`ntt_py` on Python ints."""
    n = len(a)
    bits = n.bit_length() - 1
    ipsi = pow(primitive_root_2n(q, n), -1, q)
    tw = [pow(ipsi, bit_reverse(i, bits), q) for i in range(n)]
    out = [x % q for x in a]
    t, m = 1, n
    while m > 1:
        h = m // 2
        j1 = 0
        for i in range(h):
            w = tw[h + i]
            for j in range(j1, j1 + t):
                x, y = out[j], out[j + t]
                out[j], out[j + t] = (x + y) % q, (x - y) * w % q
            j1 += 2 * t
        t *= 2
        m = h
    n_inv = pow(n, -1, q)
    return [x * n_inv % q for x in out]

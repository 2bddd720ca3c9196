"""Compiled inner loops for the edge's hot path (numba), with the numpy forms as fallback.

The edge reads every per-step Enc2 matrix once, and at N = 120 on the paper's modulus each is
3025 × 121 entries of six 16-bit limbs (4.4 MB). numpy can only multiply it through float64
BLAS after converting every limb (8.8 MB of float64 per matrix, ≈ 2 ms); a compiled loop
multiplies the limbs where they lie, at the speed memory delivers them (≈ 0.5 ms), and
releases the GIL so two edge workers evaluate two requests on two cores.

Every kernel is exact integer arithmetic on int64 whose bounds the caller checks, so it
returns bit for bit what the numpy form returns (tests/test_kernels.py runs both on the same
inputs). ``HEFORM_KERNELS=numpy`` turns the kernels off (for comparisons and for hosts where
numba is missing or broken); :func:`enabled` says which path runs.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from typing import Any, Final

import numpy as np
import numpy.typing as npt

log = logging.getLogger("heform.kernels")

ENV_VAR: Final[str] = "HEFORM_KERNELS"
_INT32_SUM: Final[int] = (1 << 31) - 1
_LIMB_MAX: Final[int] = (1 << 16) - 1
#: int32 row blocks shorter than this flush more than they save (base-2^16 digits: 1 row)
_MIN_INT32_BLOCK: Final[int] = 8

_state: dict[str, Any] = {}


def enabled() -> bool:
    """Whether the compiled kernels are used (numba importable and not turned off)."""
    if "on" not in _state:
        _state["on"] = _load()
    return bool(_state["on"])


def ready() -> bool:
    """Whether the kernels are on *and already loaded*; never loads numba itself.

    The cheap, everywhere-used steps (reduction mod q, the entry check) take the kernels only
    in a process that has loaded them for ×_C (the edge, at start): an agent, which only
    encrypts and decrypts, saves numba's start-up (≈ 3 s of CPU) and ≈ 115 MiB of memory.
    """
    return bool(_state.get("on")) and _state.get("kernels") is not None


def set_enabled(on: bool) -> bool:
    """Use (True) or bypass (False) the kernels; returns the previous setting (for tests)."""
    before = enabled()
    _state["on"] = bool(on) and _load()
    return before


def _load() -> bool:
    if os.environ.get(ENV_VAR, "").strip().lower() in ("numpy", "off", "0", "no"):
        return False
    if "kernels" in _state:
        return _state["kernels"] is not None
    try:
        _state["kernels"] = _compile()
    except Exception as exc:  # a missing or broken numba is a slower edge, not a failure
        log.warning("compiled kernels unavailable, using numpy: %s", exc)
        _state["kernels"] = None
    return _state["kernels"] is not None


def _compile() -> dict[str, Callable[..., Any]]:
    """The jitted functions (compiled on first call, cached on disk by numba)."""
    from numba import njit

    # Each kernel is self-contained on purpose: one that called another jitted function of
    # this closure could not be cached, and every edge start would compile for ≈ 7 s instead
    # of loading in ≈ 1 s (tests/test_kernels.py checks a new process compiles nothing).
    jit = njit(cache=True, nogil=True, boundscheck=False)

    @jit
    def limb_gemv(m: Any, d: Any, out: Any, block: int) -> None:  # pragma: no cover - compiled
        # out[j, s] += Σ_r d[j, r]·m[r, s], one read of each row of m for all ciphertexts.
        # With block > 0 the sums run in int32 (twice the SIMD lanes of int64) over blocks of
        # rows short enough that |Σ| < block·max|d|·2^16 < 2^31, then flush into int64.
        # With block == −1 every single product fits int32 (|d|·2^16 < 2^31, e.g. balanced
        # base-2^16 digits) but short blocks would flush too often: int32 products, int64 sums.
        rows, span = m.shape
        n = d.shape[0]
        if block == -1:
            for r in range(rows):
                for j in range(n):
                    dj32 = np.int32(d[j, r])
                    o = out[j]
                    for s in range(span):
                        o[s] += np.int64(dj32 * np.int32(m[r, s]))
            return
        if block <= 0:
            for r in range(rows):
                for j in range(n):
                    dj = d[j, r]
                    if dj != 0:
                        o = out[j]
                        for s in range(span):
                            o[s] += dj * np.int64(m[r, s])
            return
        acc = np.empty((n, span), dtype=np.int32)
        for r0 in range(0, rows, block):
            r1 = min(rows, r0 + block)
            acc[:] = 0
            for r in range(r0, r1):
                for j in range(n):
                    dj = np.int32(d[j, r])
                    a = acc[j]
                    for s in range(span):
                        a[s] += dj * np.int32(m[r, s])
            for j in range(n):
                for s in range(span):
                    out[j, s] += acc[j, s]

    @jit
    def digits_longdiv(v: Any, base: int, count: int, c_max: int) -> Any:  # pragma: no cover
        # Per row: count−1 digits of v in base B and the quotient above them, exactly.
        rows, T = v.shape
        d = np.empty((rows, count), dtype=np.int64)
        for i in range(rows):
            pos = 0
            need = count - 1
            top = T - 1
            while top > 0 and v[i, top] == 0:
                top -= 1
            # Long division by B^c over 16-bit limbs while the value may not fit in 62 bits.
            while need > 0 and (top > 3 or (top == 3 and v[i, 3] >= 1 << 14)):
                c = min(c_max, need)
                chunk = np.int64(1)
                for _ in range(c):
                    chunk *= base
                r = np.int64(0)
                for t in range(top, -1, -1):
                    cur = (r << 16) + v[i, t]
                    v[i, t] = cur // chunk
                    r = cur % chunk
                for k in range(c):
                    d[i, pos + k] = r % base
                    r //= base
                pos += c
                need -= c
                while top > 0 and v[i, top] == 0:
                    top -= 1
            val = np.int64(0)
            for t in range(top + 1):
                val += v[i, t] << (16 * t)
            while need > 0:
                d[i, pos] = val % base
                val //= base
                pos += 1
                need -= 1
            d[i, count - 1] = val
        return d

    @jit
    def reduce_rows(z: Any, w: Any, qk: Any, qf: float, out: Any) -> None:  # pragma: no cover
        # Per row: the canonical K limbs of Σ_t z[i, t]·2^(16t) mod q, exactly.
        # w[t] holds the limbs of 2^(16t) mod q (t < T + 4); |z| < 2^62.
        rows, T = z.shape
        K = qk.shape[0]
        x = np.empty(T + 4, dtype=np.int64)
        acc = np.empty(K, dtype=np.int64)
        for i in range(rows):
            # 1. Limbs in [0, 2^16) and a sign: value = Σ x_t 2^(16t) − [neg]·2^(16n).
            c = np.int64(0)
            for t in range(T):
                v = z[i, t] + c
                x[t] = v & 0xFFFF
                c = v >> 16
            n = T
            while c != 0 and c != -1:
                x[n] = c & 0xFFFF
                c >>= 16
                n += 1
            # 2. Fold every limb at or above K onto K limbs: |acc_j| < (n + 1)·2^32.
            for j in range(K):
                acc[j] = x[j] if j < n else 0
            for t in range(K, n):
                xt = x[t]
                if xt != 0:
                    for j in range(K):
                        acc[j] += xt * w[t, j]
            if c == -1:
                for j in range(K):
                    acc[j] -= w[n, j]
            # 3. Carry: value = Σ acc_j 2^(16j) + c·2^(16K), |c| < (n + 2)·2^16, so the float
            # quotient by q is within 2^-10 of the true one and k is off by at most one.
            c = np.int64(0)
            for j in range(K):
                v = acc[j] + c
                acc[j] = v & 0xFFFF
                c = v >> 16
            f = float(c)
            for j in range(K - 1, -1, -1):
                f = f * 65536.0 + float(acc[j])
            k = np.int64(np.floor(f / qf))
            for j in range(K):
                acc[j] -= k * qk[j]
            # 4. Now value = Σ acc_j 2^(16j) + hi·2^(16K) ∈ [−q, 2q): at most two
            # corrections by q, then a last pass that finds it canonical.
            hi = c
            for _ in range(4):
                c = np.int64(0)
                for j in range(K):
                    v = acc[j] + c
                    acc[j] = v & 0xFFFF
                    c = v >> 16
                c += hi
                hi = c
                if c < 0:
                    for j in range(K):
                        acc[j] += qk[j]
                    continue
                ge = bool(c > 0)
                if not ge:
                    ge = True  # equal to q unless a limb from the top says otherwise
                    for j in range(K - 1, -1, -1):
                        if acc[j] != qk[j]:
                            ge = acc[j] > qk[j]
                            break
                if not ge:
                    break
                for j in range(K):
                    acc[j] -= qk[j]
            for j in range(K):
                out[i, j] = acc[j]

    @jit
    def carry_mask(z: Any, top_mask: int, out: Any) -> None:  # pragma: no cover - compiled
        # Per row: the K limbs of Σ_t z[i, t]·2^(16t) mod 2^k (q = 2^k, top limb masked).
        rows, T = z.shape
        K = out.shape[1]
        for i in range(rows):
            c = np.int64(0)
            for t in range(K):
                v = c + (z[i, t] if t < T else 0)
                out[i, t] = v & 0xFFFF
                c = v >> 16
            out[i, K - 1] &= top_mask

    @jit
    def first_ge_q(u: Any, qk: Any) -> int:  # pragma: no cover - compiled
        # Index of the first row of canonical-form limbs (lower limbs < 2^16) >= q, or −1.
        n, K = u.shape
        qt = qk[K - 1]
        for i in range(n):
            top = np.int64(u[i, K - 1])
            if top < qt:
                continue
            if top > qt:
                return i
            ge = True  # equal to q unless a lower limb decides
            for j in range(K - 2, -1, -1):
                v = np.int64(u[i, j])
                if v != qk[j]:
                    ge = v > qk[j]
                    break
            if ge:
                return i
        return -1

    return {
        "carry_mask": carry_mask,
        "first_ge_q": first_ge_q,
        "limb_gemv": limb_gemv,
        "digits_longdiv": digits_longdiv,
        "reduce_rows": reduce_rows,
    }


def _kernel(name: str) -> Callable[..., Any]:
    return _state["kernels"][name]


def limb_gemv(
    m: npt.NDArray[np.uint16], d: npt.NDArray[np.int64], dmax: int
) -> npt.NDArray[np.int64]:
    """Σ_r d[j, r]·m[r, :] as int64 (n, S) for limbs m (R, S), |d| <= dmax.

    The caller bounds R·dmax·2^16 below 2^62 (the int64 sums).
    """
    out = np.zeros((d.shape[0], m.shape[1]), dtype=np.int64)
    block = _INT32_SUM // (max(dmax, 1) * _LIMB_MAX)  # 0: a single product overflows int32
    if 0 < block < _MIN_INT32_BLOCK:
        block = -1  # products in int32, sums in int64
    _kernel("limb_gemv")(m, np.ascontiguousarray(d, dtype=np.int64), out, block)
    return out


def digits_longdiv(v: npt.NDArray[np.int64], base: int, count: int, c_max: int) -> npt.NDArray:
    """Digits 0..count−2 of each row of limbs v (M, T) in base B and the quotient above them."""
    return _kernel("digits_longdiv")(np.ascontiguousarray(v), base, count, c_max)


def reduce_rows(
    z: npt.NDArray[np.int64], w: npt.NDArray[np.int64], qk: npt.NDArray[np.int64], q: int
) -> npt.NDArray[np.int64]:
    """Canonical limbs (M, K) mod q of int64 limb vectors z (M, T), |z_t| < 2^62.

    ``w`` (at least T + 4 rows) holds the limbs of 2^(16t) mod q, ``qk`` the K limbs of q
    (q < 2^(16K)); T + 4 must stay below 2^14 for the folded sums to fit.
    """
    rows, T = z.shape
    K = qk.shape[0]
    if w.shape[0] < T + 4 or w.shape[1] != K or T + 4 >= 1 << 14:
        raise ValueError(f"fold table {w.shape} does not cover {T} limbs")
    out = np.empty((rows, K), dtype=np.int64)
    _kernel("reduce_rows")(np.ascontiguousarray(z, dtype=np.int64), w, qk, float(q), out)
    return out


def carry_mask(z: npt.NDArray[np.int64], limbs: int, top_mask: int) -> npt.NDArray[np.int64]:
    """Canonical limbs (M, limbs) mod q = 2^k of int64 limb vectors z (M, T), |z_t| < 2^62."""
    out = np.empty((z.shape[0], limbs), dtype=np.int64)
    _kernel("carry_mask")(np.ascontiguousarray(z, dtype=np.int64), int(top_mask), out)
    return out


def first_ge_q(u: npt.NDArray[np.uint16], qk: npt.NDArray[np.int64]) -> int:
    """Index of the first row of uint16 limbs u (M, K) whose value is >= q, or −1 if none is."""
    return int(_kernel("first_ge_q")(u, qk))


def warm_up() -> bool:
    """Compile (or load from numba's cache) every kernel now, not on the first request."""
    if not enabled():
        return False
    # One specialisation per kind of matrix the edge meets, so that none is compiled (or
    # loaded from the cache) in the middle of a request: its own arrays, and read-only views
    # of received bytes at even and odd offsets (msgpack does not align bins).
    raw = bytes(2 * 12 + 1)
    for m in (
        np.zeros((2, 6), dtype=np.uint16),
        np.frombuffer(raw, dtype="<u2", count=12).reshape(2, 6),
        np.frombuffer(raw, dtype="<u2", count=12, offset=1).reshape(2, 6),
    ):
        limb_gemv(m, np.ones((1, 2), dtype=np.int64), 1)
        first_ge_q(m, np.ones(6, dtype=np.int64))
    digits_longdiv(np.zeros((1, 7), dtype=np.int64), 10, 25, 14)
    carry_mask(np.zeros((1, 3), dtype=np.int64), 2, 0xFF)
    w = np.zeros((6, 2), dtype=np.int64)
    reduce_rows(np.zeros((1, 2), dtype=np.int64), w, np.array([3, 0], dtype=np.int64), 3)
    return True

"""The secret-key side: keygen, Enc (RLWE), Enc2 (RGSW), Dec, and the RGSW-of-zero pool.

Message encoding: an integer m ∈ Z_t = [−t/2, t/2) is the **constant coefficient** of the
message polynomial; a sequence of up to n integers fills coefficients 0, 1, … (the rest 0).
Enc carries it at scale Δ = ⌊Q/t⌋: b = −a·s + Δ·x + e. An RGSW of an integer multiplies every
coefficient by it, so a packed RLWE is multiplied slot by slot by the same m.

Enc2(m) = Z + m·G where Z is an RGSW of zero (2d fresh RLWE encryptions of 0, NTT domain) and
G the gadget matrix: row i < d gets m·B^i added to its b part, row d + i to its a part. In the
NTT domain the constant polynomial m·B^i is m·B^i in every slot, so an online Enc2 from a pooled
Z costs 2d·k·n modular additions. A Z is handed out once and never reused.

Randomness: every value comes from :class:`CryptoRng` — the ternary secret, the discrete
Gaussian (σ = 3.2, cut at 12σ), the uniform ``a`` parts and the 32-byte seeds.

>>> from protocol.crypto.rlwe.params import get_ring_preset
>>> ps, rng = get_ring_preset("rlwe-4096@N32"), CryptoRng.from_seed(5)
>>> sk = keygen(ps, rng)
>>> dec(sk, enc(sk, -12345, rng)), dec_coeffs(sk, enc(sk, [1, -2, 3], rng), 4)
(-12345, [1, -2, 3, 0])
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from protocol.crypto.errors import PlaintextRangeError
from protocol.crypto.filler import Filler
from protocol.crypto.rlwe import ntt
from protocol.crypto.rlwe.ciphertext import (
    SEED_BYTES,
    RgswCiphertext,
    RlweCiphertext,
    expand_a,
    uniform_ntt,
)
from protocol.crypto.rlwe.params import RingParamSet
from protocol.crypto.rlwe.rns import RnsContext
from protocol.crypto.rng import CryptoRng

U64 = npt.NDArray[np.uint64]
I64 = npt.NDArray[np.int64]


@dataclass(frozen=True, eq=False)
class RingSecretKey:
    """A ternary secret s ∈ {−1, 0, 1}^n and its NTT-domain residues. Never leaves its agent."""

    params: RingParamSet
    s: I64
    s_hat: U64

    def __repr__(self) -> str:  # never print key material
        return f"RingSecretKey(params={self.params.name!r}, n={self.params.n}, <redacted>)"


@dataclass(frozen=True, eq=False)
class RgswZero:
    """An RGSW encryption of zero (NTT domain) and the seed of its rows 0 … d−1."""

    data: U64
    seed: bytes


def keygen(params: RingParamSet, rng: CryptoRng | None = None) -> RingSecretKey:
    """A fresh ternary secret key."""
    rng = rng or CryptoRng()
    ctx = RnsContext.of(params)
    s = rng.ternary(params.n)
    return RingSecretKey(params, s, ctx.ntt(ctx.from_small(s)))


def _message(params: RingParamSet, m: int | Sequence[int]) -> list[int]:
    values = [int(m)] if isinstance(m, int | np.integer) else [int(v) for v in m]
    if len(values) > params.n:
        raise PlaintextRangeError(f"{len(values)} messages exceed the ring degree {params.n}")
    lo, hi = -(params.t // 2), params.t - params.t // 2
    for v in values:
        if not lo <= v < hi:
            raise PlaintextRangeError(f"message {v} outside Z_t = [{lo}, {hi}) for t = {params.t}")
    return values


def _gaussian(params: RingParamSet, rng: CryptoRng, count: int) -> I64:
    return rng.discrete_gaussian(params.sigma, count)


def enc(
    sk: RingSecretKey,
    m: int | Sequence[int],
    rng: CryptoRng | None = None,
    *,
    seeded: bool = True,
    error: I64 | None = None,
) -> RlweCiphertext:
    """RLWE(m): b = −a·s + Δ·x + e, coefficient domain; ``a`` from a fresh seed when seeded.

    ``error`` replaces the sampled e (tests and test vectors only).
    """
    ps = sk.params
    rng = rng or CryptoRng()
    ctx = RnsContext.of(ps)
    values = _message(ps, m)
    seed: bytes | None
    if seeded:
        fresh = rng.bytes(SEED_BYTES)
        a_hat = expand_a(ps, fresh, 0)
        seed = fresh
    else:
        seed = None
        a_hat = uniform_ntt(ps, rng, 1)[0]
    e = _gaussian(ps, rng, ps.n) if error is None else np.asarray(error, dtype=np.int64)
    pt = ctx.from_small(e)
    for i, v in enumerate(values):  # Δ·m_i on the message coefficients only
        for j, q in enumerate(ps.primes):
            pt[j, i] = (int(pt[j, i]) + ps.delta * v) % q
    a = ctx.intt(a_hat)
    a_s = ctx.intt(ctx.mulmod(a_hat, sk.s_hat))
    b = ctx.sub(pt, a_s)
    return RlweCiphertext(ps, np.ascontiguousarray(np.stack([b, a])), seed)


def phase(sk: RingSecretKey, c: RlweCiphertext) -> U64:
    """b + a·s, residues (k, n) in the coefficient domain."""
    ctx = RnsContext.of(sk.params)
    a_s = ctx.intt(ctx.mulmod(ctx.ntt(c.data[1]), sk.s_hat))
    return ctx.add(c.data[0], a_s)


def _centred(ps: RingParamSet, values: list[int]) -> list[int]:
    half = ps.Q // 2
    return [v - ps.Q if v >= ps.Q - half else v for v in values]


def _decode(ps: RingParamSet, x: int) -> tuple[int, int]:
    """(message, noise) of one centred phase coefficient: m = ⌈x/Δ⌋ centred in Z_t."""
    delta = ps.delta
    m = (2 * x + delta) // (2 * delta)
    noise = x - delta * m
    m = (m + ps.t // 2) % ps.t - ps.t // 2
    return m, noise


def _phase_ints(sk: RingSecretKey, c: RlweCiphertext, count: int) -> list[int]:
    """The first ``count`` phase coefficients, centred mod Q (CRT on Python ints)."""
    ps = sk.params
    ph = phase(sk, c)
    crt = [(ps.Q // q) * pow(ps.Q // q, -1, q) for q in ps.primes]
    vals = [
        sum(w * int(ph[j, i]) for j, w in enumerate(crt)) % ps.Q for i in range(min(count, ps.n))
    ]
    return _centred(ps, vals)


def dec_coeffs(sk: RingSecretKey, c: RlweCiphertext, count: int) -> list[int]:
    """The first ``count`` message coefficients, exact integers in Z_t."""
    return [_decode(sk.params, x)[0] for x in _phase_ints(sk, c, count)]


def dec(sk: RingSecretKey, c: RlweCiphertext) -> int:
    """The constant coefficient's message: the exact integer."""
    return dec_coeffs(sk, c, 1)[0]


def noise(sk: RingSecretKey, c: RlweCiphertext, count: int | None = None) -> list[int]:
    """Exact noise of the first ``count`` coefficients (all by default): phase − Δ·⌈phase/Δ⌋."""
    ps = sk.params
    return [_decode(ps, x)[1] for x in _phase_ints(sk, c, ps.n if count is None else count)]


# -- RGSW ------------------------------------------------------------------------------------
def rgsw_zero(sk: RingSecretKey, rng: CryptoRng | None = None) -> RgswZero:
    """An RGSW of zero Z: 2d RLWE encryptions of 0 in the NTT domain (the offline part).

    Rows 0 … d−1 take their ``a`` from a fresh seed; rows d … 2d−1, whose ``a`` parts will carry
    m·B^i, draw theirs straight from the CSPRNG: no seed anyone holds regenerates them.
    """
    ps = sk.params
    rng = rng or CryptoRng()
    ctx = RnsContext.of(ps)
    d = ps.digits
    seed = rng.bytes(SEED_BYTES)
    a_hat = np.empty((ps.rows, ps.k, ps.n), dtype=np.uint64)
    for r in range(d):
        a_hat[r] = expand_a(ps, seed, r)
    a_hat[d:] = uniform_ntt(ps, rng, d)
    e_hat = ctx.from_small(_gaussian(ps, rng, ps.rows * ps.n).reshape(ps.rows, ps.n))
    ntt.forward(e_hat, ctx.tables)
    data = np.empty((ps.rows, 2, ps.k, ps.n), dtype=np.uint64)
    data[:, 0] = ctx.sub_mul(e_hat, a_hat, sk.s_hat)
    data[:, 1] = a_hat
    return RgswZero(data, seed)


def gadget_constants(ps: RingParamSet, m: int) -> U64:
    """(d, k) residues of m·B^i mod q_j."""
    return np.array(
        [[(m * (1 << (ps.base_bits * i))) % q for q in ps.primes] for i in range(ps.digits)],
        dtype=np.uint64,
    )


def add_gadget(ps: RingParamSet, z: U64, m: int) -> U64:
    """Z + m·G in place on the NTT-domain data of Z (returns it)."""
    RnsContext.of(ps).add_gadget(z, gadget_constants(ps, m))
    return z


def enc2(
    sk: RingSecretKey,
    m: int,
    rng: CryptoRng | None = None,
    *,
    pool: RgswPool | None = None,
) -> RgswCiphertext:
    """RGSW(m) = Z + m·G for an integer m; Z from ``pool`` when given (online cost only)."""
    ps = sk.params
    (m,) = _message(ps, int(m))
    z = pool.take() if pool is not None else rgsw_zero(sk, rng)
    return RgswCiphertext(ps, add_gadget(ps, z.data, m), z.seed)


_GADGET_POLYS: dict[RingParamSet, U64] = {}


def _gadget_scales(ps: RingParamSet) -> U64:
    """(d, k, n): B^i mod q_j in every slot (NTT-domain constant polynomials), cached."""
    got = _GADGET_POLYS.get(ps)
    if got is None:
        consts = gadget_constants(ps, 1)  # (d, k)
        got = np.ascontiguousarray(np.repeat(consts[:, :, None], ps.n, axis=2))
        _GADGET_POLYS[ps] = got
    return got


def gadget_polys(ps: RingParamSet, coeffs: Sequence[int]) -> U64:
    """(d, k, n) NTT-domain residues of M·B^i for the polynomial M = Σ_c coeffs[c]·X^c."""
    values = _message(ps, coeffs)
    ctx = RnsContext.of(ps)
    m = np.zeros((1, ps.k, ps.n), dtype=np.uint64)
    for c, v in enumerate(values):
        if v:
            for j, q in enumerate(ps.primes):
                m[0, j, c] = v % q
    ntt.forward(m, ctx.tables)  # NTT(M·B^i) = NTT(M)·B^i: one transform, d slot-wise products
    scales = _gadget_scales(ps)
    return np.stack([ctx.mulmod(m[0], scales[i]) for i in range(ps.digits)])


def enc2_poly(
    sk: RingSecretKey,
    coeffs: Sequence[int],
    rng: CryptoRng | None = None,
    *,
    pool: RgswPool | None = None,
) -> RgswCiphertext:
    """RGSW(M) = Z + M·G for the polynomial M = Σ_c coeffs[c]·X^c (docs/crypto.md §7.9).

    RGSW(M) ⊠ RLWE(x) decrypts to the negacyclic product M·x; with M = m (one coefficient)
    this is :func:`enc2` bit for bit. The rows and seeds are those of Z, as in :func:`enc2`.
    """
    ps = sk.params
    values = _message(ps, coeffs)
    z = pool.take() if pool is not None else rgsw_zero(sk, rng)
    data = z.data
    nonzero = [c for c, v in enumerate(values) if v]
    if nonzero in ([], [0]):  # a constant: m·B^i in every NTT slot, as enc2 adds it
        return RgswCiphertext(ps, add_gadget(ps, data, values[0] if values else 0), z.seed)
    gp = gadget_polys(ps, values)
    q = RnsContext.of(ps).q[:, None]
    d = ps.digits
    for rows, part in ((slice(0, d), 0), (slice(d, 2 * d), 1)):
        x = data[rows, part]  # a view: Z + M·G in place, residues < q < 2^62
        np.add(x, gp, out=x)
        np.subtract(x, q, out=x, where=x >= q)
    return RgswCiphertext(ps, data, z.seed)


class RgswPool:
    """A bounded pool of RGSW-of-zero blocks Z, refilled by a daemon thread.

    The kernels release the GIL, so the filler runs beside its owner. ``take`` hands each Z
    out once; a dry pool computes one on the spot and counts it in ``misses``.
    """

    def __init__(
        self,
        sk: RingSecretKey,
        capacity: int = 16,
        rng: CryptoRng | None = None,
        start: bool = True,
    ) -> None:
        self._sk = sk
        self.capacity = max(1, capacity)
        rng = rng or CryptoRng()
        self._miss_rng = rng.spawn("miss")
        self._filler: Filler[RgswZero] = Filler(
            lambda r: [rgsw_zero(sk, r)],
            capacity=self.capacity,
            batch=1,
            rng=rng,
            name="rgsw-pool",
        )
        self.misses = 0
        if start:
            self.start()

    def start(self) -> None:
        """Start the background filler."""
        self._filler.start()

    def pause(self) -> None:
        """Hold the filler after its current block."""
        self._filler.pause()

    def resume(self) -> None:
        """Let the filler run again."""
        self._filler.resume()

    def __len__(self) -> int:
        return len(self._filler)

    def wait_filled(self, count: int, timeout: float) -> bool:
        """Block until ``count`` blocks are ready or ``timeout`` seconds pass."""
        return self._filler.wait_filled(count, timeout)

    def take(self) -> RgswZero:
        """One Z (never handed out twice)."""
        got = self._filler.pop(1)
        z = got[0] if got else None
        if z is None:
            self.misses += 1
            z = rgsw_zero(self._sk, self._miss_rng)
        return z

    def close(self) -> None:
        """Stop the filler thread."""
        self._filler.close()

    def __enter__(self) -> RgswPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

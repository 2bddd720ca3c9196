"""The ring family's secret side with the LWE SecretContext's interface (agent side only).

:class:`RingSecretContext` is :class:`protocol.crypto.rlwe.batch.RingContext` plus keygen,
Enc, Enc2 and Dec over message arrays: ``enc(sk, m)`` makes one RLWE per integer of m (its
constant coefficient, seeded ``a``), ``enc2(sk, m, pool=...)`` one RGSW per integer (Z from an
:class:`protocol.crypto.rlwe.keys.RgswPool` when given), ``dec_with_noise`` the constant
coefficients' integers and exact noises. The edge never imports this module (import-linter).

Noise values reach 2^66 on ``rlwe-4096`` (Δ/2), beyond int64: ``dec_with_noise`` returns them
as an object array of Python ints.

>>> from protocol.crypto.rng import CryptoRng
>>> ctx, rng = RingSecretContext.for_preset("rlwe-4096@N32"), CryptoRng.from_seed(2)
>>> sk = ctx.keygen(rng)
>>> ctx.dec(sk, ctx.mult(ctx.enc2(sk, [5, 6], rng), ctx.enc(sk, [3, -4], rng))).tolist()
[15, -24]
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from protocol.crypto.errors import CiphertextShapeError, PlaintextRangeError
from protocol.crypto.rlwe import keys, ntt
from protocol.crypto.rlwe.batch import RingCiphertext, RingContext, RingEnc2Ciphertext
from protocol.crypto.rlwe.keys import RgswPool, RingSecretKey
from protocol.crypto.rlwe.params import get_ring_preset
from protocol.crypto.rng import CryptoRng

I64 = npt.NDArray[np.int64]
U64 = npt.NDArray[np.uint64]

__all__ = ["RgswPool", "RingSecretContext", "RingSecretKey"]


class RingSecretContext(RingContext):
    """The ring evaluator plus keygen, Enc, Enc2 and Dec over message arrays."""

    @classmethod
    def for_preset(cls, name: str) -> RingSecretContext:
        """A secret-side context for a named ring preset."""
        return cls(get_ring_preset(name))

    def _message(self, m: object) -> I64:
        arr = np.asarray(m)
        if arr.dtype != object and np.issubdtype(arr.dtype, np.floating):
            raise PlaintextRangeError(f"messages must be integers, got dtype {arr.dtype}")
        try:
            ints = [int(v) for v in arr.reshape(-1)]
        except (TypeError, ValueError) as exc:
            raise PlaintextRangeError(f"messages must be integers: {exc}") from None
        t = self.params.t
        lo, hi = -(t // 2), t - t // 2
        for v in ints:
            if not lo <= v < hi:
                raise PlaintextRangeError(f"message {v} outside Z_t = [{lo}, {hi}) for t = {t}")
        return np.array(ints, dtype=np.int64).reshape(arr.shape)

    def keygen(self, rng: CryptoRng | None = None) -> RingSecretKey:
        """A fresh ternary secret key."""
        return keys.keygen(self.params, rng)

    def enc(self, sk: RingSecretKey, m: object, rng: CryptoRng | None = None) -> RingCiphertext:
        """One seeded RLWE per integer of m, message in the constant coefficient."""
        msg = self._message(m)
        rng = rng or CryptoRng()
        flat = msg.reshape(-1)
        data = np.empty((len(flat), *self._ct_tail), dtype=np.uint64)
        for i, v in enumerate(flat):
            data[i] = keys.enc(sk, int(v), rng).data
        return RingCiphertext(self.params, data.reshape((*msg.shape, *self._ct_tail)))

    def enc2(
        self,
        sk: RingSecretKey,
        m: object,
        rng: CryptoRng | None = None,
        pool: RgswPool | None = None,
    ) -> RingEnc2Ciphertext:
        """One RGSW per integer of m; Z from ``pool`` when given (online: Z + m·G only)."""
        msg = self._message(m)
        rng = rng or CryptoRng()
        flat = msg.reshape(-1)
        data = np.empty((len(flat), *self._ct2_tail), dtype=np.uint64)
        for i, v in enumerate(flat):
            data[i] = keys.enc2(sk, int(v), rng, pool=pool).data
        return RingEnc2Ciphertext(self.params, data.reshape((*msg.shape, *self._ct2_tail)))

    def enc_poly(
        self, sk: RingSecretKey, polys: Sequence[Sequence[int]], rng: CryptoRng | None = None
    ) -> RingCiphertext:
        """One seeded RLWE per polynomial (coefficient lists): message shape (len(polys),)."""
        rng = rng or CryptoRng()
        data = np.empty((len(polys), *self._ct_tail), dtype=np.uint64)
        for i, p in enumerate(polys):
            data[i] = keys.enc(sk, [int(v) for v in p], rng).data
        return RingCiphertext(self.params, data)

    def enc2_poly(
        self,
        sk: RingSecretKey,
        polys: Sequence[Sequence[int]],
        rng: CryptoRng | None = None,
        pool: RgswPool | None = None,
    ) -> list[RingEnc2Ciphertext]:
        """One RGSW (message shape ()) per polynomial M, Z from ``pool`` when given.

        A list, not one batch: each RGSW keeps its pooled Z's array (no copy).
        """
        rng = rng or CryptoRng()
        return [
            RingEnc2Ciphertext(
                self.params, keys.enc2_poly(sk, [int(v) for v in p], rng, pool=pool).data
            )
            for p in polys
        ]

    def _phases(self, sk: RingSecretKey, flat: U64) -> U64:
        """b + a·s of every ciphertext of (M, 2, k, n) data: residues (M, k, n)."""
        a_hat = np.array(flat[:, 1], dtype=np.uint64, order="C", copy=True)  # NTT in place
        ntt.forward(a_hat, self.rns.tables)
        a_s = self.rns.mulmod(a_hat, sk.s_hat)
        ntt.inverse(a_s, self.rns.tables)
        return self.rns.add(np.ascontiguousarray(flat[:, 0]), a_s)

    def _decode(self, x: int) -> tuple[int, int]:
        """(message in Z_t, exact noise) of one phase coefficient given mod Q."""
        ps = self.params
        big_q, delta, t = ps.Q, ps.delta, ps.t
        x %= big_q
        if x >= big_q - big_q // 2:
            x -= big_q
        m = (2 * x + delta) // (2 * delta)
        return (m + t // 2) % t - t // 2, x - delta * m

    def dec_slots_with_noise(
        self, sk: RingSecretKey, c: RingCiphertext, reads: Sequence[tuple[int, Sequence[int]]]
    ) -> tuple[I64, npt.NDArray[Any]]:
        """(Dec, noise) of coefficients ``slots`` of ciphertext ``i`` for each (i, slots) read.

        The packed messages of §7.9: one phase per ciphertext, then CRT only at the slots read;
        results flattened in the order of ``reads``.
        """
        self._check_ct(c)
        flat = c.data.reshape((-1, *self._ct_tail))
        ph = self._phases(sk, flat)
        crt = self.rns._crt
        ms: list[int] = []
        es: list[int] = []
        for i, where in reads:
            if not 0 <= i < len(flat):
                raise CiphertextShapeError(f"read of ciphertext {i} of {len(flat)}")
            for j in where:
                m, e = self._decode(sum(w * int(ph[i, r, j]) for r, w in enumerate(crt)))
                ms.append(m)
                es.append(e)
        noises = np.empty(len(es), dtype=object)
        noises[:] = es
        return np.array(ms, dtype=np.int64), noises

    def dec_with_noise(self, sk: RingSecretKey, c: RingCiphertext) -> tuple[I64, npt.NDArray[Any]]:
        """(Dec, noise) of every ciphertext's constant coefficient; noise as Python ints."""
        self._check_ct(c)
        flat = c.data.reshape((-1, *self._ct_tail))
        ms, es = self.dec_slots_with_noise(sk, c, [(i, [0]) for i in range(len(flat))])
        return ms.reshape(c.shape), es.reshape(c.shape)

    def dec(self, sk: RingSecretKey, c: RingCiphertext) -> I64:
        """The integers of every ciphertext (constant coefficients)."""
        return self.dec_with_noise(sk, c)[0]

    def noise(self, sk: RingSecretKey, c: RingCiphertext) -> npt.NDArray[Any]:
        """Exact noise of every ciphertext's constant coefficient."""
        return self.dec_with_noise(sk, c)[1]

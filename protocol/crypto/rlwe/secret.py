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

from typing import Any

import numpy as np
import numpy.typing as npt

from protocol.crypto.errors import PlaintextRangeError
from protocol.crypto.rlwe import keys, ntt
from protocol.crypto.rlwe.batch import RingCiphertext, RingContext, RingEnc2Ciphertext
from protocol.crypto.rlwe.keys import RgswPool, RingSecretKey
from protocol.crypto.rlwe.params import get_ring_preset
from protocol.crypto.rng import CryptoRng

I64 = npt.NDArray[np.int64]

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

    def dec_with_noise(self, sk: RingSecretKey, c: RingCiphertext) -> tuple[I64, npt.NDArray[Any]]:
        """(Dec, noise) of every ciphertext's constant coefficient; noise as Python ints."""
        self._check_ct(c)
        ps = self.params
        flat = c.data.reshape((-1, *self._ct_tail))
        a_hat = np.array(flat[:, 1], dtype=np.uint64, order="C", copy=True)  # NTT in place
        ntt.forward(a_hat, self.rns.tables)
        a_s = self.rns.mulmod(a_hat, sk.s_hat)
        ntt.inverse(a_s, self.rns.tables)
        ph = self.rns.add(np.ascontiguousarray(flat[:, 0]), a_s)  # (M, k, n)
        crt = self.rns._crt
        big_q, half, delta, t = ps.Q, ps.Q // 2, ps.delta, ps.t
        ms = np.empty(len(flat), dtype=np.int64)
        es = np.empty(len(flat), dtype=object)
        for i in range(len(flat)):
            x = sum(w * int(ph[i, j, 0]) for j, w in enumerate(crt)) % big_q
            if x >= big_q - half:
                x -= big_q
            m = (2 * x + delta) // (2 * delta)
            es[i] = x - delta * m
            ms[i] = (m + t // 2) % t - t // 2
        return ms.reshape(c.shape), es.reshape(c.shape)

    def dec(self, sk: RingSecretKey, c: RingCiphertext) -> I64:
        """The integers of every ciphertext (constant coefficients)."""
        return self.dec_with_noise(sk, c)[0]

    def noise(self, sk: RingSecretKey, c: RingCiphertext) -> npt.NDArray[Any]:
        """Exact noise of every ciphertext's constant coefficient."""
        return self.dec_with_noise(sk, c)[1]

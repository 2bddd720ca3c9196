"""The paper's LWE scheme, secret-key half: keygen, Enc, Enc2, Dec — the agent's side only.

:class:`SecretContext` is the public evaluator (:class:`protocol.crypto.lwe.Context`: +, ×_C)
plus every operation that needs the secret key. The edge never imports this module (an
import-linter contract in pyproject.toml checks it), so the code that runs on the untrusted
host has no path to a key even by mistake.

>>> from protocol.crypto.rng import CryptoRng
>>> rng = CryptoRng.from_seed(1)
>>> ctx = SecretContext.for_preset("paper")
>>> sk = ctx.keygen(rng)
>>> ctx.dec(sk, ctx.mult(ctx.enc2(sk, [5], rng), ctx.enc(sk, [3], rng))).tolist()
[15]
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Protocol

import numpy as np

from protocol.crypto.lwe import I64, Ciphertext, Context, Enc2Ciphertext
from protocol.crypto.params import ParamSet, get_preset
from protocol.crypto.ring import Elems, Ring
from protocol.crypto.rng import CryptoRng


class ZeroSource(Protocol):
    """Where an online Enc2 takes its precomputed encryptions of zero (a :class:`ZeroPool`)."""

    def take(self, count: int) -> Elems:
        """``count`` blocks Enc(0_{l(N+1)}), shape (count, l·(N+1), N+1)."""
        ...


__all__ = ["SecretContext", "SecretKey", "ZeroSource", "secret_context_for"]


@dataclass(frozen=True, eq=False)
class SecretKey:
    """sk ∈ Z_q^N (or a small vector for ternary/Gaussian secrets). Never leaves its agent."""

    params: ParamSet
    data: Elems | I64
    small: bool

    def __repr__(self) -> str:  # never print key material
        return f"SecretKey(params={self.params.name!r}, N={self.params.n}, <redacted>)"

    def ints(self, ring: Ring) -> list[int]:
        """sk as Python ints in [0, q) (vectors, reference checks)."""
        if self.small:
            return [int(v) % self.params.q for v in np.asarray(self.data)]
        return [int(v) for v in ring.to_ints(self.data)]

    @cached_property
    def _plans(self) -> dict[tuple[str, int], object]:
        """Per-ring product plans of this key (Ring.prepare_key), built on first use."""
        return {}


class SecretContext(Context):
    """The evaluator plus keygen, Enc, Enc2 and Dec of one parameter set (agent side)."""

    # -- key generation -------------------------------------------------------------------
    def keygen(self, rng: CryptoRng | None = None) -> SecretKey:
        """sk of length N from the parameter set's secret distribution."""
        rng = rng or CryptoRng()
        n = self.params.n
        if self.params.secret == "uniform":
            return SecretKey(self.params, self.ring.uniform((n,), rng), small=False)
        if self.params.secret == "ternary":
            return SecretKey(self.params, rng.ternary(n), small=True)
        return SecretKey(
            self.params, rng.discrete_gaussian(float(self.params.secret_sigma or 1), n), small=True
        )

    def _plan(self, sk: SecretKey) -> object:
        """The ring's product plan for sk, cached on the key."""
        tag = (type(self.ring).__name__, self.ring.q)
        plans = sk._plans
        plan = plans.get(tag)
        if plan is None:
            plan = plans[tag] = self.ring.prepare_key(sk.data, sk.small)
        return plan

    def secret_vector_ints(self, sk: SecretKey) -> list[int]:
        """s = [1, skᵀ]ᵀ as Python ints in [0, q)."""
        return [1, *sk.ints(self.ring)]

    # -- Enc / Dec --------------------------------------------------------------------------
    def _errors(self, count: int, rng: CryptoRng) -> I64:
        if self.params.error == "uniform":
            return rng.uniform_symmetric(int(self.params.error_bound or 0), count)
        return rng.discrete_gaussian(float(self.params.sigma or 1), count)

    def _enc_raw(self, sk: SecretKey, m: I64, rng: CryptoRng, compact: bool = False) -> Elems:
        # The ring draws A first, then asks for the errors: the keystream order of Enc.
        return self.ring.enc_rows(
            m.shape,
            self.params.n,
            self._plan(sk),
            m,
            self.params.L,
            lambda count: self._errors(count, rng),
            rng,
            compact=compact,
        )

    def enc(self, sk: SecretKey, m: object, rng: CryptoRng | None = None) -> Ciphertext:
        """Enc(m) = [(−A·sk + L·m + e) mod q, A] for every entry of m."""
        msg = self._message(m)
        return Ciphertext(self.params, self._enc_raw(sk, msg, rng or CryptoRng()))

    def enc_zero_block(self, sk: SecretKey, count: int, rng: CryptoRng) -> Elems:
        """O: ``count`` stacked encryptions of zero, shape (count, l·(N+1), N+1).

        Returned in the ring's storage form for matrices (:meth:`Ring.compact`), as Enc2
        ciphertexts hold them.
        """
        zeros = np.zeros((count, self.params.rows), dtype=np.int64)
        return self._enc_raw(sk, zeros, rng, compact=True)

    def phase(self, sk: SecretKey, c: Ciphertext) -> Elems:
        """(c·s) mod q = b + A·sk."""
        self._check_ct(c)
        return self.ring.phase(c.data, self._plan(sk))

    def dec(self, sk: SecretKey, c: Ciphertext) -> I64:
        """Dec(c) = ⌈((c·s) mod q)/L⌋, in Z_p."""
        m, _ = self.dec_with_noise(sk, c)
        return m

    def noise(self, sk: SecretKey, c: Ciphertext) -> I64:
        """Exact noise e = ((c·s) mod q) − L·Dec(c): the agent-side diagnostic."""
        _, e = self.dec_with_noise(sk, c)
        return e

    def dec_with_noise(self, sk: SecretKey, c: Ciphertext) -> tuple[I64, I64]:
        """(Dec(c), noise) in one pass."""
        self._check_ct(c)
        return self.ring.phase_round(c.data, self._plan(sk), self.params.L, self.params.p)

    def gadget_rows(self, m: I64) -> Elems:
        """m·R restricted to its non-zero entries: m·B^i for each digit i, shape (..., l)."""
        return self.ring.mul_small(self._gadget, np.asarray(m, dtype=np.int64)[..., None])

    def enc2(
        self,
        sk: SecretKey,
        m: object,
        rng: CryptoRng | None = None,
        pool: ZeroSource | None = None,
    ) -> Enc2Ciphertext:
        """Enc2(m) = m·R + O; with a pool, O comes from precomputed encryptions of zero."""
        msg = self._message(m)
        shape = msg.shape
        count = int(np.prod(shape, dtype=np.int64))
        if pool is not None:
            o = self.ring.compact(pool.take(count))
        else:
            o = self.enc_zero_block(sk, count, rng or CryptoRng())
        o = o.reshape((count, self.params.rows, self.n1, *o.shape[3:]))
        return Enc2Ciphertext(
            self.params,
            self._add_mr(o, msg.reshape(count)).reshape(
                (*shape, self.params.rows, self.n1, *o.shape[3:])
            ),
        )

    def _add_mr(self, o: Elems, m: I64) -> Elems:
        """O + m·R in place on a (count, rows, N+1) block."""
        # R's non-zero entries (row i·(N+1) + j, column j) as a strided view (count, l, N+1):
        # no gather or scatter, and B^i broadcasts over j.
        st = o.strides
        nz = np.lib.stride_tricks.as_strided(
            o,
            (o.shape[0], self.l, self.n1, *o.shape[3:]),
            (st[0], self.n1 * st[1], st[1] + st[2], *st[3:]),
            writeable=True,
        )
        m_col = np.asarray(m, dtype=np.int64)[:, None, None]
        # (storage limbs are canonical, so the canonical result fits them back exactly)
        nz[...] = self.ring.muladd_small(nz, self._gadget_b, m_col)
        return o


_secret_contexts: dict[str, SecretContext] = {}


def secret_context_for(param_set: str) -> SecretContext:
    """The agent-side context of a preset name, one per name (as ``wire.context_for``)."""
    ctx = _secret_contexts.get(param_set)
    if ctx is None:
        ctx = _secret_contexts.setdefault(param_set, SecretContext(get_preset(param_set)))
    return ctx

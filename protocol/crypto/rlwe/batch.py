"""The law's interface on the Ring-LWE/RGSW family: batches of ciphertexts and a public context.

:func:`protocol.evaluate.evaluate_step` and :class:`agent_client.encrypted.EncryptedAgent` were
written against :class:`protocol.crypto.lwe.Context` and its ciphertexts, whose leading axes are
the *message shape* ((2,) for z̄, () for the rest). This module gives the ring family the same
interface (docs/crypto.md §7.8):

* :class:`RingCiphertext` — a batch of RLWE ciphertexts, ``data`` (*shape, 2, k, n) uint64,
  coefficient domain; each encrypts one integer in its constant coefficient.
* :class:`RingEnc2Ciphertext` — a batch of RGSW ciphertexts, ``data`` (*shape, 2d, 2, k, n),
  NTT domain.
* :class:`RingContext` — the public evaluator: ``add``, ``sub``, ``mult``, ``mult_shared``,
  ``mult_many``, ``prepare_multiplier`` and the constructors ``ciphertext``/``enc2_ciphertext``,
  with :class:`protocol.crypto.lwe.Context`'s signatures and message-shape rules.

Nothing here touches a key: the secret side is :mod:`protocol.crypto.rlwe.secret`.

``mult_many`` runs one batch: the gadget digits of every distinct RLWE operand are decomposed
and transformed once (all of them in one kernel call each), every product is one NTT-domain
multiply-accumulate, and all results go back through one batched inverse NTT. The products are
those of :func:`protocol.crypto.rlwe.evaluator.external_product`, bit for bit.

>>> from protocol.crypto.rlwe.secret import RingSecretContext
>>> from protocol.crypto.rng import CryptoRng
>>> ctx, rng = RingSecretContext.for_preset("rlwe-4096@N32"), CryptoRng.from_seed(1)
>>> sk = ctx.keygen(rng)
>>> c = ctx.enc(sk, [3, -4], rng)
>>> (out,) = ctx.mult_many([(ctx.enc2(sk, 5, rng), c)])
>>> out.shape, ctx.dec(sk, out).tolist()
((2,), [15, -20])
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import numpy.typing as npt

from protocol.crypto.errors import CiphertextShapeError, ParameterMismatchError
from protocol.crypto.rlwe import ntt
from protocol.crypto.rlwe.params import RingParamSet, get_ring_preset
from protocol.crypto.rlwe.rns import RnsContext

U64 = npt.NDArray[np.uint64]


@dataclass(frozen=True, eq=False)
class RingCiphertext:
    """RLWE ciphertexts of integers (constant coefficients): ``data`` (*shape, 2, k, n)."""

    params: RingParamSet
    data: U64

    @property
    def shape(self) -> tuple[int, ...]:
        """Message shape (the leading axes)."""
        return tuple(self.data.shape[:-3])


@dataclass(frozen=True, eq=False)
class RingEnc2Ciphertext:
    """RGSW ciphertexts of integers, NTT domain: ``data`` (*shape, 2d, 2, k, n)."""

    params: RingParamSet
    data: U64

    @property
    def shape(self) -> tuple[int, ...]:
        """Message shape (the leading axes)."""
        return tuple(self.data.shape[:-4])


class RingContext:
    """The public evaluator of one ring parameter set, with the LWE Context's interface."""

    #: RGSW may encrypt polynomials, so the law may run packed (docs/crypto.md §7.9)
    packs_polynomials = True

    def __init__(self, params: RingParamSet) -> None:
        self.params = params
        self.rns = RnsContext.of(params)
        ps = params
        self._ct_tail = (2, ps.k, ps.n)
        self._ct2_tail = (ps.rows, 2, ps.k, ps.n)

    @classmethod
    def for_preset(cls, name: str) -> RingContext:
        """A context for a named ring preset (``rlwe-4096``, ``rlwe-4096@N64`` …)."""
        return cls(get_ring_preset(name))

    # -- constructors ----------------------------------------------------------------------
    def ciphertext(self, data: U64) -> RingCiphertext:
        """A batch of RLWE ciphertexts of this set from its data."""
        return RingCiphertext(self.params, data)

    def enc2_ciphertext(self, data: U64) -> RingEnc2Ciphertext:
        """A batch of RGSW ciphertexts of this set from its data."""
        return RingEnc2Ciphertext(self.params, data)

    # -- checks ------------------------------------------------------------------------------
    def _same(self, *cts: RingCiphertext | RingEnc2Ciphertext) -> None:
        for c in cts:
            if not isinstance(c, RingCiphertext | RingEnc2Ciphertext):
                raise ParameterMismatchError(
                    f"{type(c).__name__} is not a ciphertext of the ring family "
                    f"({self.params.name!r})"
                )
            if c.params is not self.params and c.params != self.params:
                raise ParameterMismatchError(
                    f"ciphertext of parameter set {c.params.name!r} used with {self.params.name!r}"
                )

    def _check_ct(self, c: RingCiphertext) -> None:
        self._same(c)
        if not isinstance(c, RingCiphertext) or c.data.dtype != np.uint64:
            raise CiphertextShapeError("an RLWE operand must be a RingCiphertext of uint64")
        if tuple(c.data.shape[-3:]) != self._ct_tail:
            raise CiphertextShapeError(
                f"RLWE ciphertexts must end in {self._ct_tail}, got shape {c.data.shape}"
            )

    def _check_ct2(self, c: RingEnc2Ciphertext) -> None:
        self._same(c)
        if not isinstance(c, RingEnc2Ciphertext) or c.data.dtype != np.uint64:
            raise CiphertextShapeError("an RGSW operand must be a RingEnc2Ciphertext of uint64")
        if tuple(c.data.shape[-4:]) != self._ct2_tail:
            raise CiphertextShapeError(
                f"RGSW ciphertexts must end in {self._ct2_tail}, got shape {c.data.shape}"
            )

    def _check_shared(self, m1: RingEnc2Ciphertext, c2: RingCiphertext) -> None:
        self._check_ct2(m1)
        self._check_ct(c2)
        if m1.shape != ():
            raise CiphertextShapeError(
                f"a shared multiplier must encrypt one integer, got message shape {m1.shape}"
            )

    # -- homomorphic operations ----------------------------------------------------------------
    def add(self, c1: RingCiphertext, c2: RingCiphertext) -> RingCiphertext:
        """Enc(m1) + Enc(m2): decrypts to m1 + m2 while |m1 + m2| < t/2."""
        self._check_ct(c1)
        self._check_ct(c2)
        if c1.data.shape != c2.data.shape:
            raise CiphertextShapeError(f"cannot add shapes {c1.shape} and {c2.shape}")
        return RingCiphertext(self.params, self.rns.add(c1.data, c2.data))

    def sub(self, c1: RingCiphertext, c2: RingCiphertext) -> RingCiphertext:
        """Enc(m1) − Enc(m2)."""
        self._check_ct(c1)
        self._check_ct(c2)
        if c1.data.shape != c2.data.shape:
            raise CiphertextShapeError(f"cannot subtract shapes {c1.shape} and {c2.shape}")
        return RingCiphertext(self.params, self.rns.sub(c1.data, c2.data))

    def prepare_multiplier(self, m1: RingEnc2Ciphertext) -> RingEnc2Ciphertext:
        """Evaluation keys need no packed form here (the RGSW rows are already NTT-domain)."""
        self._check_ct2(m1)
        return m1

    def mult(self, m1: RingEnc2Ciphertext, c2: RingCiphertext) -> RingCiphertext:
        """×_C element-wise over matching message shapes."""
        self._check_ct2(m1)
        self._check_ct(c2)
        if m1.shape != c2.shape:
            raise CiphertextShapeError(
                f"×_C needs matching message shapes, got Enc2 {m1.shape} and Enc {c2.shape}"
            )
        lead = c2.shape
        gs = m1.data.reshape((-1, *self._ct2_tail))
        cs = c2.data.reshape((-1, *self._ct_tail))
        dig = self._digits(cs)
        rows = 2 * self.params.digits
        acc = np.empty((len(cs), *self._ct_tail), dtype=np.uint64)
        for i in range(len(cs)):
            acc[i] = self.rns.mac(dig[rows * i : rows * (i + 1)], gs[i])
        ntt.inverse(acc, self.rns.tables)
        return RingCiphertext(self.params, acc.reshape((*lead, *self._ct_tail)))

    def mult_shared(self, m1: RingEnc2Ciphertext, c2: RingCiphertext) -> RingCiphertext:
        """×_C of one RGSW (message shape ()) with every ciphertext of c2."""
        (out,) = self.mult_many([(m1, c2)])
        return out

    def mult_many(
        self, pairs: Sequence[tuple[RingEnc2Ciphertext, RingCiphertext]]
    ) -> list[RingCiphertext]:
        """:meth:`mult_shared` of every (multiplier, ciphertexts) pair, as one batch.

        An RLWE batch that several pairs share (the same object) is decomposed once.
        """
        for m1, c2 in pairs:
            self._check_shared(m1, c2)
        if not pairs:
            return []
        # distinct RLWE operands, in order of first use
        where: dict[int, int] = {}
        flat: list[U64] = []
        for _, c2 in pairs:
            if id(c2) not in where:
                where[id(c2)] = sum(len(f) for f in flat)
                flat.append(c2.data.reshape((-1, *self._ct_tail)))
        dig = self._digits(np.concatenate(flat) if len(flat) > 1 else flat[0])
        rows = 2 * self.params.digits
        sizes = [int(np.prod(c2.shape, dtype=np.int64)) for _, c2 in pairs]
        acc = np.empty((sum(sizes), *self._ct_tail), dtype=np.uint64)
        at = 0
        for (m1, c2), size in zip(pairs, sizes, strict=True):
            g = m1.data
            base = where[id(c2)]
            for i in range(size):
                r = rows * (base + i)
                acc[at + i] = self.rns.mac(dig[r : r + rows], g)
            at += size
        ntt.inverse(acc, self.rns.tables)
        out: list[RingCiphertext] = []
        at = 0
        for (_, c2), size in zip(pairs, sizes, strict=True):
            out.append(RingCiphertext(self.params, acc[at : at + size].reshape(c2.data.shape)))
            at += size
        return out

    def _digits(self, cs: U64) -> U64:
        """NTT-domain gadget digits of (M, 2, k, n) RLWE data: (M·2d, k, n), ciphertext-major."""
        dig = self.rns.decompose(cs.reshape((-1, self.params.k, self.params.n)))
        ntt.forward(dig, self.rns.tables)
        return dig

    @cached_property
    def _tag(self) -> tuple[str, str]:
        return ("ring", self.params.name)

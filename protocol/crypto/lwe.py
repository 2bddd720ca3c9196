"""The paper's LWE scheme (section II.A), public half: ciphertexts, +, D and ×_C, vectorised.

The secret-key half (keygen, Enc, Enc2, Dec) is :mod:`protocol.crypto.secret`.

Notation follows the paper. For a message vector m (any shape), ``enc`` returns rows
``[b, A]`` with ``b = (−A·sk + L·m + e) mod q``; ``dec`` computes ``⌈((c·s) mod q)/L⌋`` with
``s = [1, skᵀ]ᵀ``. ``enc2(m) = m·R + O`` with ``R = g ⊗ I_{N+1}``, ``g = [1, B, …, B^(l−1)]ᵀ``
and ``O`` an encryption of the zero vector of length l·(N+1); ``mult`` (×_C) is
``D(c)·Enc2(m) mod q`` where ``D`` writes each entry of c in base B (row order of R: digit-major,
entry r = i·(N+1) + j is digit i of column j).

>>> from protocol.crypto.rng import CryptoRng
>>> from protocol.crypto.secret import SecretContext
>>> rng = CryptoRng.from_seed(1)
>>> ctx = SecretContext.for_preset("paper")
>>> sk = ctx.keygen(rng)
>>> c = ctx.enc(sk, [3, -4], rng)
>>> M = ctx.enc2(sk, [5, 6], rng)
>>> ctx.dec(sk, ctx.mult(M, c)).tolist()
[15, -24]
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import numpy.typing as npt

from protocol.crypto.errors import (
    CiphertextShapeError,
    ParameterMismatchError,
    PlaintextRangeError,
)
from protocol.crypto.params import ParamSet, get_preset
from protocol.crypto.ring import Elems, Ring, make_ring

I64 = npt.NDArray[np.int64]


def _limb_axes(data: Elems) -> int:
    """1 for limb arrays (int64, or uint16 storage: a trailing limb axis), 0 for uint64."""
    return 0 if data.dtype == np.uint64 else 1


@dataclass(frozen=True, eq=False)
class Ciphertext:
    """Enc ciphertexts: logical shape (..., N+1), rows [b, A]."""

    params: ParamSet
    data: Elems

    @property
    def shape(self) -> tuple[int, ...]:
        """Message shape (the leading axes)."""
        return tuple(self.data.shape[: len(self.data.shape) - self._extra - 1])

    @property
    def _extra(self) -> int:
        return _limb_axes(self.data)


@dataclass(frozen=True, eq=False)
class Enc2Ciphertext:
    """Enc2 ciphertexts: logical shape (..., l·(N+1), N+1), rows in the order of R."""

    params: ParamSet
    data: Elems

    @property
    def shape(self) -> tuple[int, ...]:
        """Message shape (the leading axes)."""
        return tuple(self.data.shape[: len(self.data.shape) - _limb_axes(self.data) - 2])

    @cached_property
    def _forms(self) -> dict[tuple[str, int], object]:
        """Per-ring packed ×_C forms (Context.prepare_multiplier), built on request."""
        return {}


class Context:
    """The public evaluator of one parameter set, on its fastest exact ring: +, −, ×_C.

    All the edge needs, and nothing that touches a key: keygen, Enc, Enc2 and Dec are
    :class:`protocol.crypto.secret.SecretContext`'s, which only the agent side imports.
    """

    def __init__(self, params: ParamSet, *, prefer_limbs: bool = False) -> None:
        self.params = params
        self.ring: Ring = make_ring(params.q, prefer_limbs=prefer_limbs)
        self.n1 = params.n + 1
        self.l = params.n_digits
        # g_i = B^i mod q, one element per digit
        self._gadget = self.ring.from_ints([pow(params.base, i, params.q) for i in range(self.l)])
        rows = np.arange(params.rows)
        self._r_rows = rows
        self._r_cols = rows % self.n1
        self._r_digit = rows // self.n1
        self._gadget_b = np.expand_dims(self._gadget, 1)  # (l, 1[, K]): B^i over columns j

    @classmethod
    def for_preset(cls, name: str, **kw: bool) -> Context:
        """A context for a named preset."""
        return cls(get_preset(name), **kw)

    # -- checks ---------------------------------------------------------------------------
    def _message(self, m: object) -> I64:
        arr = np.asarray(m)
        if arr.dtype == object or not np.issubdtype(arr.dtype, np.integer):
            if arr.dtype != object and np.issubdtype(arr.dtype, np.floating):
                raise PlaintextRangeError(f"messages must be integers, got dtype {arr.dtype}")
            try:
                ints = [int(v) for v in arr.reshape(-1)]
            except (TypeError, ValueError) as exc:
                raise PlaintextRangeError(f"messages must be integers: {exc}") from None
            self._range(ints)
            return np.array(ints, dtype=np.int64).reshape(arr.shape)
        arr = arr.astype(np.int64)
        self._range_np(arr)
        return arr

    def _range(self, ints: list[int]) -> None:
        half = self.params.p // 2
        lo = -half
        hi = self.params.p - half  # exclusive
        for v in ints:
            if not lo <= v < hi:
                raise PlaintextRangeError(
                    f"message {v} outside Z_p = [{lo}, {hi}) for p = {self.params.p}"
                )

    def _range_np(self, arr: I64) -> None:
        p = self.params.p
        lo, hi = -(p // 2), p - p // 2
        bad = (arr < lo) | (arr >= hi)
        if bad.any():
            v = int(arr.reshape(-1)[int(np.flatnonzero(bad.reshape(-1))[0])])
            raise PlaintextRangeError(f"message {v} outside Z_p = [{lo}, {hi}) for p = {p}")

    def _same(self, *cts: Ciphertext | Enc2Ciphertext) -> None:
        for c in cts:
            if c.params is not self.params and c.params != self.params:
                raise ParameterMismatchError(
                    f"ciphertext of parameter set {c.params.name!r} used with {self.params.name!r}"
                )

    def _check_ct(self, c: Ciphertext) -> None:
        self._same(c)
        shp = self.ring.shape(c.data)
        if not shp or shp[-1] != self.n1:
            raise CiphertextShapeError(
                f"Enc ciphertext rows must have N+1 = {self.n1} entries, got shape {shp}"
            )

    def _check_ct2(self, c: Enc2Ciphertext) -> None:
        self._same(c)
        shp = self.ring.shape(c.data)
        if len(shp) < 2 or shp[-2:] != (self.params.rows, self.n1):
            raise CiphertextShapeError(
                f"Enc2 ciphertext must end in ({self.params.rows}, {self.n1}), got shape {shp}"
            )

    # -- homomorphic operations -------------------------------------------------------------
    def add(self, c1: Ciphertext, c2: Ciphertext) -> Ciphertext:
        """Enc(m1) + Enc(m2) mod q, decrypting to m1 + m2 while |m1 + m2| < p/2."""
        self._check_ct(c1)
        self._check_ct(c2)
        if c1.data.shape != c2.data.shape:
            raise CiphertextShapeError(f"cannot add shapes {c1.shape} and {c2.shape}")
        return Ciphertext(self.params, self.ring.add(c1.data, c2.data))

    def sub(self, c1: Ciphertext, c2: Ciphertext) -> Ciphertext:
        """Enc(m1) − Enc(m2) mod q."""
        self._check_ct(c1)
        self._check_ct(c2)
        if c1.data.shape != c2.data.shape:
            raise CiphertextShapeError(f"cannot subtract shapes {c1.shape} and {c2.shape}")
        return Ciphertext(self.params, self.ring.sub(c1.data, c2.data))

    def digits(self, c: Ciphertext) -> I64:
        """D(c): digit vectors of length l·(N+1) in the row order of R."""
        self._check_ct(c)
        d = self.ring.digits(
            c.data, self.params.base, self.l, balanced=self.params.digits == "balanced"
        )  # (..., N+1, l)
        d = np.swapaxes(d, -1, -2)  # (..., l, N+1)
        return np.ascontiguousarray(d).reshape((*d.shape[:-2], self.params.rows))

    def mult(self, m1: Enc2Ciphertext, c2: Ciphertext) -> Ciphertext:
        """×_C: D(c2)·Enc2(m1) mod q, decrypting to m1·m2 while |m1·m2| < p/2.

        Element-wise over matching message shapes. A matrix prepared with
        :meth:`prepare_multiplier` runs on its packed form; any other is read once.
        """
        self._check_ct2(m1)
        self._check_ct(c2)
        if m1.shape != c2.shape:
            raise CiphertextShapeError(
                f"×_C needs matching message shapes, got Enc2 {m1.shape} and Enc {c2.shape}"
            )
        packed = m1._forms.get(self._tag)
        if packed is not None:
            return Ciphertext(self.params, self._mult_packed(c2.data, packed))
        lead = m1.shape
        mats = m1.data.reshape((-1, *m1.data.shape[len(lead) :]))
        cts = c2.data.reshape((-1, 1, *c2.data.shape[len(lead) :]))
        out = np.empty((len(mats), *c2.data.shape[len(lead) :]), dtype=c2.data.dtype)
        for i in range(len(mats)):
            out[i] = self._mult_cold(cts[i], mats[i])[0]
        return Ciphertext(self.params, out.reshape(c2.data.shape))

    def mult_shared(self, m1: Enc2Ciphertext, c2: Ciphertext) -> Ciphertext:
        """×_C of one Enc2 multiplier (message shape ()) with every ciphertext of c2.

        The matrix is read once for the whole batch, so an Enc2 that several products share
        (z̃ for both ē and μ̄) costs little more than one product.
        """
        self._check_shared(m1, c2)
        packed = m1._forms.get(self._tag)
        if packed is not None:
            return Ciphertext(self.params, self._mult_packed(c2.data, packed))
        return Ciphertext(self.params, self._mult_cold(c2.data, m1.data))

    def _check_shared(self, m1: Enc2Ciphertext, c2: Ciphertext) -> None:
        """Operands of a shared ×_C: well-formed, and the multiplier encrypts one integer."""
        self._check_ct2(m1)
        self._check_ct(c2)
        if m1.shape != ():
            raise CiphertextShapeError(
                f"a shared multiplier must encrypt one integer, got message shape {m1.shape}"
            )

    def mult_many(self, pairs: Sequence[tuple[Enc2Ciphertext, Ciphertext]]) -> list[Ciphertext]:
        """:meth:`mult_shared` of every (multiplier, ciphertexts) pair, as one batch.

        The same products bit for bit; a ring with compiled kernels decomposes all the
        ciphertexts' digits and reduces all the results in one pass each.
        """
        cold_c: list[Elems] = []
        cold_m: list[Elems] = []
        where: list[int] = []
        out: list[Ciphertext | None] = []
        for m1, c2 in pairs:
            self._check_shared(m1, c2)
            packed = m1._forms.get(self._tag)
            if packed is not None:
                out.append(Ciphertext(self.params, self._mult_packed(c2.data, packed)))
                continue
            where.append(len(out))
            out.append(None)
            cold_c.append(c2.data)
            cold_m.append(m1.data)
        if cold_c:
            balanced = self.params.digits == "balanced"
            done = self.ring.mult_cold_many(cold_c, self.params.base, self.l, balanced, cold_m)
            for i, data in zip(where, done, strict=True):
                out[i] = Ciphertext(self.params, data)
        return out  # type: ignore[return-value]

    def prepare_multiplier(self, m1: Enc2Ciphertext) -> Enc2Ciphertext:
        """Build (once) and cache the packed ×_C form of a long-lived Enc2 (evaluation keys).

        Returns m1 itself. Where the ring has no packed form, or its one-pass product is
        compiled (and as fast), products stay one-pass.
        """
        self._check_ct2(m1)
        forms = m1._forms
        if self._tag not in forms and self.ring.prefers_packed:
            packed = self.ring.pack_matrix(m1.data, self.params.digit_max, self.l)
            if packed is not None:
                forms[self._tag] = packed
        return m1

    @cached_property
    def _tag(self) -> tuple[str, int]:
        return (type(self.ring).__name__, self.ring.q)

    def _mult_packed(self, c: Elems, packed: object) -> Elems:
        balanced = self.params.digits == "balanced"
        return self.ring.mult_packed(c, self.params.base, self.l, balanced, packed)

    def _mult_cold(self, c: Elems, m: Elems) -> Elems:
        balanced = self.params.digits == "balanced"
        return self.ring.mult_cold(c, self.params.base, self.l, balanced, m)

    # -- constructors (the family-generic interface, docs/crypto.md §7.8) ----------------
    def ciphertext(self, data: Elems) -> Ciphertext:
        """Enc ciphertexts of this set from their data (leading axes: the message shape)."""
        return Ciphertext(self.params, data)

    def enc2_ciphertext(self, data: Elems) -> Enc2Ciphertext:
        """Enc2 ciphertexts of this set from their data."""
        return Enc2Ciphertext(self.params, data)

    # -- serialisation helpers -----------------------------------------------------------
    def ciphertext_from_ints(self, values: object) -> Ciphertext:
        """A ciphertext from Python ints (vectors, tests); entries reduced mod q."""
        return Ciphertext(self.params, self.ring.from_ints(values))

    def enc2_from_ints(self, values: object) -> Enc2Ciphertext:
        """An Enc2 ciphertext from Python ints (vectors, tests)."""
        return Enc2Ciphertext(self.params, self.ring.from_ints(values))

    def to_ints(self, c: Ciphertext | Enc2Ciphertext) -> npt.NDArray[np.object_]:
        """Entries as Python ints in [0, q)."""
        return self.ring.to_ints(c.data)

"""Z_q for any q (powers of ten, 2^96, 2^128, ...) on 16-bit limbs: the Ring API put together.

:class:`LimbRing` is :class:`~protocol.crypto.ring.limb_core.LimbCore` (layout, reduction,
sampling, element-wise operations, bytes) with the scheme's products wired in from their own
modules: key plans, Enc rows and Dec (:mod:`.limb_keys`), digits (:mod:`.limb_digits`) and
×_C (:mod:`.limb_products`).
"""

from __future__ import annotations

from collections.abc import Sequence

from protocol.crypto import kernels
from protocol.crypto.ring import limb_digits, limb_keys, limb_products
from protocol.crypto.ring.base import I64, Elems, ErrorSampler
from protocol.crypto.ring.limb_core import LimbCore
from protocol.crypto.ring.plans import LimbKey, LimbPacked
from protocol.crypto.rng import CryptoRng


class LimbRing(LimbCore):
    """Z_q for arbitrary q on 16-bit limbs (power-of-two q takes a masking fast path)."""

    # -- keys, Enc rows, Dec --------------------------------------------------------------
    def prepare_key(self, key: Elems | I64, small: bool) -> LimbKey:
        return limb_keys.prepare_key(self, key, small)

    def dot(self, a: Elems, key: Elems | I64, small_key: bool) -> Elems:
        return limb_keys.dot_prepared(self, a, limb_keys.prepare_key(self, key, small_key))

    def dot_prepared(self, a: Elems, plan: LimbKey) -> Elems:
        return limb_keys.dot_prepared(self, a, plan)

    def enc_rows(
        self,
        shape: tuple[int, ...],
        n: int,
        plan: LimbKey,
        m: I64,
        lscale: int,
        errors: ErrorSampler,
        rng: CryptoRng,
        compact: bool = False,
    ) -> Elems:
        return limb_keys.enc_rows(self, shape, n, plan, m, lscale, errors, rng, compact)

    def phase(self, c: Elems, plan: LimbKey) -> Elems:
        return limb_keys.phase(self, c, plan)

    def phase_round(self, c: Elems, plan: LimbKey, lscale: int, p: int) -> tuple[I64, I64]:
        return limb_keys.phase_round(self, c, plan, lscale, p)

    def round_div(self, x: Elems, lscale: int, p: int) -> tuple[I64, I64]:
        return limb_keys.round_div(self, x, lscale, p)

    # -- digits and ×_C -------------------------------------------------------------------
    def digits(self, x: Elems, base: int, count: int, balanced: bool) -> I64:
        return limb_digits.digits(self, x, base, count, balanced)

    def combine(self, d: I64, m: Elems) -> Elems:
        return limb_products.combine(self, d, m)

    def mult_cold(self, c: Elems, base: int, count: int, balanced: bool, m: Elems) -> Elems:
        return limb_products.mult_cold(self, c, base, count, balanced, m)

    def mult_cold_many(
        self,
        cs: Sequence[Elems],
        base: int,
        count: int,
        balanced: bool,
        ms: Sequence[Elems],
    ) -> list[Elems]:
        return limb_products.mult_cold_many(self, cs, base, count, balanced, ms)

    @property
    def prefers_packed(self) -> bool:
        # The compiled one-pass product reads the uint16 limbs (4.4 MB per paper-N120 key) at
        # least as fast as BLAS reads a packed float64 copy of twice the size, which would
        # also cost 35 MB per agent at the edge.
        return not kernels.enabled()

    def pack_matrix(self, m: Elems, digit_max: int, n_digits: int) -> LimbPacked | None:
        return limb_products.pack_matrix(self, m, digit_max, n_digits)

    def mult_packed(
        self, c: Elems, base: int, count: int, balanced: bool, packed: LimbPacked
    ) -> Elems:
        return limb_products.mult_packed(self, c, base, count, balanced, packed)

    def combine_packed(self, d: I64, packed: LimbPacked) -> Elems:
        return limb_products.combine_packed(self, d, packed)

"""Exact vectorised arithmetic in Z_q: the two paths behind one API.

* :class:`U64Ring` — q = 2^k with k <= 64: one ``uint64`` per entry, native wraparound.
* :class:`LimbRing` — any q (powers of ten, 2^96, 2^128, ...): 16-bit limbs held in ``int64``
  (shape ``(..., K)``, little-endian), products through float64 BLAS where they stay below 2^53,
  exact reduction by folding limbs with a table of 2^(16t) mod q (one matrix product) and a
  float-estimated quotient whose rare off-by-one is corrected by exact comparison.

Elements are canonical representatives in [0, q). Python-object arrays appear only in
``from_ints``/``to_ints``, which exist for tests, vectors and diagnostics, never for hot paths.

Besides the element-wise API, each ring offers fused forms of the scheme's hot paths (used by
:mod:`protocol.crypto.lwe`): a per-key plan (:meth:`Ring.prepare_key`), whole-row encryption
(:meth:`Ring.enc_rows`), phase and rounding in one pass (:meth:`Ring.phase_round`) and a packed
Enc2 matrix for ×_C (:meth:`Ring.pack_matrix`, :meth:`Ring.combine_packed`). They return
exactly what the element-wise composition returns and draw the same keystream bytes.

Modules, by concern:

* :mod:`.base` — the :class:`Ring` interface (generic in its plan kinds), array aliases,
  limb constants and the helpers both paths share;
* :mod:`.plans` — one frozen dataclass per plan kind (key plans, packed ×_C matrices);
* :mod:`.u64` — :class:`U64Ring`;
* :mod:`.limb_core` — the limb layout: exact reduction, canonical forms, sampling,
  element-wise operations, storage and bytes;
* :mod:`.limb_keys` — key plans, Enc rows, the phase and Dec's exact rounding on limbs;
* :mod:`.limb_digits` — digit decomposition on limbs (three algorithms);
* :mod:`.limb_products` — ×_C on limbs, cold (compiled or BLAS) and packed;
* :mod:`.limb_ring` — :class:`LimbRing`, the limb modules behind the Ring API.
"""

from __future__ import annotations

from protocol.crypto.ring.base import LIMB_BITS, LIMB_MASK, Elems, ErrorSampler, Ring
from protocol.crypto.ring.limb_ring import LimbRing
from protocol.crypto.ring.plans import LimbKey, LimbPacked, U64Key
from protocol.crypto.ring.u64 import U64Ring

__all__ = [
    "LIMB_BITS",
    "LIMB_MASK",
    "Elems",
    "ErrorSampler",
    "LimbKey",
    "LimbPacked",
    "LimbRing",
    "Ring",
    "U64Key",
    "U64Ring",
    "make_ring",
]


def make_ring(q: int, prefer_limbs: bool = False) -> U64Ring | LimbRing:
    """The fastest exact ring for q: uint64 wraparound for 2^k <= 2^64, limbs otherwise."""
    if not prefer_limbs and q & (q - 1) == 0 and 2 <= q <= 1 << 64:
        return U64Ring(q)
    return LimbRing(q)

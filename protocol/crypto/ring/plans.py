"""The plans a ring builds once and reuses: one small frozen dataclass per kind.

* key plans (:meth:`Ring.prepare_key`, cached per secret key): :class:`U64Key`,
  :class:`LimbKey`;
* packed ×_C forms of long-lived Enc2 matrices (:meth:`Ring.pack_matrix`, cached per
  matrix): :class:`LimbPacked` (the uint64 ring has none).
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol.crypto.ring.base import F64, U64, Elems


@dataclass(frozen=True, eq=False)
class U64Key:
    """A key as uint64 residues (small signed keys wrap mod 2^64, all matmul needs)."""

    key: U64


@dataclass(frozen=True, eq=False)
class LimbKey:
    """Toeplitz (limb-shift) matrices of one key: a row of limbs times it is A·sk, unreduced."""

    #: (N·K, T16) for rows of 16-bit limbs; output column t has weight 2^(16t)
    s16: F64
    #: |output| < 2^bits16
    bits16: int
    #: (N·K/2, K/2) for rows of 32-bit words (small keys, even K), output column w at 2^(32w)
    s32: F64 | None
    bits32: int


@dataclass(frozen=True, eq=False)
class LimbPacked:
    """An Enc2 matrix (..., R, C, K) as 32-bit words in float64, transposed."""

    #: (..., C·K32, R), rows in entry-major order (entry j, digit i) like digits()
    words: F64
    #: the matrix as given (int64 limbs or their uint16 storage form)
    data: Elems
    rows: int
    cols: int
    #: digits pieces of ``piece_bits`` keep every partial sum of d·M below 2^53
    piece_bits: int

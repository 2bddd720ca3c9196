"""Byte layout and sizes of RLWE and RGSW ciphertexts, with and without seeded parts.

Every residue is one little-endian uint64 word (canonical in [0, q_j)); a polynomial is k·n
words, prime-major (all n residues mod q_0, then mod q_1, …). No header: the parameter set and
the kind travel beside the bytes (issue 20 wires them into the protocol messages).

* RLWE (coefficient domain): full = b ‖ a; seeded = b ‖ seed (32 bytes), with
  a = INTT(expand_a(seed, 0)).
* RGSW (NTT domain): full = the 2d rows, each b ‖ a; seeded = the b parts of rows 0 … d−1 ‖
  seed ‖ rows d … 2d−1 in full. Rows d … 2d−1 have m·B^i added to their ``a`` part, so they
  can never be rebuilt from a seed: they always travel whole.

``packed=True`` in the size functions gives the bit-packed size (⌈log2 q_j⌉ bits per residue),
the least any encoding of these values needs; the layout above spends 64 bits per residue.

>>> from protocol.crypto.rlwe.params import get_ring_preset
>>> ps = get_ring_preset("rlwe-4096")
>>> rlwe_bytes(ps), rlwe_bytes(ps, seeded=True), rgsw_bytes(ps), rgsw_bytes(ps, seeded=True)
(131072, 65568, 1048576, 786464)
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from protocol.crypto.errors import CiphertextShapeError, ModulusRangeError
from protocol.crypto.rlwe.ciphertext import SEED_BYTES, RgswCiphertext, RlweCiphertext, expand_a
from protocol.crypto.rlwe.params import RingParamSet

U64 = npt.NDArray[np.uint64]


def poly_bytes(ps: RingParamSet, packed: bool = False) -> int:
    """Bytes of one polynomial of R_Q."""
    if packed:
        return -(-ps.n * sum(q.bit_length() for q in ps.primes) // 8)
    return 8 * ps.k * ps.n


def rlwe_bytes(ps: RingParamSet, seeded: bool = False, packed: bool = False) -> int:
    """Bytes of one RLWE ciphertext: 2 polynomials, or 1 and a seed."""
    one = poly_bytes(ps, packed)
    return one + SEED_BYTES if seeded else 2 * one


def rgsw_bytes(ps: RingParamSet, seeded: bool = False, packed: bool = False) -> int:
    """Bytes of one RGSW ciphertext: 4d polynomials, or 3d and a seed."""
    one = poly_bytes(ps, packed)
    d = ps.digits
    return 3 * d * one + SEED_BYTES if seeded else 4 * d * one


def sizes(ps: RingParamSet) -> dict[str, int]:
    """Every size figure of one parameter set (bench and docs)."""
    return {
        "rlwe": rlwe_bytes(ps),
        "rlwe_seeded": rlwe_bytes(ps, seeded=True),
        "rgsw": rgsw_bytes(ps),
        "rgsw_seeded": rgsw_bytes(ps, seeded=True),
        "rlwe_packed": rlwe_bytes(ps, packed=True),
        "rlwe_seeded_packed": rlwe_bytes(ps, seeded=True, packed=True),
        "rgsw_packed": rgsw_bytes(ps, packed=True),
        "rgsw_seeded_packed": rgsw_bytes(ps, seeded=True, packed=True),
    }


def _words(x: U64) -> bytes:
    return np.ascontiguousarray(x, dtype="<u8").tobytes()


def _read(ps: RingParamSet, buf: memoryview, count: int, where: str) -> U64:
    need = 8 * ps.k * ps.n * count
    if len(buf) < need:
        raise CiphertextShapeError(f"{where}: {len(buf)} bytes left, need {need}")
    x = np.frombuffer(buf[:need], dtype="<u8").astype(np.uint64).reshape(count, ps.k, ps.n)
    if (x >= np.array(ps.primes, dtype=np.uint64)[:, None]).any():
        raise ModulusRangeError(f"{where}: a residue is not below its prime")
    return x


def rlwe_to_bytes(c: RlweCiphertext, seeded: bool | None = None) -> bytes:
    """The wire bytes; seeded (b ‖ seed) by default when c has a seed."""
    use_seed = c.seed is not None if seeded is None else seeded
    if use_seed:
        if c.seed is None:
            raise ValueError("this RLWE ciphertext has no seed")
        return _words(c.data[0]) + c.seed
    return _words(c.data)


def rlwe_from_bytes(ps: RingParamSet, data: bytes, seeded: bool) -> RlweCiphertext:
    """Parse :func:`rlwe_to_bytes`; a seeded form re-expands a."""
    if len(data) != rlwe_bytes(ps, seeded):
        raise CiphertextShapeError(f"RLWE: {len(data)} bytes, expected {rlwe_bytes(ps, seeded)}")
    buf = memoryview(data)
    if not seeded:
        return RlweCiphertext(ps, np.ascontiguousarray(_read(ps, buf, 2, "RLWE")))
    from protocol.crypto.rlwe.rns import RnsContext  # the NTT kernels, only for this

    b = _read(ps, buf, 1, "RLWE b")[0]
    seed = bytes(buf[8 * ps.k * ps.n :])
    a = RnsContext.of(ps).intt(expand_a(ps, seed, 0))
    return RlweCiphertext(ps, np.ascontiguousarray(np.stack([b, a])), seed)


def rgsw_to_bytes(g: RgswCiphertext, seeded: bool | None = None) -> bytes:
    """The wire bytes; seeded by default when g has a seed."""
    use_seed = g.seed is not None if seeded is None else seeded
    if not use_seed:
        return _words(g.data)
    if g.seed is None:
        raise ValueError("this RGSW ciphertext has no seed")
    d = g.params.digits
    return _words(g.data[:d, 0]) + g.seed + _words(g.data[d:])


def rgsw_from_bytes(ps: RingParamSet, data: bytes, seeded: bool) -> RgswCiphertext:
    """Parse :func:`rgsw_to_bytes`; the seeded rows' ``a`` parts are re-expanded."""
    if len(data) != rgsw_bytes(ps, seeded):
        raise CiphertextShapeError(f"RGSW: {len(data)} bytes, expected {rgsw_bytes(ps, seeded)}")
    buf = memoryview(data)
    if not seeded:
        x = _read(ps, buf, 2 * ps.rows, "RGSW")
        return RgswCiphertext(ps, np.ascontiguousarray(x.reshape(ps.rows, 2, ps.k, ps.n)))
    d = ps.digits
    poly = 8 * ps.k * ps.n
    out = np.empty((ps.rows, 2, ps.k, ps.n), dtype=np.uint64)
    out[:d, 0] = _read(ps, buf, d, "RGSW seeded b parts")
    seed = bytes(buf[d * poly : d * poly + SEED_BYTES])
    for r in range(d):
        out[r, 1] = expand_a(ps, seed, r)
    rest = _read(ps, buf[d * poly + SEED_BYTES :], 2 * d, "RGSW full rows")
    out[d:] = rest.reshape(d, 2, ps.k, ps.n)
    return RgswCiphertext(ps, out, seed)

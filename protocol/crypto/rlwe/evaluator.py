"""The public evaluator: addition and the external product ×_C, one by one or in batches.

This is all an edge needs: it holds no key and imports nothing of
:mod:`protocol.crypto.rlwe.keys`. The external product of RGSW(m) = Z + m·G with an RLWE
ciphertext c = (b, a) decomposes both parts in the gadget, b = Σ_i b_i·B^i and a = Σ_i a_i·B^i
(balanced digits, :func:`protocol.crypto.rlwe.reference.decompose`), and returns

    c' = Σ_i b_i·row_i + Σ_i a_i·row_(d+i)     (NTT-domain multiply-accumulate, then INTT)

whose phase is m·(b + a·s) + Σ_i b_i·e_i + Σ_i a_i·e'_i: it decrypts to m·x
(see :mod:`protocol.crypto.rlwe.noise` for the noise). Cost: 2d·k forward NTTs of the digits,
2·2d·k·n multiply-accumulates, 2k inverse NTTs.

>>> from protocol.crypto.rlwe import keys
>>> from protocol.crypto.rlwe.params import get_ring_preset
>>> from protocol.crypto.rng import CryptoRng
>>> ps, rng = get_ring_preset("rlwe-4096@N64"), CryptoRng.from_seed(1)
>>> sk = keys.keygen(ps, rng)
>>> c = external_product(keys.enc2(sk, -7, rng), keys.enc(sk, 6, rng))
>>> keys.dec(sk, add(c, keys.enc(sk, 2, rng)))
-40
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from protocol.crypto.rlwe import ntt
from protocol.crypto.rlwe.ciphertext import RgswCiphertext, RlweCiphertext, same_params
from protocol.crypto.rlwe.rns import RnsContext


def add(x: RlweCiphertext, y: RlweCiphertext) -> RlweCiphertext:
    """x + y: decrypts to the sum of the messages (noises add)."""
    ps = same_params(x, y)
    ctx = RnsContext.of(ps)
    return RlweCiphertext(ps, ctx.add(x.data, y.data))


def sub(x: RlweCiphertext, y: RlweCiphertext) -> RlweCiphertext:
    """x − y."""
    ps = same_params(x, y)
    ctx = RnsContext.of(ps)
    return RlweCiphertext(ps, ctx.sub(x.data, y.data))


def add_many(cts: Sequence[RlweCiphertext]) -> RlweCiphertext:
    """Σ cts (at least one)."""
    out = cts[0]
    for c in cts[1:]:
        out = add(out, c)
    return out


def digits_ntt(c: RlweCiphertext) -> np.ndarray:
    """The 2d gadget digit polynomials of c (b's first, then a's), NTT domain (2d, k, n)."""
    ctx = RnsContext.of(c.params)
    dig = ctx.decompose(c.data)
    ntt.forward(dig, ctx.tables)
    return dig


def external_product(g: RgswCiphertext, c: RlweCiphertext) -> RlweCiphertext:
    """RGSW(m) ×_C RLWE(x): an RLWE ciphertext of m·x (coefficient domain)."""
    ps = same_params(g, c)
    ctx = RnsContext.of(ps)
    acc = ctx.mac(digits_ntt(c), g.data)
    ntt.inverse(acc, ctx.tables)
    return RlweCiphertext(ps, acc)


def external_product_batch(
    gs: Sequence[RgswCiphertext], cs: Sequence[RlweCiphertext]
) -> list[RlweCiphertext]:
    """Pairwise products gs[i] ×_C cs[i]; one RGSW against many RLWE when ``gs`` has one entry.

    The digits of an RLWE used by several products are decomposed and transformed once.
    """
    if len(gs) not in (1, len(cs)):
        raise ValueError(f"need 1 or {len(cs)} RGSW ciphertexts, got {len(gs)}")
    done: dict[int, np.ndarray] = {}
    out = []
    for i, c in enumerate(cs):
        g = gs[0] if len(gs) == 1 else gs[i]
        ps = same_params(g, c)
        ctx = RnsContext.of(ps)
        dig = done.get(id(c))
        if dig is None:
            dig = done[id(c)] = digits_ntt(c)
        acc = ctx.mac(dig, g.data)
        ntt.inverse(acc, ctx.tables)
        out.append(RlweCiphertext(ps, acc))
    return out


def chain(gs: Sequence[RgswCiphertext], c: RlweCiphertext) -> RlweCiphertext:
    """c ×_C gs[0] ×_C gs[1] …: the law's chains (innermost multiplier first)."""
    for g in gs:
        c = external_product(g, c)
    return c

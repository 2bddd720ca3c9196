"""The edge's whole job for one agent step: a pure function on ciphertexts.

It holds no key, no scale factor and no plaintext, and keeps nothing between calls: the
agent's evaluation keys and this step's ciphertexts go in, result ciphertexts come out.
Products of all edges of the agent are batched into one ×_C call per stage.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from protocol.control.dataflow import EdgeInput, EdgeOutput, EvalKeys
from protocol.crypto.errors import CiphertextShapeError
from protocol.crypto.lwe import Ciphertext, Context, Enc2Ciphertext


def _stack(ctx: Context, cts: Sequence[Ciphertext]) -> Ciphertext:
    return Ciphertext(ctx.params, np.stack([c.data for c in cts]))


def _stack2(ctx: Context, cts: Sequence[Enc2Ciphertext]) -> Enc2Ciphertext:
    return Enc2Ciphertext(ctx.params, np.stack([c.data for c in cts]))


def _pair(ctx: Context, c: Ciphertext) -> Ciphertext:
    """Repeat a batch of ciphertexts (E,) → (E, 2): one copy per component of z."""
    d = c.data[:, None]
    return Ciphertext(ctx.params, np.ascontiguousarray(np.repeat(d, 2, axis=1)))


def mult_shared(ctx: Context, m: Enc2Ciphertext, c: Ciphertext) -> Ciphertext:
    """×_C of one Enc2 multiplier (message shape ()) with every ciphertext of a batch.

    The multiplier is an evaluation key that lives for the whole session, so its packed form
    is built once (cached on the ciphertext) and reused for every row and every step.
    """
    if m.shape != ():
        raise CiphertextShapeError(f"shared multiplier must encrypt one integer, got {m.shape}")
    lead = c.shape
    flat = c.data.reshape((-1, *c.data.shape[len(lead) :]))
    out = [ctx.mult(m, Ciphertext(ctx.params, row)).data for row in flat]
    return Ciphertext(ctx.params, np.stack(out).reshape((*lead, *out[0].shape)))


def _chain(
    ctx: Context,
    inner: Ciphertext,
    z_inv: Enc2Ciphertext,
    z: Enc2Ciphertext,
    gain: Enc2Ciphertext,
) -> Ciphertext:
    """gain ×_C (z ×_C (z̃ ×_C inner)) for a batch of edges; result shape (E, 2)."""
    t = ctx.mult(z_inv, inner)  # (E,)
    t = ctx.mult(z, _pair(ctx, t))  # (E, 2)
    return mult_shared(ctx, gain, t)


def evaluate_step(ctx: Context, keys: EvalKeys, edges: Sequence[EdgeInput]) -> list[EdgeOutput]:
    """Every edge's gradient term, and on estimating edges compensation and ξ̄̄(t+1)."""
    if not edges:
        return []
    grad = _chain(
        ctx,
        _stack(ctx, [e.e for e in edges]),
        _stack2(ctx, [e.z_inv for e in edges]),
        _stack2(ctx, [e.z for e in edges]),
        keys.c1,
    )
    est_idx = [i for i, e in enumerate(edges) if e.estimator is not None]
    comp = xi_next = Ciphertext(ctx.params, grad.data[:0])  # replaced when any edge estimates
    if est_idx:
        ests = [edges[i].estimator for i in est_idx]
        comp = _chain(
            ctx,
            _stack(ctx, [s.mu for s in ests if s is not None]),
            _stack2(ctx, [edges[i].z_inv for i in est_idx]),
            _stack2(ctx, [edges[i].z for i in est_idx]),
            keys.c2,
        )
        carried = mult_shared(ctx, keys.one, _stack(ctx, [s.xi for s in ests if s is not None]))
        update = mult_shared(ctx, keys.gain, _stack(ctx, [s.y for s in ests if s is not None]))
        xi_next = ctx.add(carried, update)
    out: list[EdgeOutput] = []
    for i, e in enumerate(edges):
        g = Ciphertext(ctx.params, grad.data[i])
        if i in est_idx:
            j = est_idx.index(i)
            out.append(
                EdgeOutput(
                    e.edge,
                    g,
                    Ciphertext(ctx.params, comp.data[j]),
                    Ciphertext(ctx.params, xi_next.data[j]),
                )
            )
        else:
            out.append(EdgeOutput(e.edge, g))
    return out

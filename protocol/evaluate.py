"""The edge's whole job for one agent step: a pure function on ciphertexts.

It holds no key, no scale factor and no plaintext, and keeps nothing between calls: the
agent's evaluation keys and this step's ciphertexts go in, result ciphertexts come out.

Cost is dominated by reading the agent's per-step Enc2 matrices (at N=120 on the paper's
modulus each is 3025 × 121 entries), so each is read exactly once: z̃_k multiplies ē_k and
μ̄_k together, and each component of z_k multiplies both products. The evaluation keys live
for the session, so their packed ×_C form is built once and cached on them.

The function is family-generic: ``ctx`` is the LWE :class:`protocol.crypto.lwe.Context` or the
ring family's :class:`protocol.crypto.rlwe.batch.RingContext`; both give the same operations
(``mult_many``, ``add``, ``prepare_multiplier``) and constructors (``ciphertext``,
``enc2_ciphertext``) over the same message shapes (docs/crypto.md §7.8).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from protocol.control.dataflow import EdgeInput, EdgeOutput, EvalKeys
from protocol.crypto.errors import CiphertextShapeError
from protocol.crypto.lwe import Context

if TYPE_CHECKING:  # the edge loads the ring kernels (numba) only when it runs that family
    from protocol.crypto.rlwe.batch import RingContext


def _stack(ctx: Any, cts: Sequence[Any]) -> Any:
    return ctx.ciphertext(np.stack([c.data for c in cts]))


def _check_shapes(e: EdgeInput) -> None:
    """Every operand has the message shape its place in the dataflow requires."""
    want = {"z": (e.z.shape, (2,)), "z_inv": (e.z_inv.shape, ()), "e": (e.e.shape, ())}
    if e.estimator is not None:
        for name in ("y", "mu", "xi"):
            want[name] = (getattr(e.estimator, name).shape, ())
    for name, (got, need) in want.items():
        if got != need:
            raise CiphertextShapeError(
                f"edge {e.edge}: {name} must have message shape {need}, got {got}"
            )


def _edge_products(ctx: Any, edges: Sequence[EdgeInput]) -> list[Any]:
    """z̄ ×_C (z̃̄ ×_C [ē, μ̄]) per edge: shape (P, 2), P = 2 on an estimating edge, else 1.

    Each stage runs as one batch over all edges (Context.mult_many): the products are those
    of one ×_C at a time, with the per-product fixed costs paid once per stage.
    """
    inner = [
        (e.z_inv, _stack(ctx, [e.e] if e.estimator is None else [e.e, e.estimator.mu]))
        for e in edges
    ]
    ts = ctx.mult_many(inner)  # (P,) per edge
    outer = [
        (ctx.enc2_ciphertext(e.z.data[c]), t)
        for e, t in zip(edges, ts, strict=True)
        for c in (0, 1)
    ]
    parts = ctx.mult_many(outer)
    return [
        ctx.ciphertext(np.stack([parts[2 * k].data, parts[2 * k + 1].data], axis=1))
        for k in range(len(edges))
    ]


def evaluate_step(
    ctx: Context | RingContext, keys: EvalKeys, edges: Sequence[EdgeInput]
) -> list[EdgeOutput]:
    """Every edge's gradient term, and on estimating edges compensation and ξ̄̄(t+1)."""
    return _evaluate(ctx, keys, edges)


def _evaluate(ctx: Any, keys: EvalKeys, edges: Sequence[EdgeInput]) -> list[EdgeOutput]:
    # ctx is either family's context (checked by its own operations): typed Any here, since
    # each family's operations accept only that family's ciphertexts
    if not edges:
        return []
    if getattr(ctx, "packs_polynomials", False) and all(e.z.shape == () for e in edges):
        return _evaluate_packed(ctx, keys, edges)
    for e in edges:
        _check_shapes(e)
    for k in (keys.c1, keys.c2, keys.one, keys.gain):
        ctx.prepare_multiplier(k)
    products = _edge_products(ctx, edges)
    grads = _stack(ctx, [ctx.ciphertext(p.data[0]) for p in products])
    est_idx = [i for i, e in enumerate(edges) if e.estimator is not None]
    if est_idx:
        ests = [edges[i].estimator for i in est_idx]
        comps = _stack(ctx, [ctx.ciphertext(products[i].data[1]) for i in est_idx])
        grad, comp, carried, update = ctx.mult_many(
            [
                (keys.c1, grads),
                (keys.c2, comps),
                (keys.one, _stack(ctx, [s.xi for s in ests if s is not None])),
                (keys.gain, _stack(ctx, [s.y for s in ests if s is not None])),
            ]
        )
        xi_next = ctx.add(carried, update)
    else:
        (grad,) = ctx.mult_many([(keys.c1, grads)])
        comp = xi_next = ctx.ciphertext(grad.data[:0])  # no edge estimates
    out: list[EdgeOutput] = []
    for i, e in enumerate(edges):
        g = ctx.ciphertext(grad.data[i])
        if i in est_idx:
            j = est_idx.index(i)
            out.append(
                EdgeOutput(
                    e.edge,
                    g,
                    ctx.ciphertext(comp.data[j]),
                    ctx.ciphertext(xi_next.data[j]),
                )
            )
        else:
            out.append(EdgeOutput(e.edge, g))
    return out


def _check_packed(e: EdgeInput) -> None:
    """Every operand of a packed step (docs/crypto.md §7.9) encrypts one polynomial."""
    ops: dict[str, Any] = {"z": e.z, "z_inv": e.z_inv, "e": e.e}
    if e.estimator is not None:
        ops.update(y=e.estimator.y, mu=e.estimator.mu, xi=e.estimator.xi)
    for name, c in ops.items():
        if c.shape != ():
            raise CiphertextShapeError(
                f"edge {e.edge}: packed {name} must have message shape (), got {c.shape}"
            )


def _evaluate_packed(ctx: Any, keys: EvalKeys, edges: Sequence[EdgeInput]) -> list[EdgeOutput]:
    """The law on packed ring operands (docs/crypto.md §7.9): the same integers, fewer products.

    Per edge z is RGSW(X^σ_k·(z̄_x + z̄_y·X)); e is one RLWE whose coefficients hold ē (and μ̄,
    ȳ of estimating edges) at the agent's slots, usually one for all the agent's edges (the same
    object as every edge's e, y and mu), decomposed once here. Stage 1: z̄ ⊠ e per edge and
    Ḡ ⊠ y per estimating edge; stage 2: z̃̄ ⊠ (z̄ ⊠ e) per edge, summed over the edges (σ_k puts
    each edge's products on coefficients of its own); stage 3: c̄1 ⊠ and c̄2 ⊠ that one sum
    (one decomposition) and 1 ⊠ ξ̄̄ per estimating edge. Every edge's gradient is the same
    ciphertext, as is every compensation: the edge never needs the slot layout, only the
    agent reads coefficients.
    """
    for e in edges:
        _check_packed(e)
    for k in (keys.c1, keys.c2, keys.one, keys.gain):
        ctx.prepare_multiplier(k)
    ests = [e.estimator for e in edges if e.estimator is not None]
    first = ctx.mult_many([(e.z, e.e) for e in edges] + [(keys.gain, s.y) for s in ests])
    outer, updates = first[: len(edges)], first[len(edges) :]
    prods = ctx.mult_many([(e.z_inv, t) for e, t in zip(edges, outer, strict=True)])
    total = prods[0]
    for p in prods[1:]:
        total = ctx.add(total, p)
    gains = [(keys.c1, total)] + ([(keys.c2, total)] if ests else [])
    third = ctx.mult_many(gains + [(keys.one, s.xi) for s in ests])
    grad = third[0]
    comp = third[1] if ests else None
    carried = third[len(gains) :]
    out: list[EdgeOutput] = []
    j = 0
    for e in edges:
        if e.estimator is not None:
            out.append(EdgeOutput(e.edge, grad, comp, ctx.add(carried[j], updates[j])))
            j += 1
        else:
            out.append(EdgeOutput(e.edge, grad))
    return out

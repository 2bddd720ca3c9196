"""Wire blocks ↔ ciphertext objects: the one place both ends turn messages into ciphertexts.

The wire models (:mod:`protocol.messages`) carry :class:`~protocol.wire.CiphertextBlock`s; the
evaluator and the agent work on :mod:`protocol.control.dataflow` objects holding
:class:`~protocol.crypto.lwe.Ciphertext` / ``Enc2Ciphertext``. Decoding checks every block's
kind, message shape, parameter set and entries (< q) on the way in.

>>> from protocol.crypto.rng import CryptoRng
>>> from protocol.crypto.secret import secret_context_for
>>> ctx, rng = secret_context_for("paper@N1"), CryptoRng.from_seed(2)
>>> sk = ctx.keygen(rng)
>>> out = [df.EdgeOutput(edge="1-2", gradient=ctx.enc(sk, [3, 4], rng))]
>>> back = outputs_from_wire(outputs_to_wire(out), "paper@N1")
>>> ctx.dec(sk, back[0].gradient).tolist()
[3, 4]
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

from protocol.control import dataflow as df
from protocol.crypto.lwe import Ciphertext, Enc2Ciphertext
from protocol.messages import (
    EVAL_KEY_ORDER,
    EdgeInput,
    EdgeOutput,
    EstimatorInput,
    EvalKeys,
)
from protocol.wire import CiphertextBlock, block_from_ciphertext, ciphertext_from_block

__all__ = [
    "eval_keys_from_wire",
    "eval_keys_to_wire",
    "inputs_from_wire",
    "inputs_to_wire",
    "outputs_from_wire",
    "outputs_to_wire",
]


def _enc(block: CiphertextBlock, param_set: str, shape: tuple[int, ...] = ()) -> Ciphertext:
    ct = ciphertext_from_block(block, param_set, "enc", shape)
    assert isinstance(ct, Ciphertext)
    return ct


def _enc2(block: CiphertextBlock, param_set: str, shape: tuple[int, ...] = ()) -> Enc2Ciphertext:
    ct = ciphertext_from_block(block, param_set, "enc2", shape)
    assert isinstance(ct, Enc2Ciphertext)
    return ct


def eval_keys_to_wire(keys: df.EvalKeys) -> EvalKeys:
    """The agent's Enc2 gain keys as wire blocks."""
    return EvalKeys(**{name: block_from_ciphertext(getattr(keys, name)) for name in EVAL_KEY_ORDER})


def eval_keys_from_wire(keys: EvalKeys, param_set: str) -> df.EvalKeys:
    """A Register's four Enc2 gain keys as ciphertext objects (entries checked < q)."""
    return df.EvalKeys(**{n: _enc2(getattr(keys, n), param_set) for n in EVAL_KEY_ORDER})


def inputs_to_wire(inputs: Iterable[df.EdgeInput]) -> tuple[EdgeInput, ...]:
    """One step's per-edge ciphertexts as wire models."""
    out = []
    for e in inputs:
        est = None
        if e.estimator is not None:
            s = e.estimator
            est = EstimatorInput(
                y=block_from_ciphertext(s.y),
                mu=block_from_ciphertext(s.mu),
                xi=block_from_ciphertext(s.xi),
            )
        out.append(
            EdgeInput(
                edge=e.edge,
                z=block_from_ciphertext(e.z),
                z_inv=block_from_ciphertext(e.z_inv),
                e=block_from_ciphertext(e.e),
                estimator=est,
            )
        )
    return tuple(out)


def inputs_from_wire(edges: Sequence[EdgeInput], param_set: str) -> list[df.EdgeInput]:
    """A step's per-edge blocks as the evaluator's input objects."""
    out: list[df.EdgeInput] = []
    for e in edges:
        est = None
        if e.estimator is not None:
            s = e.estimator
            est = df.EstimatorInput(
                y=_enc(s.y, param_set), mu=_enc(s.mu, param_set), xi=_enc(s.xi, param_set)
            )
        out.append(
            df.EdgeInput(
                edge=e.edge,
                z=_enc2(e.z, param_set, (2,)),
                z_inv=_enc2(e.z_inv, param_set),
                e=_enc(e.e, param_set),
                estimator=est,
            )
        )
    return out


def outputs_to_wire(outputs: Iterable[df.EdgeOutput]) -> tuple[EdgeOutput, ...]:
    """The evaluator's result ciphertexts as wire models."""
    return tuple(
        EdgeOutput(
            edge=o.edge,
            gradient=block_from_ciphertext(o.gradient),
            compensation=None if o.compensation is None else block_from_ciphertext(o.compensation),
            xi_next=None if o.xi_next is None else block_from_ciphertext(o.xi_next),
        )
        for o in outputs
    )


def outputs_from_wire(edges: Sequence[EdgeOutput], param_set: str) -> list[df.EdgeOutput]:
    """A result's blocks as ciphertext objects (kind, shape and parameter set checked)."""
    return [
        df.EdgeOutput(
            edge=o.edge,
            gradient=_enc(o.gradient, param_set, (2,)),
            compensation=None if o.compensation is None else _enc(o.compensation, param_set, (2,)),
            xi_next=None if o.xi_next is None else _enc(o.xi_next, param_set),
        )
        for o in edges
    ]

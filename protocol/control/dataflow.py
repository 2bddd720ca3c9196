"""The ciphertexts of one agent step, as both ends see them (the paper's dataflow, Fig. 1).

Agent → edge, per incident edge k: Enc2(z̄_k) (2 components), Enc2(z̃̄_k), Enc(ē_k); and on
estimating edges Enc(ȳ_k), Enc(μ̄_k) and the carried state Enc(ξ̄̄_k). Once, at registration:
Enc2(c̄1), Enc2(c̄2), Enc2(1), Enc2(Ḡ) — the agent's private gains as evaluation keys.
Edge → agent, per edge: the gradient term (2 components), and on estimating edges the
compensation term (2 components) and ξ̄̄_k(t+1).

On the Ring-LWE/RGSW family the same fields carry the step packed (docs/crypto.md §7.9): z is
RGSW(X^σ·(z̄_x + z̄_y·X)) of message shape (); e, estimator.y and estimator.mu are one RLWE
shared by all the agent's edges; every gradient (and compensation) is one RLWE shared by all
edges, each edge's values at its own coefficients.
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol.crypto.lwe import Ciphertext, Enc2Ciphertext


@dataclass(frozen=True, eq=False)
class EvalKeys:
    """Enc2 of the agent's integer gains; made once, offline, stored by the edge."""

    c1: Enc2Ciphertext
    c2: Enc2Ciphertext
    one: Enc2Ciphertext
    gain: Enc2Ciphertext


@dataclass(frozen=True, eq=False)
class EstimatorInput:
    """Estimating-edge inputs: ȳ = ⌈(e^tail − μ̂)/s2⌋, μ̄ = ⌈μ̂/s_mu⌋ and the state ξ̄̄(t)."""

    y: Ciphertext
    mu: Ciphertext
    xi: Ciphertext


@dataclass(frozen=True, eq=False)
class EdgeInput:
    """One edge's step inputs; ``edge`` is the 1-based label ``TAIL-HEAD``."""

    edge: str
    z: Enc2Ciphertext
    z_inv: Enc2Ciphertext
    e: Ciphertext
    estimator: EstimatorInput | None = None


@dataclass(frozen=True, eq=False)
class EdgeOutput:
    """One edge's results: Enc(c̄1·z̄·z̃̄·ē) (2), Enc(c̄2·z̄·z̃̄·μ̄) (2), Enc(ξ̄̄(t+1))."""

    edge: str
    gradient: Ciphertext
    compensation: Ciphertext | None = None
    xi_next: Ciphertext | None = None

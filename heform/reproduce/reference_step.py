"""One whole agent step on the pure-Python-integer implementation (the paper's style).

The same operations, in the same order, as ``EncryptedAgent.prepare`` → ``evaluate_step`` →
``EncryptedAgent.finish``: quantize, Enc2(z̄_x), Enc2(z̄_y), Enc2(z̃̄), Enc(ē) per edge and on the
estimating edge Enc(ȳ), Enc(μ̄) with the carried Enc(ξ̄̄); then the edge's ×_C chains
ē ×_C z̃̄ ×_C z̄ ×_C c̄1, μ̄ ×_C z̃̄ ×_C z̄ ×_C c̄2 and ξ̄̄ ×_C 1 + ȳ ×_C Ḡ; then Dec, rescale and sum —
every one of them on :class:`protocol.crypto.reference.Reference` (lists of Python ints).

It exists to time what the paper's implementation would spend on one control step, and to check
that it decrypts to the same integers as the vectorised path (:func:`side_by_side`).
"""

from __future__ import annotations

import math
import random
import time
from dataclasses import dataclass, field
from typing import Final

import numpy as np
import numpy.typing as npt

from protocol.control.encoding import Encoding
from protocol.control.law import AgentLaw, AgentMeasurement
from protocol.control.quantizers import quantize_log, quantize_uniform
from protocol.crypto.params import ParamSet
from protocol.crypto.reference import Mat, Reference, Vec

__all__ = ["ReferenceAgent", "ReferenceStep", "SideBySide", "side_by_side"]

# Seed salt so that a ReferenceAgent's stream never equals another seeded stream of a run.
_SEED_SALT: Final[int] = 0x5EF


@dataclass(frozen=True)
class ReferenceStep:
    """What one reference step produced: u_i, every decrypted integer, and its wall time."""

    u: npt.NDArray[np.float64]
    gradient: dict[int, list[int]]  # edge → Dec of c̄1·z̄·z̃̄·ē (2 components)
    compensation: dict[int, list[int]]  # estimating edge → Dec of c̄2·z̄·z̃̄·μ̄
    xi: dict[int, int]  # estimating edge → Dec of ξ̄̄(t+1)
    seconds: float
    encrypt_seconds: float
    evaluate_seconds: float
    decrypt_seconds: float


@dataclass
class _EdgeCts:
    """One edge's ciphertexts and the agent-private scales of the step in flight."""

    edge: int
    sign: int
    z: tuple[Mat, Mat]
    z_inv: Mat
    e: Vec
    scale_grad: npt.NDArray[np.float64]
    y: Vec | None = None
    mu: Vec | None = None
    xi: Vec | None = None
    scale_comp: npt.NDArray[np.float64] | None = None


@dataclass
class _EdgeResult:
    """One edge's result ciphertexts (what the edge would send back)."""

    gradient: tuple[Vec, Vec]
    compensation: tuple[Vec, Vec] | None = None
    xi_next: Vec | None = None


@dataclass
class ReferenceAgent:
    """Agent i's key, evaluation keys and estimator ciphertexts as Python integers."""

    law: AgentLaw
    params: ParamSet
    encoding: Encoding = field(default_factory=Encoding)
    seed: int = 0

    def __post_init__(self) -> None:
        """Key generation and the offline Enc2 of the gains (not part of a step's time)."""
        self.encoding.check(self.params, self.law.gains)
        self.ref = Reference(self.params, random.Random(hash((_SEED_SALT, self.seed))))
        self._sk = self.ref.keygen()
        gains, enc = self.law.gains, self.encoding
        c1_bar, s_c1 = quantize_log(np.array([gains.c1]), enc.sp_gain)
        c2_bar, s_c2 = quantize_log(np.array([gains.c2]), enc.sp_gain)
        self._s_c1, self._s_c2 = float(s_c1[0]), float(s_c2[0])
        self._c1 = self.ref.enc2(self._sk, int(c1_bar[0]))
        self._c2 = self.ref.enc2(self._sk, int(c2_bar[0]))
        self._one = self.ref.enc2(self._sk, 1)
        self._gain = self.ref.enc2(self._sk, enc.gain_bar(gains))
        self._xi_ct: dict[int, Vec] = {
            k: self.ref.enc(self._sk, 0) for k in self.law.estimating_edges
        }
        self._mu_hat: dict[int, float] = dict.fromkeys(self.law.estimating_edges, 0.0)

    def mu_hat(self) -> dict[int, float]:
        """μ̂_k from the last decryption of ξ̄̄_k."""
        return dict(self._mu_hat)

    def _encrypt(self, measurement: AgentMeasurement) -> list[_EdgeCts]:
        """The agent's half before the edge: quantize and encrypt every input of the step."""
        enc, ref, sk = self.encoding, self.ref, self._sk
        errors = self.law.distance_errors(measurement)
        out = []
        for e in self.law.edges:
            z = self.law.z(measurement, e)
            norm = math.hypot(float(z[0]), float(z[1]))
            z_bar, s_z = quantize_log(z, enc.sp_z)
            zi_bar, s_zi = quantize_log(np.array([1.0 / norm]), enc.sp_zinv)
            e_bar, s_e = quantize_log(np.array([errors[e.edge]]), enc.sp_e)
            cts = _EdgeCts(
                edge=e.edge,
                sign=e.sign,
                z=(ref.enc2(sk, int(z_bar[0])), ref.enc2(sk, int(z_bar[1]))),
                z_inv=ref.enc2(sk, int(zi_bar[0])),
                e=ref.enc(sk, int(e_bar[0])),
                scale_grad=self._s_c1 * s_z * s_zi[0] * s_e[0],
            )
            if e.estimating:
                mu_hat = self._mu_hat[e.edge]
                y = float(np.clip(errors[e.edge] - mu_hat, -enc.y_max, enc.y_max))
                y_bar = int(quantize_uniform(np.array([y]), 1.0 / enc.s2)[0])
                mu_bar = int(quantize_uniform(np.array([mu_hat]), 1.0 / enc.s_mu)[0])
                cts.y, cts.mu = ref.enc(sk, y_bar), ref.enc(sk, mu_bar)
                cts.xi = self._xi_ct[e.edge]
                cts.scale_comp = self._s_c2 * s_z * s_zi[0] / enc.s_mu
            out.append(cts)
        return out

    def _chain(self, inner: Vec, z_inv: Mat, z: tuple[Mat, Mat], gain: Mat) -> tuple[Vec, Vec]:
        """gain ×_C (z ×_C (z̃ ×_C inner)) per component, as the edge's _chain does."""
        ref = self.ref
        t = ref.mult(z_inv, inner)
        return ref.mult(gain, ref.mult(z[0], t)), ref.mult(gain, ref.mult(z[1], t))

    def _evaluate(self, edges: list[_EdgeCts]) -> list[_EdgeResult]:
        """The edge's half: only ciphertexts and the evaluation keys go in."""
        out = []
        for c in edges:
            res = _EdgeResult(self._chain(c.e, c.z_inv, c.z, self._c1))
            if c.mu is not None and c.y is not None and c.xi is not None:
                res.compensation = self._chain(c.mu, c.z_inv, c.z, self._c2)
                res.xi_next = self.ref.add(
                    self.ref.mult(self._one, c.xi), self.ref.mult(self._gain, c.y)
                )
            out.append(res)
        return out

    def _decrypt(self, edges: list[_EdgeCts], results: list[_EdgeResult]) -> ReferenceStep:
        """The agent's half after the edge: Dec, rescale, sum; advance μ̂ (times filled later)."""
        ref, sk, u = self.ref, self._sk, np.zeros(2)
        grad: dict[int, list[int]] = {}
        comp: dict[int, list[int]] = {}
        xi: dict[int, int] = {}
        for c, r in zip(edges, results, strict=True):
            grad[c.edge] = [ref.dec(sk, g) for g in r.gradient]
            u -= c.sign * np.asarray(grad[c.edge], dtype=float) / c.scale_grad
            if r.compensation is not None and r.xi_next is not None and c.scale_comp is not None:
                comp[c.edge] = [ref.dec(sk, h) for h in r.compensation]
                u += np.asarray(comp[c.edge], dtype=float) / c.scale_comp
                xi[c.edge] = ref.dec(sk, r.xi_next)
                self._xi_ct[c.edge] = r.xi_next
                self._mu_hat[c.edge] = self.encoding.s1 * self.encoding.s2 * xi[c.edge]
        return ReferenceStep(u, grad, comp, xi, 0.0, 0.0, 0.0, 0.0)

    def step(self, measurement: AgentMeasurement) -> ReferenceStep:
        """One whole step (encrypt → evaluate → decrypt), timed with perf_counter per phase."""
        t0 = time.perf_counter()
        edges = self._encrypt(measurement)
        t1 = time.perf_counter()
        results = self._evaluate(edges)
        t2 = time.perf_counter()
        out = self._decrypt(edges, results)
        t3 = time.perf_counter()
        return ReferenceStep(
            out.u, out.gradient, out.compensation, out.xi, t3 - t0, t1 - t0, t2 - t1, t3 - t2
        )


@dataclass(frozen=True)
class SideBySide:
    """Both implementations on the same measurements: agreement and each one's step times."""

    checked: int
    agree: int
    fast_seconds: list[float]
    reference_seconds: list[float]


def side_by_side(
    law: AgentLaw,
    params: ParamSet,
    measurements: list[AgentMeasurement],
    seed: int = 0,
    warmup: int = 1,
) -> SideBySide:
    """Step the fast path and the reference on the same measurements; compare every integer.

    The first ``warmup`` steps are compared but not timed: the fast path converts its evaluation
    keys once (packed on their first step), a one-off cost that is not a step's cost.

    The fast path's integers are the exact products it expects (``StepPrivate``), and its own
    decryptions are checked against them (``decrypt_errors``); the reference's decryptions must
    equal the same integers and the two u_i must be identical. Both states start at ξ̄̄ = 0 and
    see the same inputs, so they stay in step.
    """
    from agent_client.encrypted import EncryptedAgent
    from protocol.crypto.rng import CryptoRng
    from protocol.evaluate import evaluate_step

    fast = EncryptedAgent(law, params, rng=CryptoRng.from_seed(seed))
    ref = ReferenceAgent(law, params, seed=seed)
    agree = 0
    fast_times: list[float] = []
    ref_times: list[float] = []
    for i, m in enumerate(measurements):
        t0 = time.perf_counter()
        inputs, private = fast.prepare(m)
        u_fast = fast.finish(evaluate_step(fast.ctx, fast.eval_keys, inputs), private)
        fast_seconds = time.perf_counter() - t0
        r = ref.step(m)
        if i >= warmup:
            fast_times.append(fast_seconds)
            ref_times.append(r.seconds)
        same = fast.decrypt_errors == 0 and bool(np.array_equal(u_fast, r.u))
        for pe in private.edges:
            same = same and r.gradient[pe.edge] == pe.expect_grad
            if pe.expect_comp is not None:
                same = same and r.compensation.get(pe.edge) == pe.expect_comp
                same = same and r.xi.get(pe.edge) == pe.expect_xi
        agree += int(same)
    return SideBySide(len(measurements), agree, fast_times, ref_times)

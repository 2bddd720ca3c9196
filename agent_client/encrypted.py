"""The agent's side of the encrypted law: it holds the key and every scale factor.

One step: measure → quantize → Enc / Enc2 → (edge evaluates) → decrypt → rescale → sum over
its edges → u_i. The agent also watches the noise of its estimator state (``evolve`` mode)
and, because it knows every integer it encrypted, checks each decryption against the exact
integer product (a diagnostic that costs no extra ciphertext work).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final, Literal

import numpy as np
import numpy.typing as npt

from protocol.control.dataflow import EdgeInput, EdgeOutput, EstimatorInput, EvalKeys
from protocol.control.encoding import AnyParams, Encoding, noise_scale
from protocol.control.law import AgentLaw, AgentMeasurement
from protocol.control.quantizers import QuantizerError, quantize_log, quantize_uniform
from protocol.crypto.errors import CiphertextShapeError, NoiseBudgetError
from protocol.crypto.lwe import Ciphertext, Enc2Ciphertext
from protocol.crypto.pool import ZeroPool
from protocol.crypto.rlwe.params import RingParamSet
from protocol.crypto.rlwe.secret import RgswPool, RingSecretContext
from protocol.crypto.rng import CryptoRng
from protocol.crypto.secret import SecretContext

log = logging.getLogger("heform.agent")

StateMode = Literal["evolve", "refresh"]
#: warn when the estimator state has used this fraction of its noise budget L/2
NOISE_WARN_FRACTION: Final = 1 / 16


class NoiseBudgetWarning(UserWarning):
    """The estimator state's noise approaches L/2 (evolve mode): refresh or re-key soon."""


class ResultRejected(ValueError):
    """A step's result failed a check and was not applied (u, ξ̄̄ and μ̂ did not move).

    ``checks`` names what failed: ``mismatch`` (a decryption is not the integer the agent
    expects; only with ``verify``), ``range`` (a value no quantised input can produce),
    ``noise`` (noise beyond the worst case of its chain).
    """

    def __init__(self, message: str, checks: frozenset[str]) -> None:
        super().__init__(message)
        self.checks = checks


@dataclass
class _EdgePrivate:
    """What the agent remembers about one edge of the step in flight (never sent)."""

    edge: int
    label: str
    sign: int
    scale_grad: npt.NDArray[np.float64]  # S_c1·S_z·S_z̃·S_e per component
    scale_comp: npt.NDArray[np.float64] | None
    expect_grad: list[int]
    expect_comp: list[int] | None
    expect_xi: int | None
    #: packed ring step (docs/crypto.md §7.9): the coefficients each result is read from
    slots: tuple[list[int], list[int], list[int]] | None = None


@dataclass
class StepPrivate:
    """The agent-private half of a step: scale factors and expected integers."""

    edges: list[_EdgePrivate] = field(default_factory=list)


@dataclass
class NoiseWatch:
    """Measured noise of the estimator state and the predicted first wrong decryption."""

    budget: int
    history: list[tuple[int, int]] = field(default_factory=list)
    warned_at: int | None = None
    # max |e_t|/t so far: kept as records arrive (a rescan each step grows with the run)
    _max_rate: float = 0.0

    def record(self, step: int, noise_abs: int) -> None:
        """Remember |noise| of the state at ``step``; warn once when the budget runs low."""
        self.history.append((step, noise_abs))
        if step > 0:
            self._max_rate = max(self._max_rate, noise_abs / step)
        predicted = self.predicted_failure_step()
        low = noise_abs >= NOISE_WARN_FRACTION * self.budget
        soon = predicted is not None and predicted - step <= max(10, step // 4)
        if self.warned_at is None and (low or soon):
            self.warned_at = step
            log.warning(
                "estimator state noise %d of budget %d at step %d; predicted first wrong "
                "decryption at step %s — use --mode refresh for an unbounded horizon",
                noise_abs,
                self.budget,
                step,
                predicted,
            )

    def growth_per_step(self) -> float:
        """Worst observed growth rate of |noise| (max over the record of |e_t|/t)."""
        return self._max_rate

    def predicted_failure_step(self) -> int | None:
        """Step at which linear extrapolation of the worst observed rate reaches L/2."""
        rate = self.growth_per_step()
        if rate <= 0:
            return None
        return int(self.budget / rate)


class EncryptedAgent:
    """Agent i's key, evaluation keys, estimator ciphertexts and quantizers."""

    def __init__(
        self,
        law: AgentLaw,
        params: AnyParams,
        *,
        encoding: Encoding | None = None,
        mode: StateMode = "evolve",
        rng: CryptoRng | None = None,
        estimator: bool = True,
        pool_capacity: int = 0,
        verify: bool = True,
    ) -> None:
        self.law = law
        self.params = params
        self.encoding = encoding or Encoding()
        self.encoding.check(params, law.gains)
        if mode not in ("evolve", "refresh"):
            raise ValueError(f"mode must be 'evolve' or 'refresh', got {mode!r}")
        self.mode: StateMode = mode
        self.estimator = estimator
        self.verify = verify
        # The family's secret side behind one interface (docs/crypto.md §7.8): the LWE
        # SecretContext, or the ring family's RingSecretContext (RLWE/RGSW batches).
        self.ctx: Any = (
            RingSecretContext(params) if isinstance(params, RingParamSet) else SecretContext(params)
        )
        #: the ring family runs the law packed (docs/crypto.md §7.9); the LWE path never does
        self.packed = isinstance(params, RingParamSet)
        self._rng = rng or CryptoRng()
        self._sk = self.ctx.keygen(self._rng)
        self.pool: ZeroPool | RgswPool | None = None
        gains, enc = law.gains, self.encoding
        c1_bar, self._s_c1 = quantize_log(np.array([gains.c1]), enc.sp_gain)
        c2_bar, self._s_c2 = quantize_log(np.array([gains.c2]), enc.sp_gain)
        self._c1_bar, self._c2_bar = int(c1_bar[0]), int(c2_bar[0])
        self._gain_bar = enc.gain_bar(gains)
        self.eval_keys = EvalKeys(
            c1=self.ctx.enc2(self._sk, self._c1_bar, self._rng),
            c2=self.ctx.enc2(self._sk, self._c2_bar, self._rng),
            one=self.ctx.enc2(self._sk, 1, self._rng),
            gain=self.ctx.enc2(self._sk, self._gain_bar, self._rng),
        )
        # ξ̄̄(0) = 0 on every estimating edge; the state lives only as a ciphertext.
        self._xi_ct: dict[int, Ciphertext] = {
            k: self.ctx.enc(self._sk, 0, self._rng) for k in law.estimating_edges
        }
        self._xi_int: dict[int, int] = dict.fromkeys(law.estimating_edges, 0)
        self._mu_hat: dict[int, float] = dict.fromkeys(law.estimating_edges, 0.0)
        self.noise_watch = NoiseWatch(budget=noise_scale(params) // 2)
        # Worst-case |noise| of each checked result: anything beyond it was not computed by
        # the law on our ciphertexts. _xi_noise_max bounds the state ciphertext we hold (sent
        # back in evolve mode): one step's worst more per accepted step.
        enc_ = self.encoding
        self._chain_noise_max = enc_.chain_noise_worst(params, len(law.edges))
        if self.packed and 2 * self._chain_noise_max >= noise_scale(params):
            raise NoiseBudgetError(
                f"the packed step of {len(law.edges)} edges can reach noise "
                f"{self._chain_noise_max}, not below Δ/2 on {params.name!r} (docs/crypto.md §7.9)"
            )
        self._state_step_noise_max = enc_.per_step_state_noise_worst(params, gains)
        self._xi_noise_max: dict[int, int] = dict.fromkeys(law.estimating_edges, params.error_max)
        self._grad_max = enc_.gradient_product_bound
        self._comp_max = enc_.compensation_product_bound
        self.rejected_results = 0
        self.decrypt_errors = 0
        self.noise_bits_used_max = 0.0
        self.steps = 0
        # Last: the key and the evaluation keys are the same whether or not a pool runs.
        if pool_capacity > 0:
            self.start_pool(pool_capacity)

    def start_pool(self, capacity: int) -> None:
        """Precompute up to ``capacity`` Enc2 zero blocks in a background thread.

        The pool's stream is spawned from the agent's stream *now*: an agent whose stream is
        deterministic at first (a key file's seed) starts its pool only once that stream is
        fresh, or every restart would hand out the same encryptions of zero again.
        """
        if self.pool is not None:
            raise RuntimeError("the agent's zero pool is already running")
        if isinstance(self.params, RingParamSet):
            # one RGSW of zero per Enc2, filled by the pool's daemon thread
            self.pool = RgswPool(self._sk, capacity=capacity, rng=self._rng.spawn("pool"))
            return
        self.pool = ZeroPool(
            self.ctx,
            self._sk,
            capacity=capacity,
            rng=self._rng.spawn("pool"),
            batch=self.enc2_per_step,
        )

    def __repr__(self) -> str:
        return f"EncryptedAgent(agent={self.law.agent + 1}, params={self.params.name!r})"

    @property
    def enc2_per_step(self) -> int:
        """Enc2 ciphertexts one step makes: z̄ (2 components, or 1 packed) and z̃̄ per edge."""
        return (2 if self.packed else 3) * len(self.law.edges)

    @property
    def agent(self) -> int:
        """0-based agent index."""
        return self.law.agent

    def mu_hat(self) -> dict[int, float]:
        """μ̂_k = s1·s2·ξ̄̄_k from the last decryption."""
        return dict(self._mu_hat)

    def _enc2(self, m: object) -> Enc2Ciphertext:
        return self.ctx.enc2(self._sk, m, self._rng, pool=self.pool)

    def prepare(self, measurement: AgentMeasurement) -> tuple[list[EdgeInput], StepPrivate]:
        """Quantize and encrypt this step's inputs; keep the scale factors private."""
        enc = self.encoding
        inputs: list[EdgeInput] = []
        enc2_msgs: list[int] = []  # z̄_x, z̄_y, z̃̄ of every edge, in edge order
        enc_msgs: list[int] = []  # ē of every edge, [ξ̄̄,] ȳ, μ̄ of estimating ones
        pending: list[tuple[str, int, tuple[int, int | None] | None, int]] = []
        private = StepPrivate()
        errors = self.law.distance_errors(measurement)
        edges = self.law.edges
        # The quantizers are element-wise: one call per kind for all edges gives the same
        # integers and scales as one call per edge (≈ 0.1 ms each saved on a slow host).
        zs = np.array([self.law.z(measurement, e) for e in edges], dtype=float).reshape(-1, 2)
        inv_norms = np.array([1.0 / math.hypot(float(z[0]), float(z[1])) for z in zs])
        z_bars, s_zs = quantize_log(zs, enc.sp_z)
        zi_bars, s_zis = quantize_log(inv_norms, enc.sp_zinv)
        e_bars, s_es = quantize_log(np.array([errors[e.edge] for e in edges]), enc.sp_e)
        for k, e in enumerate(edges):
            z_bar, s_z = z_bars[k], s_zs[k]
            zi, ei = int(zi_bars[k]), int(e_bars[k])
            scale_grad = self._s_c1[0] * s_z * s_zis[k] * s_es[k]
            est_at: tuple[int, int | None] | None = None  # where ȳ (and ξ̄̄) sit in enc_msgs
            scale_comp = expect_comp = expect_xi = None
            if e.estimating and self.estimator:
                mu_hat = self._mu_hat[e.edge]
                if abs(mu_hat) > enc.mu_max:
                    raise QuantizerError(
                        f"μ̂ = {mu_hat:.4g} on edge {e.label} exceeds the encoding bound "
                        f"mu_max = {enc.mu_max}"
                    )
                y = errors[e.edge] - mu_hat
                y_clip = float(np.clip(y, -enc.y_max, enc.y_max))
                y_bar = int(quantize_uniform(np.array([y_clip]), 1.0 / enc.s2)[0])
                mu_bar = int(quantize_uniform(np.array([mu_hat]), 1.0 / enc.s_mu)[0])
                # ȳ, μ̄ (and ξ̄̄ when re-encrypted) join the step's one Enc call below.
                xi_at = None
                if self.mode != "evolve":
                    xi_at = len(enc_msgs)
                    enc_msgs.append(self._xi_int[e.edge])
                est_at = (len(enc_msgs), xi_at)
                enc_msgs.extend([y_bar, mu_bar])
                scale_comp = self._s_c2[0] * s_z * s_zis[k] / enc.s_mu
                expect_comp = [self._c2_bar * int(zc) * zi * mu_bar for zc in z_bar]
                expect_xi = self._xi_int[e.edge] + self._gain_bar * y_bar
            enc2_msgs.extend([int(z_bar[0]), int(z_bar[1]), zi])
            pending.append((e.label, len(enc_msgs), est_at, e.edge))
            enc_msgs.append(ei)
            private.edges.append(
                _EdgePrivate(
                    edge=e.edge,
                    label=e.label,
                    sign=e.sign,
                    scale_grad=np.asarray(scale_grad, dtype=float),
                    scale_comp=None if scale_comp is None else np.asarray(scale_comp, dtype=float),
                    expect_grad=[self._c1_bar * int(zc) * zi * ei for zc in z_bar],
                    expect_comp=expect_comp,
                    expect_xi=expect_xi,
                )
            )
        if self.packed:
            return self._encrypt_packed(enc2_msgs, enc_msgs, pending, private), private
        # All Enc2 of the step in one call: with a pool their masks are one contiguous
        # pooled block, handed out as views; on the wire each is still its own block. All
        # Enc likewise (one call instead of one per integer: ≈ 0.1 ms each at N = 10).
        both = self._enc2(enc2_msgs).data if pending else None
        encs = self.ctx.enc(self._sk, enc_msgs, self._rng).data if pending else None
        for k, (label, e_at, est_at, edge) in enumerate(pending):
            assert both is not None and encs is not None
            e_ct = self.ctx.ciphertext(encs[e_at])
            est_in: EstimatorInput | None = None
            if est_at is not None:
                y_at, xi_at = est_at
                est_in = EstimatorInput(
                    y=self.ctx.ciphertext(encs[y_at]),
                    mu=self.ctx.ciphertext(encs[y_at + 1]),
                    xi=(self._xi_ct[edge] if xi_at is None else self.ctx.ciphertext(encs[xi_at])),
                )
            inputs.append(
                EdgeInput(
                    edge=label,
                    z=self.ctx.enc2_ciphertext(both[3 * k : 3 * k + 2]),
                    z_inv=self.ctx.enc2_ciphertext(both[3 * k + 2]),
                    e=e_ct,
                    estimator=est_in,
                )
            )
        return inputs, private

    def _encrypt_packed(
        self,
        enc2_msgs: list[int],
        enc_msgs: list[int],
        pending: list[tuple[str, int, tuple[int, int | None] | None, int]],
        private: StepPrivate,
    ) -> list[EdgeInput]:
        """The step's inputs packed (docs/crypto.md §7.9): the same integers, fewer ciphertexts.

        One RLWE A of width L = 4(K + J) (K edges, J of them estimating): ē_k at 4k, μ̄_k at
        4k+2, and the j-th estimating edge's ȳ at 4(K+j), where its state ξ̄̄ lives too. Edge k's
        z̄ is RGSW(X^σ·(z̄_x + z̄_y·X)) with σ = k·L, so z̃̄ ⊠ z̄ ⊠ A holds z̄_x·z̃̄·ē, z̄_y·z̃̄·ē,
        z̄_x·z̃̄·μ̄, z̄_y·z̃̄·μ̄ at σ + 4k … σ + 4k+3 and nothing outside [σ, σ + L): the edges'
        products sum without touching each other.
        """
        if not pending:
            return []
        big_k = len(pending)
        n_est = sum(1 for p in pending if p[2] is not None)
        width = 4 * (big_k + n_est)
        if big_k * width > self.params.n:
            raise QuantizerError(
                f"{big_k} edges need {big_k * width} slots, more than the ring degree "
                f"{self.params.n}"
            )
        a_poly = [0] * width
        xi_polys: list[list[int]] = []
        y_slot: list[int | None] = []
        j = 0
        for k, (_label, e_at, est_at, _edge) in enumerate(pending):
            a_poly[4 * k] = enc_msgs[e_at]
            if est_at is None:
                y_slot.append(None)
                continue
            y_at, xi_at = est_at
            slot = 4 * (big_k + j)
            j += 1
            a_poly[4 * k + 2] = enc_msgs[y_at + 1]  # μ̄
            a_poly[slot] = enc_msgs[y_at]  # ȳ
            y_slot.append(slot)
            if xi_at is not None:  # refresh: ξ̄̄ re-encrypted at its slot
                poly = [0] * (slot + 1)
                poly[slot] = enc_msgs[xi_at]
                xi_polys.append(poly)
        polys: list[list[int]] = []
        for k in range(big_k):
            polys.extend([[0] * (k * width) + enc2_msgs[3 * k : 3 * k + 2], [enc2_msgs[3 * k + 2]]])
        rgsw = self.ctx.enc2_poly(self._sk, polys, self._rng, pool=self.pool)
        a_ct = self.ctx.ciphertext(self.ctx.enc_poly(self._sk, [a_poly], self._rng).data[0])
        xis = self.ctx.enc_poly(self._sk, xi_polys, self._rng).data if xi_polys else None
        inputs: list[EdgeInput] = []
        j = 0
        for k, (label, _e_at, est_at, edge) in enumerate(pending):
            pe = private.edges[k]
            slot = y_slot[k]
            est_in: EstimatorInput | None = None
            if est_at is not None and slot is not None:
                if est_at[1] is None:
                    xi_ct = self._xi_ct[edge]
                else:
                    assert xis is not None
                    xi_ct = self.ctx.ciphertext(xis[j])
                    j += 1
                est_in = EstimatorInput(y=a_ct, mu=a_ct, xi=xi_ct)
            at = k * width + 4 * k
            pe.slots = ([at, at + 1], [at + 2, at + 3], [] if slot is None else [slot])
            inputs.append(
                EdgeInput(
                    edge=label,
                    z=rgsw[2 * k],
                    z_inv=rgsw[2 * k + 1],
                    e=a_ct,
                    estimator=est_in,
                )
            )
        return inputs

    def finish(
        self, outputs: Sequence[EdgeOutput], private: StepPrivate
    ) -> npt.NDArray[np.float64]:
        """Decrypt, rescale and sum: u_i = −Σ b_ik g_k + Σ_tail h_k; advance μ̂."""
        by_label: Mapping[str, EdgeOutput] = {o.edge: o for o in outputs}
        ints, noises = self.decrypt_step(outputs, private)
        failed = self._check(private, ints, noises)
        if failed:
            self.rejected_results += 1
            what = "; ".join(msg for _, msg in failed[:3])
            log.error("step result rejected, not applied: %s", what)
            raise ResultRejected(what, frozenset(kind for kind, _ in failed))
        u = np.zeros(2)
        at = 0
        for pe in private.edges:
            out = by_label[pe.label]
            g_int = ints[at : at + 2]
            at += 2
            u -= pe.sign * g_int.astype(float) / pe.scale_grad
            if pe.expect_comp is not None and pe.scale_comp is not None:
                assert out.xi_next is not None
                h_int = ints[at : at + 2]
                xi_val, xi_noise = int(ints[at + 2]), noises[at + 2 : at + 3]
                at += 3
                u += h_int.astype(float) / pe.scale_comp
                self._xi_int[pe.edge] = xi_val
                self._xi_ct[pe.edge] = out.xi_next
                self._mu_hat[pe.edge] = self.encoding.s1 * self.encoding.s2 * xi_val
                if self.mode == "evolve":
                    self._xi_noise_max[pe.edge] += self._state_step_noise_max
                    self.noise_watch.record(self.steps + 1, int(np.abs(xi_noise).max()))
        bits = math.log2(float(np.abs(noises).max()) + 1.0) if noises.size else 0.0
        self.noise_bits_used_max = max(self.noise_bits_used_max, bits)
        self.steps += 1
        return u

    def _check(
        self, private: StepPrivate, ints: npt.NDArray, noises: npt.NDArray
    ) -> list[tuple[str, str]]:
        """(check, message) of everything wrong with a step's decrypted results, in order.

        Range and noise bounds hold for any result the law computes on this step's
        ciphertexts, so they are checked always; the exact expected integers only with
        ``verify`` (the plaintext products: cheap here, but the edge's work done twice).
        """
        failed: list[tuple[str, str]] = []
        half_l = noise_scale(self.params) // 2
        enc = self.encoding
        at = 0
        for pe in private.edges:
            parts: list[tuple[str, int, Sequence[int | None], int, int]] = [
                ("gradient", 2, pe.expect_grad, self._grad_max, self._chain_noise_max)
            ]
            if pe.expect_comp is not None and pe.scale_comp is not None:
                parts.append(
                    ("compensation", 2, pe.expect_comp, self._comp_max, self._chain_noise_max)
                )
                xi_max = math.floor(enc.mu_max / (enc.s1 * enc.s2))
                sent = (
                    self._xi_noise_max[pe.edge] if self.mode == "evolve" else self.params.error_max
                )
                xi_noise_max = sent + self._state_step_noise_max
                parts.append(("xi_next", 1, [pe.expect_xi], xi_max, xi_noise_max))
            for name, width, expected, value_max, noise_max in parts:
                got = [int(v) for v in ints[at : at + width]]
                noise = int(np.abs(noises[at : at + width]).max())
                at += width
                where = f"edge {pe.label} {name}"
                if self.verify and got != list(expected):
                    self.decrypt_errors += 1
                    failed.append(("mismatch", f"{where}: got {got}, expected {list(expected)}"))
                if any(abs(v) > value_max for v in got):
                    failed.append(("range", f"{where}: {got} outside ±{value_max}"))
                if noise_max < half_l and noise > noise_max:
                    failed.append(("noise", f"{where}: noise {noise} beyond its bound {noise_max}"))
        return failed

    def decrypt_step(
        self, outputs: Sequence[EdgeOutput], private: StepPrivate
    ) -> tuple[npt.NDArray, npt.NDArray]:
        """Every result integer of the step and its noise, flattened in edge order.

        Per edge: the gradient (2), and on estimating edges the compensation (2) and ξ̄̄(t+1),
        all decrypted in one call; on a packed step each read from its slots.
        """
        by_label: Mapping[str, EdgeOutput] = {o.edge: o for o in outputs}
        parts: list[Ciphertext] = []
        slots: list[list[int]] = []
        for pe in private.edges:
            out = by_label.get(pe.label)
            if out is None:
                raise ValueError(f"edge result for {pe.label} missing")
            parts.append(out.gradient)
            if pe.slots is not None:
                slots.append(pe.slots[0])
            if pe.expect_comp is not None and pe.scale_comp is not None:
                if out.compensation is None or out.xi_next is None:
                    raise ValueError(f"estimator results for {pe.label} missing")
                parts.extend([out.compensation, out.xi_next])
                if pe.slots is not None:
                    slots.extend([pe.slots[1], pe.slots[2]])
        if not self.packed:
            return self._dec_all(parts)
        # the edge returns one gradient (and one compensation) ciphertext for all edges: each
        # distinct ciphertext is decrypted once, its slots read per edge
        index: dict[int, int] = {}
        unique: list[Ciphertext] = []
        reads: list[tuple[int, list[int]]] = []
        for c, where in zip(parts, slots, strict=True):
            if c.shape != ():
                raise CiphertextShapeError(f"a packed result must have shape (), got {c.shape}")
            if id(c) not in index:
                index[id(c)] = len(unique)
                unique.append(c)
            reads.append((index[id(c)], where))
        both = self.ctx.ciphertext(np.stack([c.data for c in unique]))
        m, e = self.ctx.dec_slots_with_noise(self._sk, both, reads)
        return m, e

    def _dec_all(self, parts: Sequence[Ciphertext]) -> tuple[npt.NDArray, npt.NDArray]:
        """(Dec, noise) of every ciphertext of ``parts``, flattened in order."""
        flat = []
        for c in parts:
            extra = c.data.ndim - len(c.shape)
            flat.append(c.data.reshape((-1, *c.data.shape[c.data.ndim - extra :])))
        both = self.ctx.ciphertext(flat[0] if len(flat) == 1 else np.concatenate(flat))
        m, e = self.ctx.dec_with_noise(self._sk, both)
        return m.reshape(-1), e.reshape(-1)

    def close(self) -> None:
        """Stop the zero pool, if any."""
        if self.pool is not None:
            self.pool.close()

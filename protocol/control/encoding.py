"""How the control law becomes integers: significant figures, scale factors, and their budget.

Both ends agree on *what* is encrypted (this module); only the agent knows the scale factors.

Per edge k of agent i the edge server evaluates, on ciphertexts,

* the gradient term   c̄1 · z̄_x,y · z̃̄ · ē      (c1 · z · ‖z‖⁻¹ · e),
* the compensation    c̄2 · z̄_x,y · z̃̄ · μ̄      (c2 · z · ‖z‖⁻¹ · μ̂, estimating edges),
* the estimator       ξ̄̄(t+1) = 1 ·ξ̄̄(t) + Ḡ · ȳ(t),  Ḡ = ⌈Ts·κ/s1⌋,  ȳ = ⌈(e^tail − μ̂)/s2⌋,

with z̄, z̃̄, ē, c̄1, c̄2 from the scaled logarithmic quantizer (sp significant figures each) and μ̄,
ȳ from uniform quantizers (fixed scales), as the paper's dataflow prescribes. The innermost
operand of each chain is an Enc ciphertext; every other factor is an Enc2 multiplier. Noise
grows with the multipliers' magnitudes only, so the chain is ordered (ē or μ̄) ×_C z̃̄ ×_C z̄ ×_C c̄.

>>> enc = Encoding()
>>> enc.gradient_product_bound, enc.multiplier_bounds
(100000000000, (1000, 10000, 10))
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

from protocol.control.law import ControlGains
from protocol.control.quantizers import PlaintextOverflowError, paper_plaintext_bound
from protocol.crypto import noise
from protocol.crypto.errors import NoiseBudgetError
from protocol.crypto.params import ParamSet
from protocol.crypto.rlwe import noise as ring_noise
from protocol.crypto.rlwe.params import RingParamSet

#: a parameter set of either family: the paper's LWE (ParamSet) or Ring-LWE/RGSW (RingParamSet)
AnyParams = ParamSet | RingParamSet


def plaintext_modulus(params: AnyParams) -> int:
    """p of the LWE scheme, t of the ring family: messages live in [−p/2, p/2)."""
    return params.t if isinstance(params, RingParamSet) else params.p


def noise_scale(params: AnyParams) -> int:
    """L of the LWE scheme, Δ = ⌊Q/t⌋ of the ring family: decryption is exact below half."""
    return params.delta if isinstance(params, RingParamSet) else params.L


#: significant figures of the log-quantized factors (defaults)
SP_GAIN: Final = 1
SP_Z: Final = 4
SP_ZINV: Final = 3
SP_E: Final = 3
#: plaintext bounds of the deepest chain's Enc2 multipliers, innermost first: z̃̄, z̄, c̄
DEFAULT_MULTIPLIERS: Final = (10**SP_ZINV, 10**SP_Z, 10**SP_GAIN)


@dataclass(frozen=True)
class Encoding:
    """Quantizer settings of the encrypted law (agent-private scales follow from them).

    ``s1``/``s2`` are the paper's estimator scales: μ̂ = s1·s2·ξ̄̄; ``s_mu`` quantizes μ̂ for the
    compensation term; ``mu_max`` and ``y_max`` bound |μ̂| and |e^tail − μ̂| so that every product
    provably stays inside Z_p.
    """

    sp_gain: int = SP_GAIN
    sp_z: int = SP_Z
    sp_zinv: int = SP_ZINV
    sp_e: int = SP_E
    s1: float = 1e-3
    s2: float = 1e-6
    s_mu: float = 1e-4
    mu_max: float = 1.0
    y_max: float = 1.0

    def __post_init__(self) -> None:
        for name in ("sp_gain", "sp_z", "sp_zinv", "sp_e"):
            v = getattr(self, name)
            if not isinstance(v, int) or not 1 <= v <= 9:
                raise ValueError(f"{name} must be an integer in [1, 9], got {v!r}")
        for name in ("s1", "s2", "s_mu", "mu_max", "y_max"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")

    # -- magnitudes ------------------------------------------------------------------------
    @property
    def multiplier_bounds(self) -> tuple[int, int, int]:
        """Plaintext bounds of the Enc2 multipliers of the deepest chain, innermost first."""
        return (10**self.sp_zinv, 10**self.sp_z, 10**self.sp_gain)

    @property
    def mu_bar_max(self) -> int:
        """|μ̄| bound: ⌈mu_max/s_mu⌋."""
        return math.floor(self.mu_max / self.s_mu + 0.5)

    @property
    def y_bar_max(self) -> int:
        """|ȳ| bound: ⌈y_max/s2⌋."""
        return math.floor(self.y_max / self.s2 + 0.5)

    def gain_bar(self, gains: ControlGains) -> int:
        """Ḡ = ⌈Ts·κ/s1⌋, the integer estimator gain."""
        return math.floor(gains.ts * gains.kappa / self.s1 + 0.5)

    def xi_bar_max(self) -> int:
        """|ξ̄̄| bound: mu_max/(s1·s2)."""
        return math.ceil(self.mu_max / (self.s1 * self.s2))

    @property
    def gradient_product_bound(self) -> int:
        """max |c̄1·z̄·z̃̄·ē|."""
        return 10 ** (self.sp_gain + self.sp_z + self.sp_zinv + self.sp_e)

    @property
    def compensation_product_bound(self) -> int:
        """max |c̄2·z̄·z̃̄·μ̄|."""
        return 10 ** (self.sp_gain + self.sp_z + self.sp_zinv) * self.mu_bar_max

    def estimator_bound(self, gains: ControlGains) -> int:
        """max |ξ̄̄ + Ḡ·ȳ|."""
        return self.xi_bar_max() + self.gain_bar(gains) * self.y_bar_max

    def paper_bound(self) -> int:
        """The paper's conservative p-bound Π 10^(2 sp_i) + 2 Σ 10^(sp_j) for the gradient chain."""
        return paper_plaintext_bound([self.sp_gain, self.sp_z, self.sp_zinv, self.sp_e], [])

    # -- checks ------------------------------------------------------------------------------
    def check(self, params: AnyParams, gains: ControlGains) -> None:
        """Refuse, before a run, an encoding whose products could leave Z_p or exceed L/2.

        On the ring family p is its t and L its Δ (:func:`plaintext_modulus`,
        :func:`noise_scale`).
        """
        p = plaintext_modulus(params)
        half_p = p // 2
        g = self.gain_bar(gains)
        if g < 1:
            raise PlaintextOverflowError(
                f"⌈Ts·κ/s1⌋ = ⌈{gains.ts * gains.kappa / self.s1:.3g}⌋ = 0: choose a smaller s1"
            )
        for what, bound in (
            ("gradient product c̄1·z̄·z̃̄·ē", self.gradient_product_bound),
            ("compensation product c̄2·z̄·z̃̄·μ̄", self.compensation_product_bound),
            ("estimator state ξ̄̄ + Ḡ·ȳ", self.estimator_bound(gains)),
        ):
            if bound >= half_p:
                raise PlaintextOverflowError(
                    f"{what} can reach {bound}, not below p/2 = {half_p} (p = {p}) for "
                    f"parameter set {params.name!r}: lower the significant figures or use a "
                    "larger p"
                )
        worst = self.chain_noise_worst(params)
        scale = noise_scale(params)
        if 2 * worst >= scale:
            raise NoiseBudgetError(
                f"worst-case noise of the control law's deepest chain is {worst}, not below "
                f"L/2 = {scale // 2} for parameter set {params.name!r} (N = {params.n})"
            )

    def chain_noise_worst(self, params: AnyParams, edges: int = 1) -> int:
        """Worst-case noise after Enc ×_C z̃̄ ×_C z̄ ×_C c̄ (the deepest chain).

        On the ring family the law runs packed and sums the products of an agent's ``edges``
        before the gain (docs/crypto.md §7.9); the LWE chain does not depend on them.
        """
        return chain_noise_worst(params, self.multiplier_bounds, edges)

    def per_step_state_noise_worst(self, params: AnyParams, gains: ControlGains) -> int:
        """Worst-case noise one evolve step adds to ξ: Enc2(1)×ξ and Enc2(Ḡ)×Enc(ȳ), summed."""
        if isinstance(params, RingParamSet):
            # RGSW(1) ⊠ ξ adds one product term; RGSW(Ḡ) ⊠ Enc(ȳ) is Ḡ·E plus another
            term = ring_noise.product_term(params).worst
            return term + self.gain_bar(gains) * params.error_max + term
        fresh_digit = params.rows * params.digit_max * params.error_max
        return fresh_digit + self.gain_bar(gains) * params.error_max + fresh_digit


def chain_noise_worst(params: AnyParams, multiplier_bounds: tuple[int, ...], edges: int = 1) -> int:
    """|e| bound of a fresh Enc multiplied by Enc2's with the given plaintext bounds in turn.

    One ×_C maps noise e to m·e + D(c)·e_O (see protocol.crypto.noise.mult); on the ring
    family m·e + Σ_i b_i·e_i + a_i·e'_i (protocol.crypto.rlwe.noise.external_product).
    """
    if isinstance(params, RingParamSet):
        # the ring family runs the law packed: z̄ multiplies as X^σ·(z̄_x + z̄_y·X) first, the
        # edges' products are summed before the gain (§7.9)
        return ring_noise.packed_law_chain(params, multiplier_bounds, edges).worst
    return noise.chain(params, multiplier_bounds).worst


def derive_paper_L(n: int, multiplier_bounds: tuple[int, ...] = DEFAULT_MULTIPLIERS) -> int:
    """Smallest power of ten L with the deepest chain's worst-case noise < L/2 (paper scheme).

    The gadget length l = ⌈log_10(L·p)⌉ grows with L, so the noise bound is recomputed per L.
    """
    lscale = 1000  # L must exceed twice the fresh noise bound 100 to be a valid set at all
    while True:
        ps = ParamSet(name="derive", n=n, p=10**13, L=lscale, base=10, error_bound=100)
        if 2 * chain_noise_worst(ps, multiplier_bounds) < lscale:
            return lscale
        lscale *= 10

"""Parameter sets of the Ring-LWE/RGSW family as immutable, validated values.

The ring is R_Q = Z_Q[X]/(X^n + 1) with Q = q_0·q_1·…·q_{k−1} a product of NTT-friendly primes
(q_j ≡ 1 mod 2n, each below 2^62 so that lazy butterflies in [0, 4q) fit a uint64 and a
128-bit sum of 2d products q² fits two). Plaintexts are integers in Z_t = [−t/2, t/2) carried at
scale Δ = ⌊Q/t⌋; the gadget is g = (1, B, …, B^(d−1)) with B = 2^base_bits and B^d >= Q; the
error is the discrete Gaussian σ = 3.2 cut at ⌈12σ⌉ = 39 and the secret is ternary.

>>> ps = get_ring_preset("rlwe-4096")
>>> ps.n, len(ps.primes), ps.log2_q <= 109, ps.within_he_standard
(4096, 2, True, True)
>>> ps.with_n(32).name
'rlwe-4096@N32'
"""

from __future__ import annotations

import math
from functools import cached_property
from typing import Final, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from protocol.crypto.errors import ParameterError
from protocol.crypto.params import validated
from protocol.crypto.rlwe.primes import is_prime
from protocol.crypto.security import SecurityEstimate, estimate_security

#: HomomorphicEncryption.org standard (2018), table 1, 128-bit classical security, ternary
#: secret, σ ≈ 3.2: the largest log2 Q for each n (every modulus counted, special ones too)
HE_STANDARD_128_TERNARY: Final[dict[int, int]] = {
    1024: 27,
    2048: 54,
    4096: 109,
    8192: 218,
    16384: 438,
    32768: 881,
}
#: each prime below 2^62: Harvey's lazy butterflies keep values in [0, 4q) ⊂ uint64
PRIME_BITS_MAX: Final = 62
#: the presets' primes are ≡ 1 mod 2^17, so one prime list serves every n <= 2^16 (the @N<n>
#: variants the tests use at n = 16…64 keep the primes of their preset)
PRESET_NTT_ORDER: Final = 1 << 17
#: the discrete Gaussian sampler cuts at ±⌈12σ⌉ (CryptoRng.discrete_gaussian's default)
ERROR_TAIL: Final = 12.0
#: a set below this many core-SVP bits is flagged as a demonstration set everywhere
SECURE_BITS_MIN: Final = 64


class RingParamSet(BaseModel):
    """One RLWE/RGSW parameter set: ring degree n, RNS primes, plaintext modulus, gadget."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.:@-]+$")
    n: int = Field(ge=2, le=1 << 15, description="ring degree n (a power of two)")
    primes: tuple[int, ...] = Field(min_length=1, max_length=4, description="RNS primes q_j")
    t: int = Field(ge=2, description="plaintext modulus; Z_t = [-t/2, t/2)")
    base_bits: int = Field(ge=1, le=61, description="gadget base B = 2^base_bits")
    digits: int = Field(ge=1, le=64, description="gadget length d (B^d >= Q)")
    sigma: float = Field(default=3.2, gt=0, description="discrete Gaussian error width σ")
    secret: Literal["ternary"] = "ternary"
    description: str = ""

    @model_validator(mode="after")
    def _check(self) -> RingParamSet:
        n = self.n
        if n & (n - 1):
            raise ParameterError(f"n = {n} must be a power of two")
        if len(set(self.primes)) != len(self.primes):
            raise ParameterError(f"RNS primes must be distinct: {self.primes}")
        for q in self.primes:
            if not 2 * n < q < 1 << PRIME_BITS_MAX:
                raise ParameterError(f"prime {q} must lie in (2n, 2^{PRIME_BITS_MAX})")
            if (q - 1) % (2 * n):
                raise ParameterError(f"q = {q} is not NTT-friendly for n = {n}: q ≢ 1 mod 2n")
            if not is_prime(q):
                raise ParameterError(f"q = {q} is not prime")
        big_q = math.prod(self.primes)
        if not 2 <= self.t < big_q:
            raise ParameterError(f"t = {self.t} must lie in [2, Q)")
        base = 1 << self.base_bits
        if base**self.digits < big_q:
            raise ParameterError(
                f"gadget B^d = 2^{self.base_bits * self.digits} does not cover Q ≈ "
                f"2^{math.log2(big_q):.1f}"
            )
        if base ** (self.digits - 1) >= big_q:
            raise ParameterError(f"d = {self.digits} digits: the top digit would always be 0")
        if self.digit_max >= min(self.primes):
            raise ParameterError("digits must be smaller than every prime (digit residues)")
        if 2 * self.digits * max(self.primes) ** 2 >= 1 << 128:
            raise ParameterError("2d products q² must sum below 2^128 (lazy accumulation)")
        if 2 * self.error_max >= self.delta:
            raise ParameterError(f"fresh noise {self.error_max} is not below Δ/2")
        return self

    # -- derived values ------------------------------------------------------------------
    @cached_property
    def Q(self) -> int:
        """Ciphertext modulus Q = Π q_j."""
        return math.prod(self.primes)

    @property
    def k(self) -> int:
        """Number of RNS primes."""
        return len(self.primes)

    @property
    def log2_q(self) -> float:
        """log2 Q (every modulus: this family has no special modulus)."""
        return math.log2(self.Q)

    @cached_property
    def delta(self) -> int:
        """Scale Δ = ⌊Q/t⌋: Enc carries Δ·m + e, Dec rounds the phase over Δ."""
        return self.Q // self.t

    @property
    def base(self) -> int:
        """Gadget base B = 2^base_bits."""
        return 1 << self.base_bits

    @property
    def rows(self) -> int:
        """Rows of an RGSW ciphertext: 2d (d for the b part, d for the a part)."""
        return 2 * self.digits

    @property
    def top_digit_max(self) -> int:
        """Largest top digit: ⌊(Q − 1)/B^(d−1)⌋ + 1 (it keeps the carry of the one below)."""
        return (self.Q - 1) // self.base ** (self.digits - 1) + 1

    @property
    def digit_max(self) -> int:
        """Largest |digit|: B/2 for the balanced lower digits, the top digit's own bound."""
        low = self.base // 2 if self.digits > 1 else 0
        return max(low, self.top_digit_max)

    def digit_bounds(self) -> tuple[int, ...]:
        """max |digit i| for i = 0 … d−1."""
        return (*([self.base // 2] * (self.digits - 1)), self.top_digit_max)

    def digit_mean_squares(self) -> tuple[float, ...]:
        """E[digit_i²] of a uniform coefficient mod Q, i = 0 … d−1.

        Balanced lower digits are uniform on [−B/2, B/2): (B² + 2)/12. The top digit is
        ⌊x/B^(d−1)⌋ plus a carry, about uniform on [0, T] with T = top_digit_max:
        T(2T + 1)/6, slightly more than the exact value.
        """
        b = self.base
        top = self.top_digit_max
        return (*([(b * b + 2) / 12] * (self.digits - 1)), top * (2 * top + 1) / 6)

    @property
    def error_max(self) -> int:
        """Largest |e| of one fresh error coefficient: ⌈12σ⌉."""
        return math.ceil(ERROR_TAIL * self.sigma)

    @property
    def secret_width(self) -> float:
        """Standard deviation of a ternary secret coefficient: √(2/3)."""
        return math.sqrt(2 / 3)

    @cached_property
    def security(self) -> SecurityEstimate:
        """Primal-uSVP estimate by :mod:`protocol.crypto.security` (both cost models)."""
        return estimate_security(self.n, self.Q, self.sigma, self.secret_width)

    @property
    def he_standard_max_log_q(self) -> int | None:
        """The HE standard's largest log2 Q for this n at 128 bits (None off the table)."""
        return HE_STANDARD_128_TERNARY.get(self.n)

    @property
    def within_he_standard(self) -> bool:
        """n and log2 Q lie inside the HE standard's 128-bit classical row (ternary)."""
        cap = self.he_standard_max_log_q
        return cap is not None and 1 << cap >= self.Q

    @property
    def demonstration(self) -> bool:
        """Flagged as a toy: below 64 core-SVP bits."""
        return self.security.bits < SECURE_BITS_MIN

    @property
    def security_note(self) -> str:
        """The one-line security statement shown with every use of this set."""
        sec = self.security
        cap = self.he_standard_max_log_q
        table = (
            f"inside the HE-standard 128-bit row (n = {self.n}: log2 Q <= {cap})"
            if self.within_he_standard
            else "outside the HE-standard 128-bit table"
        )
        text = (
            f"estimated {sec.bits:.1f} bits core-SVP (β = {sec.beta}), "
            f"{sec.bits_he_standard:.1f} bits in the HE-standard cost model; {table}"
        )
        if self.demonstration:
            return f"DEMONSTRATION PARAMETERS: {text}"
        return text

    # -- copies ----------------------------------------------------------------------------
    def replace(self, **changes: object) -> RingParamSet:
        """A validated copy with some fields changed (invalid values raise ParameterError)."""
        return validated(RingParamSet, {**self.model_dump(), **changes}, "ring parameter set")

    def with_n(self, n: int) -> RingParamSet:
        """The same primes and gadget at ring degree n (name suffixed); for tests at small n."""
        base = self.name.split("@")[0]
        return self.replace(n=n, name=f"{base}@N{n}") if n != self.n else self

    def summary(self) -> dict[str, object]:
        """JSON-ready description: big integers as decimal strings."""
        sec = self.security
        return {
            "name": self.name,
            "family": "rlwe",
            "n": self.n,
            "primes": [str(q) for q in self.primes],
            "prime_bits": [round(math.log2(q), 2) for q in self.primes],
            "Q": str(self.Q),
            "log2_Q": round(self.log2_q, 2),
            "t": str(self.t),
            "delta": str(self.delta),
            "base_bits": self.base_bits,
            "digits": self.digits,
            "digit_max": str(self.digit_max),
            "sigma": self.sigma,
            "error_max": self.error_max,
            "secret": self.secret,
            "security_bits": round(sec.bits, 1),
            "security_bits_he_standard_model": round(sec.bits_he_standard, 1),
            "bkz_beta": sec.beta,
            "he_standard_max_log2_Q": self.he_standard_max_log_q,
            "within_he_standard": self.within_he_standard,
            "demonstration": self.demonstration,
            "security_note": self.security_note,
            "description": self.description,
        }


#: plaintext modulus of the family: the law's largest product (c̄2·z̄·z̃̄·μ̄ <= 10^12) < t/2
T_DEFAULT: Final = 1 << 42

# The literals below are what protocol.crypto.rlwe.noise.plan returns for each preset's
# constraints; tests/test_rlwe_noise.py keeps them in agreement.
RING_PRESETS: Final[dict[str, RingParamSet]] = {
    ps.name: ps
    for ps in (
        RingParamSet(
            name="rlwe-4096",
            n=4096,
            primes=(25476206681915393, 25476206681260033),
            t=T_DEFAULT,
            base_bits=28,
            digits=4,
            description=(
                "The HomomorphicEncryption.org 128-bit classical row for a ternary secret: "
                "n = 4096, log2 Q = 109 (two 54.5-bit NTT primes, no special modulus: no key "
                "switching), σ = 3.2; t = 2^42, gadget 2^28 × 4 digits, the fewest digits for "
                "which the worst-case noise of the law's deepest chain stays below Δ/2."
            ),
        ),
        RingParamSet(
            name="rlwe-8192",
            n=8192,
            primes=(4611686018425815041, 4611686018423062529),
            t=T_DEFAULT,
            base_bits=42,
            digits=3,
            description=(
                "Conservative: >= 128 bits core-SVP by this project's estimator (the model "
                "Kyber quotes). n = 8192, log2 Q = 124 (two 62-bit NTT primes; core-SVP >= 128 "
                "allows log2 Q <= 177, and two primes with 3 digits need the fewest NTTs), "
                "σ = 3.2, t = 2^42, gadget 2^42 × 3 digits."
            ),
        ),
    )
}


def get_ring_preset(name: str) -> RingParamSet:
    """A named preset of the family, or ``NAME@N<n>`` for its primes and gadget at degree n."""
    base, _, n_part = name.partition("@N")
    try:
        ps = RING_PRESETS[base]
    except KeyError:
        known = ", ".join(RING_PRESETS)
        raise ParameterError(f"unknown ring parameter set {name!r}; known: {known}") from None
    if n_part:
        if not n_part.isdigit():
            raise ParameterError(f"bad ring degree in {name!r}")
        return ps.with_n(int(n_part))
    return ps


def is_ring_preset(name: str) -> bool:
    """True when ``name`` names this family (``rlwe-…``), whether or not it is valid."""
    return name.split("@")[0] in RING_PRESETS or name.startswith("rlwe")

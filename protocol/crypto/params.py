"""Parameter sets of the paper's LWE scheme as immutable, validated values.

>>> ps = get_preset("paper")
>>> ps.q == ps.L * ps.p, ps.n_digits
(True, 24)
>>> ps.with_n(30).n
30
"""

from __future__ import annotations

import math
from functools import cached_property
from typing import Final, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from protocol.crypto.errors import ParameterError
from protocol.crypto.security import SecurityEstimate, estimate_security

DigitStyle = Literal["unsigned", "balanced"]
ErrorKind = Literal["uniform", "gaussian"]
SecretKind = Literal["uniform", "ternary", "gaussian"]

#: messages and Dec results travel as int64, so p and L must stay well inside it
P_MAX: Final = 1 << 62
L_MAX: Final = 1 << 60


M = TypeVar("M", bound=BaseModel)


def validated(model: type[M], data: dict[str, object], what: str) -> M:
    """``model`` validated from ``data``; the first complaint as a ParameterError."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        cause = exc.errors()[0]
        where = ".".join(str(x) for x in cause.get("loc", ())) or "parameters"
        raise ParameterError(f"invalid {what}: {where}: {cause['msg']}") from None


class ParamSet(BaseModel):
    """One LWE parameter set: key length N, plaintext modulus p, scale L (q = L·p), gadget."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.:@-]+$")
    n: int = Field(ge=1, le=8192, description="secret key length N")
    p: int = Field(ge=2, description="plaintext modulus; Z_p = [-p/2, p/2)")
    L: int = Field(ge=2, description="scale between plaintext and ciphertext: q = L·p")
    base: int = Field(ge=2, le=1 << 16, description="gadget base B of g = [1, B, B², …]")
    digits: DigitStyle = "unsigned"
    error: ErrorKind = "uniform"
    error_bound: int | None = Field(default=None, ge=0, description="uniform error in [-b, b]")
    sigma: float | None = Field(default=None, gt=0, description="discrete Gaussian width σ")
    secret: SecretKind = "uniform"
    secret_sigma: float | None = Field(default=None, gt=0)
    demonstration: bool = Field(
        default=False, description="toy key length: shown as 'demonstration only' everywhere"
    )
    description: str = ""

    @model_validator(mode="after")
    def _check(self) -> ParamSet:
        if self.p >= P_MAX:
            raise ParameterError(f"p = {self.p} must be < 2^62 (messages travel as int64)")
        if self.L >= L_MAX:
            raise ParameterError(f"L = {self.L} must be < 2^60 (exact noise needs int64)")
        if self.error == "uniform" and self.error_bound is None:
            raise ParameterError("uniform error needs error_bound")
        if self.error == "gaussian" and self.sigma is None:
            raise ParameterError("gaussian error needs sigma")
        if self.secret == "gaussian" and self.secret_sigma is None:
            raise ParameterError("gaussian secret needs secret_sigma")
        if self.q > 1 << 512:
            raise ParameterError(f"q = {self.q} exceeds 2^512")
        if self.p > 1 << 52 and self.q >= 1 << 112:
            raise ParameterError("p > 2^52 needs q < 2^112 for exact decryption")
        if 2 * self.error_max >= self.L:
            raise ParameterError(
                f"fresh noise bound {self.error_max} is not below L/2 = {self.L / 2}"
            )
        return self

    @cached_property
    def q(self) -> int:
        """Ciphertext modulus q = L·p."""
        return self.L * self.p

    @cached_property
    def n_digits(self) -> int:
        """Gadget length l: the smallest l with B^l >= q (⌈log_B q⌉)."""
        length, power = 1, self.base
        while power < self.q:
            power *= self.base
            length += 1
        return length

    @cached_property
    def rows(self) -> int:
        """Rows of an Enc2 ciphertext and of R = g ⊗ I_{N+1}: l·(N+1)."""
        return self.n_digits * (self.n + 1)

    @property
    def error_max(self) -> int:
        """Largest |e| a fresh encryption can carry (Gaussian: the sampler's 12σ cut)."""
        if self.error == "uniform":
            return int(self.error_bound or 0)
        return math.ceil(12 * float(self.sigma or 0))

    @property
    def error_sigma(self) -> float:
        """Standard deviation of the fresh error."""
        if self.error == "uniform":
            b = int(self.error_bound or 0)
            return math.sqrt(b * (b + 1) / 3)
        return float(self.sigma or 0)

    @property
    def secret_width(self) -> float:
        """Standard deviation of the secret (uniform-in-Z_q counts as the error's width)."""
        if self.secret == "ternary":
            return math.sqrt(2 / 3)
        if self.secret == "gaussian":
            return float(self.secret_sigma or 0)
        return self.error_sigma

    @property
    def digit_max(self) -> int:
        """Largest |digit| D can produce (the top digit of a balanced D when q ≠ B^l included)."""
        if self.digits == "unsigned":
            return self.base - 1
        # Balanced digits lie in [⌈B/2⌉ − B, ⌈B/2⌉ − 1], so |d| <= ⌊B/2⌋. When q = B^l the top
        # digit is balanced too (its carry is a multiple of q); otherwise it keeps the carry and
        # can reach ⌊(q − 1)/B^(l−1)⌋ + 1.
        low = self.base // 2
        if self.base**self.n_digits == self.q:
            return low
        return max(low, (self.q - 1) // self.base ** (self.n_digits - 1) + 1)

    @property
    def digit_mean_square(self) -> float:
        """E[d²] of one digit of a uniform ciphertext entry."""
        b = self.base
        if self.digits == "unsigned":
            return (b - 1) * (2 * b - 1) / 6
        return (b * b + 2) / 12 if b % 2 == 0 else (b * b - 1) / 12

    @cached_property
    def security(self) -> SecurityEstimate:
        """Primal-uSVP core-SVP estimate (see :mod:`protocol.crypto.security`)."""
        return estimate_security(self.n, self.q, self.error_sigma, self.secret_width)

    def replace(self, **changes: object) -> ParamSet:
        """A validated copy with some fields changed (invalid values raise ParameterError)."""
        # model_copy(update=...) would skip validation and copy the cached security estimate
        # of the old set, so rebuild from the fields instead.
        return validated(ParamSet, {**self.model_dump(), **changes}, "parameter set")

    def with_n(self, n: int) -> ParamSet:
        """The same set with key length N replaced (name suffixed)."""
        base = self.name.split("@")[0]
        return self.replace(n=n, name=f"{base}@N{n}") if n != self.n else self

    def summary(self) -> dict[str, object]:
        """JSON-ready description: big integers as decimal strings."""
        sec = self.security
        return {
            "name": self.name,
            "N": str(self.n),
            "p": str(self.p),
            "L": str(self.L),
            "q": str(self.q),
            "log2_q": round(math.log2(self.q), 2),
            "base": self.base,
            "digits": self.digits,
            "n_digits": self.n_digits,
            "error": self.error,
            "sigma": self.sigma,
            "bound": self.error_bound,
            "secret": self.secret,
            "security_bits": round(sec.bits, 1),
            "security_bits_he_standard_model": round(sec.bits_he_standard, 1),
            "bkz_beta": sec.beta,
            "demonstration": self.demonstration,
            "security_note": self.security_note,
            "description": self.description,
        }

    @property
    def security_note(self) -> str:
        """The honest one-line security statement shown with every use of this set."""
        sec = self.security
        if self.demonstration or sec.bits < 64:
            return (
                f"DEMONSTRATION PARAMETERS: estimated security {sec.label} — "
                "this key length gives essentially no protection"
            )
        return f"estimated security {sec.label} (core-SVP, primal uSVP)"


def _paper(n: int, lscale: int) -> ParamSet:
    return ParamSet(
        name="paper" if n == 10 else f"paper-N{n}",
        n=n,
        p=10**13,
        L=lscale,
        base=10,
        digits="unsigned",
        error="uniform",
        error_bound=100,
        secret="uniform",
        demonstration=True,
        description=(
            f"The paper's scheme: N = {n}, p = 10^13, base-10 unsigned digits, injected error "
            "uniform in [-100, 100], secret uniform in Z_q; L the smallest power of ten for which "
            "the worst-case noise of the control law's deepest chain stays below L/2."
        ),
    )


# L of each paper preset is what protocol.control.encoding.derive_paper_L returns; a test keeps
# these literals and the derivation in agreement.
PRESETS: Final[dict[str, ParamSet]] = {
    ps.name: ps
    for ps in (
        _paper(10, 10**11),
        _paper(30, 10**12),
        _paper(60, 10**12),
        _paper(90, 10**12),
        _paper(120, 10**12),
        ParamSet(
            name="fast",
            n=1024,
            p=1 << 42,
            L=1 << 54,
            base=1 << 16,
            digits="balanced",
            error="gaussian",
            sigma=3.2,
            secret="ternary",
            description=(
                "Power-of-two modulus q = 2^96 on the limb path, base 2^16 balanced digits, "
                "σ = 3.2, ternary secret; sized for the same control law (worst-case noise of "
                "the deepest chain below L/2 up to N = 1024)."
            ),
        ),
        ParamSet(
            name="u64",
            n=120,
            p=1 << 24,
            L=1 << 40,
            base=1 << 16,
            digits="balanced",
            error="gaussian",
            sigma=3.2,
            secret="ternary",
            demonstration=True,
            description=(
                "q = 2^64 on native uint64 wraparound: fast, but too small for the full control "
                "law (configurations are refused); for the estimator loop and benchmarks."
            ),
        ),
    )
}


def get_preset(name: str) -> ParamSet:
    """A named preset, or ``NAME@N<n>`` for a preset with another key length."""
    base, _, n_part = name.partition("@N")
    try:
        ps = PRESETS[base]
    except KeyError:
        known = ", ".join(PRESETS)
        raise ParameterError(f"unknown parameter set {name!r}; known: {known}") from None
    if n_part:
        if not n_part.isdigit():
            raise ParameterError(f"bad key length in {name!r}")
        return ps.with_n(int(n_part))
    return ps

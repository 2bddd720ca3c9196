"""An independent oracle for the RLWE/RGSW family, on Python ints only.

Written apart from the fast path on purpose: no NTT, no RNS, no numpy, nothing imported from
the other modules of this package. Polynomials are lists of n Python ints (coefficient
domain); products in R_Q = Z_Q[X]/(X^n + 1) are the schoolbook negacyclic convolution
c_k = Σ_{i+j=k} a_i·b_j − Σ_{i+j=k+n} a_i·b_j. :func:`negacyclic_mul_kronecker` computes the
same product through one big-integer multiplication (Kronecker substitution); it is checked
against the schoolbook form and serves full-size cases, where n² Python products would take
minutes.

Equations (the same as docs/crypto.md, "Ring-LWE/RGSW"):

* Enc: b = −a·s + Δ·x + e (mod Q), Δ = ⌊Q/t⌋; phase(c) = b + a·s (mod Q), centred.
* Dec: x_i = ⌈phase_i/Δ⌋ centred in Z_t; noise_i = phase_i − Δ·⌈phase_i/Δ⌋.
* Decomposition of y ∈ [0, Q): d digits base B = 2^b, lower digits balanced in [−B/2, B/2),
  carries upward, the top digit keeps the carry; Σ_i digit_i·B^i = y exactly.
* RGSW(m) from rows Z_r = (b_r, a_r) of zero: row i < d is (b_i + m·B^i, a_i), row d + i is
  (b_(d+i), a_(d+i) + m·B^i) — the constant polynomial m·B^i, i.e. coefficient 0 only.
* External product: Σ_i dig_i(b)·row_i + Σ_i dig_i(a)·row_(d+i).

>>> ref = RingReference(n=4, Q=97 * 113, t=8, base_bits=4, digits=4)
>>> s, a, e = [1, 0, -1, 1], [5, 600, 7, 8000], [1, -1, 0, 2]
>>> c = ref.enc(s, [3], a, e)
>>> ref.dec(s, c), ref.noise(s, c)
([3, 0, 0, 0], [1, -1, 0, 2])
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

Poly = list[int]
Ct = tuple[Poly, Poly]


def cmod(x: int, q: int) -> int:
    """Centred x mod q in [−q/2, q/2): x − ⌊(x + q/2)/q⌋·q (q/2 rounded down)."""
    return x - (x + q // 2) // q * q


def round_div(a: int, b: int) -> int:
    """⌈a/b⌋ with halves rounded up (b > 0): ⌊(2a + b)/(2b)⌋."""
    return (2 * a + b) // (2 * b)


def negacyclic_mul(a: Sequence[int], b: Sequence[int], q: int) -> Poly:
    """a·b mod (X^n + 1, q) by schoolbook convolution, O(n²)."""
    n = len(a)
    out = [0] * n
    for i in range(n):
        ai = a[i]
        if ai == 0:
            continue
        for j in range(n):
            k = i + j
            if k < n:
                out[k] += ai * b[j]
            else:
                out[k - n] -= ai * b[j]
    return [v % q for v in out]


def negacyclic_mul_kronecker(a: Sequence[int], b: Sequence[int], q: int) -> Poly:
    """The same product through one big-integer multiplication (Kronecker substitution).

    With coefficients centred in [−q/2, q/2), each of the 2n − 1 coefficients of the plain
    product has |c| < n·q²/4; packing at 2^w with 2^(w−1) > n·q²/4 and borrowing from the signed
    digits recovers them exactly; then c_k − c_(k+n) folds X^n = −1.
    """
    n = len(a)
    ac = [cmod(v, q) for v in a]
    bc = [cmod(v, q) for v in b]
    w = -(-((n * q * q).bit_length() + 2) // 8) * 8  # whole bytes per slot
    wb = w // 8
    big_a = sum(v << (w * i) for i, v in enumerate(ac))
    big_b = sum(v << (w * i) for i, v in enumerate(bc))
    total = 2 * n * wb
    raw = ((big_a * big_b) % (1 << (8 * total))).to_bytes(total, "little")
    half, full = 1 << (w - 1), 1 << w
    coeffs, carry = [], 0
    for i in range(2 * n):
        # two's-complement slots: a slot at or above 2^(w−1) is negative and borrows from the next
        v = int.from_bytes(raw[i * wb : (i + 1) * wb], "little") + carry
        carry = 1 if v >= half else 0
        coeffs.append(v - carry * full)
    return [(coeffs[k] - coeffs[k + n]) % q for k in range(n)]


def poly_eval(a: Sequence[int], x: int, q: int) -> int:
    """a(x) mod q by Horner."""
    acc = 0
    for coeff in reversed(a):
        acc = (acc * x + coeff) % q
    return acc


class RingShape(Protocol):
    """What :meth:`RingReference.of` reads (a RingParamSet has it)."""

    @property
    def n(self) -> int: ...
    @property
    def Q(self) -> int: ...
    @property
    def t(self) -> int: ...
    @property
    def base_bits(self) -> int: ...
    @property
    def digits(self) -> int: ...


@dataclass(frozen=True)
class RingReference:
    """The family's equations at one (n, Q, t, B = 2^base_bits, d), on Python ints."""

    n: int
    Q: int
    t: int
    base_bits: int
    digits: int
    #: use the Kronecker product (exact, fast at full size) instead of the schoolbook one
    fast_mul: bool = False

    @classmethod
    def of(cls, params: RingShape, fast_mul: bool = False) -> RingReference:
        """From any object with n, Q, t, base_bits and digits attributes."""
        return cls(
            int(params.n),
            int(params.Q),
            int(params.t),
            int(params.base_bits),
            int(params.digits),
            fast_mul,
        )

    @property
    def delta(self) -> int:
        """Δ = ⌊Q/t⌋."""
        return self.Q // self.t

    def mul(self, a: Sequence[int], b: Sequence[int]) -> Poly:
        """a·b in R_Q."""
        f = negacyclic_mul_kronecker if self.fast_mul else negacyclic_mul
        return f(a, b, self.Q)

    def add(self, x: Ct, y: Ct) -> Ct:
        """Component-wise sum mod Q."""
        q = self.Q
        return ([(u + v) % q for u, v in zip(x[0], y[0], strict=True)],
                [(u + v) % q for u, v in zip(x[1], y[1], strict=True)])  # fmt: skip

    def enc(self, s: Sequence[int], m: Sequence[int], a: Sequence[int], e: Sequence[int]) -> Ct:
        """(b, a) with b = −a·s + Δ·x + e mod Q; x has m in its first coefficients."""
        q, n = self.Q, self.n
        x = [*m, *([0] * (n - len(m)))]
        a_s = self.mul(a, s)
        b = [(-a_s[i] + self.delta * x[i] + e[i]) % q for i in range(n)]
        return b, [v % q for v in a]

    def phase(self, s: Sequence[int], c: Ct) -> Poly:
        """b + a·s, centred mod Q."""
        a_s = self.mul(c[1], s)
        return [cmod(c[0][i] + a_s[i], self.Q) for i in range(self.n)]

    def dec(self, s: Sequence[int], c: Ct) -> Poly:
        """Every message coefficient, centred in Z_t."""
        return [cmod(round_div(v, self.delta), self.t) for v in self.phase(s, c)]

    def noise(self, s: Sequence[int], c: Ct) -> Poly:
        """phase − Δ·⌈phase/Δ⌋ per coefficient."""
        return [v - self.delta * round_div(v, self.delta) for v in self.phase(s, c)]

    def decompose_int(self, y: int) -> list[int]:
        """Digits of one y ∈ [0, Q): balanced below the top, the top keeps the carry."""
        base = 1 << self.base_bits
        out, carry = [], 0
        for i in range(self.digits):
            v = ((y >> (self.base_bits * i)) & (base - 1)) + carry
            if i == self.digits - 1:
                v = (y >> (self.base_bits * i)) + carry
                out.append(v)
                break
            carry = 1 if v >= base // 2 else 0
            out.append(v - carry * base)
        return out

    def decompose(self, poly: Sequence[int]) -> list[Poly]:
        """d digit polynomials of a polynomial with coefficients in [0, Q)."""
        per = [self.decompose_int(v % self.Q) for v in poly]
        return [[per[j][i] for j in range(self.n)] for i in range(self.digits)]

    def gadget(self, zero_rows: Sequence[Ct], m: int) -> list[Ct]:
        """RGSW(m) = Z + m·G from the 2d rows of Z (coefficient domain)."""
        d, q = self.digits, self.Q
        rows = []
        for r, (b, a) in enumerate(zero_rows):
            b, a = list(b), list(a)
            g = m * (1 << (self.base_bits * (r % d))) % q
            if r < d:
                b[0] = (b[0] + g) % q
            else:
                a[0] = (a[0] + g) % q
            rows.append((b, a))
        return rows

    def external_product(self, rows: Sequence[Ct], c: Ct) -> Ct:
        """Σ_i dig_i(b)·row_i + Σ_i dig_i(a)·row_(d+i) mod Q."""
        digs = [*self.decompose(c[0]), *self.decompose(c[1])]
        out_b, out_a = [0] * self.n, [0] * self.n
        for dig, (rb, ra) in zip(digs, rows, strict=True):
            pb, pa = self.mul(dig, rb), self.mul(dig, ra)
            out_b = [u + v for u, v in zip(out_b, pb, strict=True)]
            out_a = [u + v for u, v in zip(out_a, pa, strict=True)]
        return [v % self.Q for v in out_b], [v % self.Q for v in out_a]

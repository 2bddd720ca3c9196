"""The paper's equations on Python's built-in integers, written for clarity, not speed.

This is the implementation style of the paper (arbitrary-precision Python ints). It is the
oracle that cross-checks the vectorised paths in the tests and the baseline the benchmarks
compare against. Randomness comes from :mod:`secrets` unless a ``random.Random`` is passed.
"""

from __future__ import annotations

import random
import secrets
from collections.abc import Sequence

from protocol.crypto.params import ParamSet

Vec = list[int]
Mat = list[list[int]]


def cmod(a: int, q: int) -> int:
    """The paper's centred modulo: a − ⌊(a + q/2)/q⌋·q, in [−q/2, q/2)."""
    return a - ((2 * a + q) // (2 * q)) * q


def round_div(a: int, b: int) -> int:
    """⌈a/b⌋ with halves rounded up."""
    return (2 * a + b) // (2 * b)


class Reference:
    """Enc, Dec, Enc2, D and ×_C exactly as section II.A writes them."""

    def __init__(self, params: ParamSet, rnd: random.Random | None = None) -> None:
        self.params = params
        self.q = params.q
        self.rnd = rnd

    def _below(self, n: int) -> int:
        return self.rnd.randrange(n) if self.rnd else secrets.randbelow(n)

    def _error(self) -> int:
        ps = self.params
        if ps.error == "uniform":
            b = int(ps.error_bound or 0)
            return self._below(2 * b + 1) - b
        sigma = float(ps.sigma or 1)
        # Rounded continuous Gaussian: good enough for a timing and correctness reference.
        g = self.rnd.gauss(0, sigma) if self.rnd else random.SystemRandom().gauss(0, sigma)
        return round(g)

    def keygen(self) -> Vec:
        """sk ∈ Z_q^N (ternary when the parameter set says so)."""
        if self.params.secret == "uniform":
            return [cmod(self._below(self.q), self.q) for _ in range(self.params.n)]
        return [self._below(3) - 1 for _ in range(self.params.n)]

    def enc(self, sk: Vec, m: int) -> Vec:
        """Enc(m) = [(−A·sk + L·m + e) mod q, A] for one integer m."""
        q = self.q
        a = [cmod(self._below(q), q) for _ in range(self.params.n)]
        a_sk = sum(x * s for x, s in zip(a, sk, strict=True))
        b = cmod(-a_sk + self.params.L * m + self._error(), q)
        return [b, *a]

    def dec(self, sk: Vec, c: Sequence[int]) -> int:
        """Dec(c) = ⌈((c·s) mod q)/L⌋ with s = [1, skᵀ]ᵀ."""
        s = [1, *sk]
        phase = cmod(sum(x * y for x, y in zip(c, s, strict=True)), self.q)
        return cmod(round_div(phase, self.params.L), self.params.p)

    def noise(self, sk: Vec, c: Sequence[int]) -> int:
        """(c·s mod q) − L·Dec(c)."""
        s = [1, *sk]
        phase = cmod(sum(x * y for x, y in zip(c, s, strict=True)), self.q)
        return phase - self.params.L * round_div(phase, self.params.L)

    def add(self, c1: Sequence[int], c2: Sequence[int]) -> Vec:
        """Enc(m1) + Enc(m2) mod q."""
        return [cmod(x + y, self.q) for x, y in zip(c1, c2, strict=True)]

    def enc2(self, sk: Vec, m: int) -> Mat:
        """Enc2(m) = m·R + O, R = g ⊗ I_{N+1}."""
        ps = self.params
        n1 = ps.n + 1
        rows = []
        for r in range(ps.rows):
            row = self.enc(sk, 0)
            i, j = divmod(r, n1)
            row[j] = cmod(row[j] + m * ps.base**i, self.q)
            rows.append(row)
        return rows

    def decompose(self, c: Sequence[int]) -> Vec:
        """D(c): base-B digits of each entry (as an element of [0, q)), digit-major."""
        ps = self.params
        b, length = ps.base, ps.n_digits
        per_entry = []
        for x in c:
            v = x % self.q
            ds = []
            for _ in range(length):
                v, d = divmod(v, b)
                ds.append(d)
            if ps.digits == "balanced":
                ds = _balanced(ds, b, exact_wrap=b**length == self.q)
            per_entry.append(ds)
        return [per_entry[j][i] for i in range(length) for j in range(len(c))]

    def mult(self, m1: Mat, c2: Sequence[int]) -> Vec:
        """M1 ×_C Enc(m2) = D(c2)·M1 mod q."""
        d = self.decompose(c2)
        n1 = len(c2)
        return [cmod(sum(d[r] * m1[r][j] for r in range(len(d))), self.q) for j in range(n1)]


def _balanced(ds: list[int], b: int, exact_wrap: bool) -> list[int]:
    """Unsigned digits to balanced ones with carries (the top carry wraps when q = B^l)."""
    half = (b + 1) // 2
    out, carry = [], 0
    for i, d in enumerate(ds):
        v = d + carry
        carry = 0
        if (i < len(ds) - 1 or exact_wrap) and v >= half:
            v -= b
            carry = 1
        out.append(v)
    return out

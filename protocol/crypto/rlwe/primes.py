"""NTT-friendly primes: deterministic Miller–Rabin, prime search and 2n-th roots of unity.

A prime q admits the negacyclic NTT of length n when 2n divides q − 1 (then Z_q holds a
primitive 2n-th root of unity ψ, ψ^n ≡ −1). Everything here is exact Python-int arithmetic.

>>> is_prime(2**61 - 1), is_prime(2**61 + 1)
(True, False)
>>> q = ntt_primes_below(1 << 40, 1 << 17, 1)[0]
>>> (q - 1) % (1 << 17), is_prime(q), q < 1 << 40
(0, True, True)
>>> psi = primitive_root_2n(q, 1024)
>>> pow(psi, 1024, q) == q - 1
True
"""

from __future__ import annotations

from typing import Final

#: the first 13 primes: as Miller–Rabin bases they decide primality for every n < 3.3·10^24
_MR_BASES: Final = (2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37, 41)


def is_prime(n: int) -> bool:
    """Deterministic primality for n < 3.3·10^24 (every 64-bit integer and far beyond)."""
    if n < 2:
        return False
    for p in _MR_BASES:
        if n % p == 0:
            return n == p
    if n >= 3_317_044_064_679_887_385_961_981:
        raise ValueError(f"{n} is beyond the deterministic Miller–Rabin range")
    d, s = n - 1, 0
    while d % 2 == 0:
        d //= 2
        s += 1
    for a in _MR_BASES:
        x = pow(a, d, n)
        if x in (1, n - 1):
            continue
        for _ in range(s - 1):
            x = x * x % n
            if x == n - 1:
                break
        else:
            return False
    return True


def ntt_primes_below(bound: int, order: int, count: int) -> tuple[int, ...]:
    """The ``count`` largest primes q < bound with q ≡ 1 (mod order), largest first."""
    if order < 2 or order & (order - 1):
        raise ValueError(f"order must be a power of two >= 2, got {order}")
    found: list[int] = []
    q = (bound - 2) // order * order + 1  # the largest q ≡ 1 (mod order) below bound
    while len(found) < count:
        if q <= order:
            raise ValueError(f"fewer than {count} primes ≡ 1 mod {order} below {bound}")
        if is_prime(q):
            found.append(q)
        q -= order
    return tuple(found)


def primitive_root_2n(q: int, n: int) -> int:
    """A primitive 2n-th root of unity ψ mod the prime q: x^((q−1)/2n) for the first x >= 2
    with ψ^n ≡ −1 (deterministic)."""
    if (q - 1) % (2 * n):
        raise ValueError(f"2n = {2 * n} does not divide q − 1 for q = {q}")
    exp = (q - 1) // (2 * n)
    for x in range(2, q):
        g = pow(x, exp, q)
        # g^(2n) = 1 always; g is primitive exactly when g^n = −1 (then its order is 2n).
        if pow(g, n, q) == q - 1:
            return g
    raise ValueError(f"no primitive 2n-th root mod {q}")  # pragma: no cover - q is prime

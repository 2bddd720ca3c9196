"""Known-answer test vectors of the RLWE/RGSW family, verified with Python ints only.

``vectors.json`` (format ``heform-rlwe-test-vectors/1``) holds one parameter set, one ternary
secret key and cases ``enc``, ``rgsw``, ``add`` and ``extprod``. Every integer is a decimal
string; polynomials are lists of n coefficients (coefficient domain, canonical in [0, Q),
coefficient i of X^i); ciphertexts are {"b": poly, "a": poly} with b + a·s ≡ Δ·x + e (mod Q).
Verification recomputes every equation with :mod:`protocol.crypto.rlwe.reference`
(schoolbook product up to n = 64, Kronecker substitution above) — no NTT, no RNS — except the
optional seed checks, which expand the seed with AES-256-CTR (:class:`CryptoRng`) and compare in
the NTT domain with the pure-Python loop :func:`protocol.crypto.rlwe.ntt.ntt_py`.

>>> from protocol.crypto.rlwe.params import get_ring_preset
>>> doc = export_vectors(get_ring_preset("rlwe-4096@N16"), seed=1)
>>> verify_vectors(doc).ok
True
"""

from __future__ import annotations

import math
from typing import Any, Final

import numpy as np

from protocol.crypto.errors import CiphertextShapeError
from protocol.crypto.rlwe.params import RingParamSet
from protocol.crypto.rlwe.reference import RingReference
from protocol.crypto.rng import CryptoRng
from protocol.crypto.vectors import VectorFormatError, VerifyReport

FORMAT: Final = "heform-rlwe-test-vectors/1"
#: RGSW coefficients (2d·2·n each) a file may hold; above it rgsw/extprod cases are left out
DEFAULT_MAX_ENTRIES: Final = 400_000
#: up to this n the verifier uses the schoolbook product, above it the Kronecker one
SCHOOLBOOK_MAX_N: Final = 64

CONVENTIONS: Final[dict[str, str]] = {
    "integers": "every integer is a decimal string",
    "ring": "R_Q = Z_Q[X]/(X^n + 1), Q = product of primes; poly[i] is the coefficient of X^i",
    "coefficients": "canonical representatives in [0, Q); secret key and errors signed",
    "enc": "b = (-a·s + Δ·x + e) mod Q, Δ = floor(Q/t); x has m in coefficients 0, 1, …",
    "dec": "x_i = round_half_up(cmod(b + a·s, Q)_i / Δ), centred in Z_t = [-t/2, t/2)",
    "digits": "each coefficient y in [0, Q) as d digits base B = 2^base_bits: lower digits "
    "balanced in [-B/2, B/2) carrying upwards, the top digit keeps the carry; digits of b "
    "first (d polynomials), then of a",
    "rgsw": "2d rows (b, a) of RLWE encryptions of 0 plus m·B^i: row i < d adds it to "
    "coefficient 0 of b, row d + i to coefficient 0 of a",
    "extprod": "ciphertext = Σ_r digits[r]·rows[r] (negacyclic products mod Q), decrypting to m·x",
    "add": "ciphertext = (c_a + c_b) mod Q",
    "seed": "hex; a = INTT(expand_a(seed, row)): AES-256-CTR keyed by SHAKE-256('heform/rlwe/"
    "a/v1' ‖ seed ‖ row as 4 bytes LE), uniform_below(q_j, n) per prime, NTT-domain slots "
    "in the bit-reversed order of protocol.crypto.rlwe.ntt; RLWE row 0; RGSW rows 0 … d-1",
}


def _s(values: Any) -> Any:
    if isinstance(values, np.ndarray):
        values = values.tolist()
    if isinstance(values, list | tuple):
        return [_s(v) for v in values]
    return str(int(values))


def _params_fields(ps: RingParamSet) -> dict[str, Any]:
    return {
        "name": ps.name,
        "n": str(ps.n),
        "primes": [str(q) for q in ps.primes],
        "Q": str(ps.Q),
        "t": str(ps.t),
        "delta": str(ps.delta),
        "base_bits": str(ps.base_bits),
        "digits": str(ps.digits),
        "sigma": ps.sigma,
        "error_max": str(ps.error_max),
        "secret": ps.secret,
    }


def export_vectors(
    params: RingParamSet,
    seed: int | str | bytes,
    enc: int = 3,
    rgsw: int = 2,
    add: int = 1,
    extprod: int = 2,
    max_entries: int = DEFAULT_MAX_ENTRIES,
) -> dict[str, Any]:
    """A test-vector document from the fast path (reproducible from ``seed``)."""
    from protocol.crypto.rlwe import evaluator as ev
    from protocol.crypto.rlwe import keys
    from protocol.crypto.rlwe.rns import RnsContext

    if enc < 2:
        raise ValueError(f"need at least 2 enc cases, got {enc}")
    ps = params
    ctx = RnsContext.of(ps)
    rng = CryptoRng.from_seed(seed)
    sk = keys.keygen(ps, rng)
    half = ps.t // 2
    small = min(10**5, max(1, math.isqrt(half) - 1))

    def ct(c: Any) -> dict[str, Any]:
        return {"b": _s(ctx.to_ints(c.data[0])), "a": _s(ctx.to_ints(c.data[1]))}

    msgs: list[list[int]] = []
    enc_cases, cts = [], []
    for k in range(enc):
        width = 1 + k % 3
        m = [int(v) for v in rng.uniform_symmetric(small, width)]
        if k == enc - 1:
            m = [-half, ps.t - half - 1]  # the two ends of Z_t
        e = rng.discrete_gaussian(ps.sigma, ps.n)
        c = keys.enc(sk, m, rng, seeded=k % 2 == 0, error=e)
        msgs.append(m)
        cts.append(c)
        enc_cases.append(
            {
                "id": f"enc-{k}",
                "m": _s(m),
                "e": _s(e),
                "seed": c.seed.hex() if c.seed else None,
                "ciphertext": ct(c),
            }
        )
    n_small = max(1, enc - 1)  # the end-of-range case is left out of sums and products

    def padded(m: list[int]) -> list[int]:
        return [*m, *([0] * (3 - len(m)))]

    add_cases = []
    for k in range(add):
        i, j = k % n_small, (k + 1) % n_small
        s = ev.add(cts[i], cts[j])
        exp = [u + v for u, v in zip(padded(msgs[i]), padded(msgs[j]), strict=True)]
        add_cases.append(
            {
                "id": f"add-{k}",
                "a": f"enc-{i}",
                "b": f"enc-{j}",
                "expected": _s(exp),
                "ciphertext": ct(s),
            }
        )

    per = ps.rows * 2 * ps.n
    n_rgsw = min(rgsw, max_entries // per)
    omitted = None
    if rgsw and n_rgsw == 0:
        omitted = (
            f"rgsw and extprod cases omitted: one RGSW has {ps.rows}·2·{ps.n} = {per} "
            f"coefficients, above the budget of {max_entries} (use a smaller n: NAME@N16)"
        )
    rgsw_cases, gs, ms = [], [], []
    for k in range(n_rgsw):
        mg = int(rng.uniform_symmetric(small, 1)[0])
        g = keys.enc2(sk, mg, rng)
        if g.seed is None:  # enc2 always seeds rows 0 … d−1 (rgsw_zero)
            raise CiphertextShapeError(f"rgsw-{k}: enc2 returned an RGSW without a seed")
        coeff = ctx.intt(g.data)
        rows = [{"b": _s(ctx.to_ints(coeff[r, 0])), "a": _s(ctx.to_ints(coeff[r, 1]))}
                for r in range(ps.rows)]  # fmt: skip
        gs.append(g)
        ms.append(mg)
        rgsw_cases.append({"id": f"rgsw-{k}", "m": str(mg), "seed": g.seed.hex(), "rows": rows})
    ext_cases = []
    for k in range(extprod if n_rgsw else 0):
        i, j = k % n_rgsw, k % n_small
        prod = ev.external_product(gs[i], cts[j])
        dig = ctx.decompose(cts[j].data)
        q0 = ps.primes[0]
        digits = [[int(v) - q0 if int(v) > q0 // 2 else int(v) for v in dig[r, 0]]
                  for r in range(ps.rows)]  # fmt: skip
        ext_cases.append(
            {
                "id": f"extprod-{k}",
                "rgsw": f"rgsw-{i}",
                "enc": f"enc-{j}",
                "expected": _s([ms[i] * v for v in padded(msgs[j])]),
                "digits": _s(digits),
                "noise": _s(keys.noise(sk, prod)),
                "ciphertext": ct(prod),
            }
        )
    doc: dict[str, Any] = {
        "format": FORMAT,
        "conventions": dict(CONVENTIONS),
        "seed": str(seed),
        "params": _params_fields(ps),
        "summary": ps.summary(),
        "secret_key": _s(sk.s),
        "cases": {"enc": enc_cases, "rgsw": rgsw_cases, "add": add_cases, "extprod": ext_cases},
    }
    if omitted:
        doc["omitted"] = omitted
    return doc


# -- verification ---------------------------------------------------------------------------
def _int(v: Any, where: str) -> int:
    if not isinstance(v, str) or not v.lstrip("-").isdigit():
        raise VectorFormatError(f"{where}: expected a decimal string, got {v!r}")
    return int(v)


def _lookup(table: dict[str, Any], key: Any, where: str) -> Any:
    if str(key) not in table:
        raise VectorFormatError(f"{where}: refers to unknown case {key!r}")
    return table[str(key)]


def _get(obj: Any, key: str, where: str) -> Any:
    if not isinstance(obj, dict) or key not in obj:
        raise VectorFormatError(f"{where}: missing field {key!r}")
    return obj[key]


def _poly(v: Any, n: int, where: str, q: int | None = None) -> list[int]:
    if not isinstance(v, list) or len(v) != n:
        raise VectorFormatError(f"{where}: expected {n} coefficients")
    out = [_int(x, f"{where}[{i}]") for i, x in enumerate(v)]
    if q is not None and any(not 0 <= x < q for x in out):
        raise VectorFormatError(f"{where}: a coefficient is outside [0, Q)")
    return out


def _ct(v: Any, n: int, q: int, where: str) -> tuple[list[int], list[int]]:
    return (_poly(_get(v, "b", where), n, f"{where}.b", q),
            _poly(_get(v, "a", where), n, f"{where}.a", q))  # fmt: skip


def _seed_matches(p: dict[str, Any], seed_hex: str, row: int, a: list[int]) -> bool:
    """a's NTT slots (pure-Python loop, per prime) equal the seed's expansion."""
    import hashlib

    from protocol.crypto.rlwe.ntt import ntt_py

    seed = bytes.fromhex(seed_hex)
    key = hashlib.shake_256(b"heform/rlwe/a/v1" + seed + row.to_bytes(4, "little")).digest(32)
    stream = CryptoRng(key)
    for q in p["primes"]:
        want = [int(v) for v in stream.uniform_below(q, p["n"])]
        if ntt_py([x % q for x in a], q) != want:
            return False
    return True


def verify_vectors(doc: dict[str, Any]) -> VerifyReport:
    """Check every equation of a document with Python ints (see the module docstring)."""
    from protocol.crypto.rlwe.primes import is_prime

    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise VectorFormatError(f"not a {FORMAT} document")
    rep = VerifyReport()
    raw = _get(doc, "params", "params")
    n = _int(_get(raw, "n", "params"), "params.n")
    primes = [_int(v, "params.primes") for v in _get(raw, "primes", "params")]
    big_q = _int(_get(raw, "Q", "params"), "params.Q")
    t = _int(_get(raw, "t", "params"), "params.t")
    delta = _int(_get(raw, "delta", "params"), "params.delta")
    bb = _int(_get(raw, "base_bits", "params"), "params.base_bits")
    d = _int(_get(raw, "digits", "params"), "params.digits")
    err_max = _int(_get(raw, "error_max", "params"), "params.error_max")
    rep.add("params: Q = Π primes", math.prod(primes) == big_q)
    rep.add(
        "params: primes are NTT-friendly primes",
        all(is_prime(q) and q % (2 * n) == 1 for q in primes),
    )
    rep.add("params: Δ = ⌊Q/t⌋", delta == big_q // t)
    rep.add("params: B^d >= Q", (1 << (bb * d)) >= big_q)
    p = {"n": n, "primes": primes}

    ref = RingReference(n, big_q, t, bb, d, fast_mul=n > SCHOOLBOOK_MAX_N)
    s = _poly(_get(doc, "secret_key", "secret_key"), n, "secret_key")
    rep.add("secret key is ternary", all(v in (-1, 0, 1) for v in s))
    cases = _get(doc, "cases", "cases")

    def padded(m: list[int], width: int) -> list[int]:
        return [*m, *([0] * (width - len(m)))]

    encs: dict[str, tuple[list[int], tuple[list[int], list[int]]]] = {}
    for k, case in enumerate(_get(cases, "enc", "cases")):
        where = f"cases.enc[{k}]"
        cid = str(_get(case, "id", where))
        m = [_int(v, f"{where}.m") for v in _get(case, "m", where)]
        e = _poly(_get(case, "e", where), n, f"{where}.e")
        c = _ct(_get(case, "ciphertext", where), n, big_q, f"{where}.ciphertext")
        encs[cid] = (m, c)
        rep.add(f"{cid}: b = -a·s + Δ·x + e mod Q", ref.enc(s, m, c[1], e) == c)
        rep.add(f"{cid}: |e| <= error_max", max(abs(v) for v in e) <= err_max)
        rep.add(
            f"{cid}: Dec = m", ref.dec(s, c)[: len(m)] == m and not any(ref.dec(s, c)[len(m) :])
        )
        if case.get("seed"):
            rep.add(f"{cid}: a = INTT(expand_a(seed, 0))", _seed_matches(p, case["seed"], 0, c[1]))

    for k, case in enumerate(_get(cases, "add", "cases")):
        where = f"cases.add[{k}]"
        cid = str(_get(case, "id", where))
        ma, ca = _lookup(encs, _get(case, "a", where), where)
        mb, cb = _lookup(encs, _get(case, "b", where), where)
        exp = [_int(v, f"{where}.expected") for v in _get(case, "expected", where)]
        c = _ct(_get(case, "ciphertext", where), n, big_q, f"{where}.ciphertext")
        w = len(exp)
        rep.add(f"{cid}: c = c_a + c_b mod Q", ref.add(ca, cb) == c)
        sums = [u + v for u, v in zip(padded(ma, w), padded(mb, w), strict=True)]
        rep.add(f"{cid}: expected = m_a + m_b", exp == sums)
        rep.add(f"{cid}: Dec = expected", ref.dec(s, c)[:w] == exp)

    rgsws: dict[str, tuple[int, list[tuple[list[int], list[int]]]]] = {}
    for k, case in enumerate(_get(cases, "rgsw", "cases")):
        where = f"cases.rgsw[{k}]"
        cid = str(_get(case, "id", where))
        mg = _int(_get(case, "m", where), f"{where}.m")
        raw_rows = _get(case, "rows", where)
        if not isinstance(raw_rows, list) or len(raw_rows) != 2 * d:
            raise VectorFormatError(f"{where}.rows: expected {2 * d} rows")
        rows = [_ct(r, n, big_q, f"{where}.rows[{i}]") for i, r in enumerate(raw_rows)]
        rgsws[cid] = (mg, rows)
        zero, worst = True, 0
        for r, (b, a) in enumerate(rows):
            g = mg * (1 << (bb * (r % d))) % big_q
            b, a = list(b), list(a)
            if r < d:
                b[0] = (b[0] - g) % big_q
            else:
                a[0] = (a[0] - g) % big_q
            zero = zero and not any(ref.dec(s, (b, a)))
            worst = max(worst, *(abs(v) for v in ref.noise(s, (b, a))))
        rep.add(f"{cid}: rows − m·G decrypt to 0", zero)
        rep.add(f"{cid}: row noise <= error_max", worst <= err_max, f"{worst}")
        if case.get("seed"):
            ok = all(_seed_matches(p, case["seed"], r, rows[r][1]) for r in range(d))
            rep.add(f"{cid}: rows 0…d−1: a = INTT(expand_a(seed, r))", ok)

    for k, case in enumerate(_get(cases, "extprod", "cases")):
        where = f"cases.extprod[{k}]"
        cid = str(_get(case, "id", where))
        m1, rows = _lookup(rgsws, _get(case, "rgsw", where), where)
        m2, c2 = _lookup(encs, _get(case, "enc", where), where)
        raw_d = _get(case, "digits", where)
        if not isinstance(raw_d, list) or len(raw_d) != 2 * d:
            raise VectorFormatError(f"{where}.digits: expected {2 * d} polynomials")
        digs = [_poly(v, n, f"{where}.digits[{i}]") for i, v in enumerate(raw_d)]
        exp = [_int(v, f"{where}.expected") for v in _get(case, "expected", where)]
        c = _ct(_get(case, "ciphertext", where), n, big_q, f"{where}.ciphertext")
        rep.add(f"{cid}: digits = D(c)", digs == [*ref.decompose(c2[0]), *ref.decompose(c2[1])])
        for part in (0, 1):
            recomposed = [
                sum(digs[part * d + i][j] << (bb * i) for i in range(d)) for j in range(n)
            ]
            rep.add(f"{cid}: Σ digits·B^i = c part {part}", recomposed == c2[part])
        rep.add(f"{cid}: c = Σ digits·rows mod Q", ref.external_product(rows, c2) == c)
        w = len(exp)
        rep.add(f"{cid}: expected = m·x", exp == [m1 * v for v in padded(m2, w)])
        rep.add(f"{cid}: Dec = expected", ref.dec(s, c)[:w] == exp and not any(ref.dec(s, c)[w:]))
        if "noise" in case:
            rep.add(f"{cid}: noise", ref.noise(s, c) == _poly(case["noise"], n, f"{where}.noise"))
    return rep


def is_ring_document(doc: Any) -> bool:
    """True for a document of this family."""
    return isinstance(doc, dict) and doc.get("format") == FORMAT

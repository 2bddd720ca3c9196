"""Known-answer test vectors: export from the fast path, verify with Python-int equations only.

A file ``vectors.json`` holds one parameter set, one secret key and cases ``enc``, ``enc2``,
``add`` and ``mult``. Every integer is a decimal string; ciphertext entries are the canonical
representatives in [0, q); Enc rows are [b, A], Enc2 rows follow R = g ⊗ I_{N+1} (row
r = i·(N+1) + j carries m·B^i in column j) and digit vectors D(c) use the same order.
Verification never touches the vectorised rings: it recomputes every equation with
:mod:`protocol.crypto.reference` on Python ints.

>>> from protocol.crypto.params import get_preset
>>> doc = export_vectors(get_preset("fast@N4"), seed=1)
>>> verify_vectors(doc).ok
True
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np

from protocol.crypto.errors import CryptoError
from protocol.crypto.params import ParamSet
from protocol.crypto.reference import Reference, cmod, round_div
from protocol.crypto.rng import CryptoRng

FORMAT: Final = "heform-lwe-test-vectors/1"
FILE_NAME: Final = "vectors.json"
#: Enc2 entries (l·(N+1)·(N+1) each) a file may hold; above it enc2/mult cases are left out
DEFAULT_MAX_ENTRIES: Final = 400_000
#: messages of the enc2/mult/add cases stay this small so that sums and products fit Z_p
_SMALL: Final = 1000
_INT_RE: Final = re.compile(r"-?[0-9]+")

CONVENTIONS: Final[dict[str, str]] = {
    "integers": "every integer is a decimal string",
    "ciphertext_entries": "canonical representatives in [0, q)",
    "secret_key": "sk as canonical representatives in [0, q); s = [1, sk]",
    "enc": "ciphertext = [b, A] with b = (-A·sk + L·m + e) mod q; e is the exact noise",
    "dec": "Dec(c) = round_half_up(cmod(c·s, q) / L), centred in Z_p = [-p/2, p/2)",
    "enc2": "rows of m·R + O, R = g ⊗ I_(N+1), g = [1, B, …, B^(l-1)]; "
    "row r = i·(N+1) + j carries m·B^i in column j",
    "digits": "D(c) of length l·(N+1) in the row order of R: entry r = i·(N+1) + j is digit i "
    "of c_j; unsigned digits in [0, B); balanced digits in [⌈B/2⌉-B, ⌈B/2⌉) with the carry "
    "of the top digit dropped when q = B^l and kept in the top digit otherwise",
    "mult": "ciphertext = D(c)·M mod q, decrypting to m1·m2",
    "add": "ciphertext = (c_a + c_b) mod q, decrypting to m_a + m_b",
}


class VectorFormatError(CryptoError):
    """A test-vector file is malformed (missing fields, bad integers, wrong shapes)."""


@dataclass(frozen=True)
class CaseCounts:
    """How many cases of each kind to export (before the size budget applies)."""

    enc: int = 4
    enc2: int = 2
    add: int = 2
    mult: int = 2


@dataclass(frozen=True)
class Check:
    """One verified equation."""

    name: str
    ok: bool
    detail: str = ""


@dataclass
class VerifyReport:
    """All checks of one file."""

    checks: list[Check] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """True when every check passed."""
        return all(c.ok for c in self.checks)

    @property
    def failures(self) -> list[Check]:
        """The checks that failed."""
        return [c for c in self.checks if not c.ok]

    def add(self, name: str, ok: bool, detail: str = "") -> None:
        """Record one check."""
        self.checks.append(Check(name, bool(ok), detail))

    def summary(self) -> str:
        """One line: PASS/FAIL and counts."""
        n, bad = len(self.checks), len(self.failures)
        if bad == 0:
            return f"PASS: {n} checks"
        return f"FAIL: {bad} of {n} checks failed"


# -- export ---------------------------------------------------------------------------------
def _params_fields(ps: ParamSet) -> dict[str, Any]:
    """Every field needed to rebuild and recompute the parameter set."""
    return {
        "name": ps.name,
        "N": str(ps.n),
        "p": str(ps.p),
        "L": str(ps.L),
        "q": str(ps.q),
        "base": str(ps.base),
        "digits": ps.digits,
        "n_digits": str(ps.n_digits),
        "rows": str(ps.rows),
        "error": ps.error,
        "error_bound": None if ps.error_bound is None else str(ps.error_bound),
        "sigma": ps.sigma,
        "error_max": str(ps.error_max),
        "secret": ps.secret,
        "secret_sigma": ps.secret_sigma,
        "demonstration": ps.demonstration,
    }


def _strs(values: Any) -> Any:
    """Nested object arrays / lists of ints as nested lists of decimal strings."""
    if isinstance(values, np.ndarray):
        values = values.tolist()
    if isinstance(values, list | tuple):
        return [_strs(v) for v in values]
    return str(int(values))


def export_vectors(
    params: ParamSet,
    seed: int | str | bytes,
    counts: CaseCounts | None = None,
    max_entries: int = DEFAULT_MAX_ENTRIES,
) -> dict[str, Any]:
    """Generate a test-vector document with the vectorised Context (reproducible from seed)."""
    from protocol.crypto.secret import SecretContext  # lwe imports params; keep this light

    counts = counts or CaseCounts()
    if counts.enc < 2:
        raise ValueError(f"need at least 2 enc cases, got {counts.enc}")
    ctx = SecretContext(params)
    rng = CryptoRng.from_seed(seed)
    sk = ctx.keygen(rng)
    p = params.p
    small = min(_SMALL, max(1, int((p // 2 - 1) ** 0.5) - 1))

    msgs = [int(v) for v in rng.uniform_symmetric(small, counts.enc)]
    n_small = counts.enc
    if counts.enc >= 4:
        # The two ends of Z_p = [-⌊p/2⌋, p - ⌊p/2⌋) decrypt like any other message.
        msgs[-2], msgs[-1] = -(p // 2), p - p // 2 - 1
        n_small = counts.enc - 2
    c = ctx.enc(sk, np.array(msgs, dtype=np.int64), rng)
    e = ctx.noise(sk, c)
    c_ints = ctx.to_ints(c)
    enc_cases = [
        {
            "id": f"enc-{k}",
            "m": str(msgs[k]),
            "e": str(int(e[k])),
            "ciphertext": _strs(c_ints[k]),
        }
        for k in range(counts.enc)
    ]

    add_cases = []
    for k in range(counts.add):
        a, b = k % n_small, (k + 1) % n_small
        # Shape-(1,) batches: the rings are written for arrays, not 0-d scalars.
        s = ctx.add(ctx.ciphertext_from_ints([c_ints[a]]), ctx.ciphertext_from_ints([c_ints[b]]))
        add_cases.append(
            {
                "id": f"add-{k}",
                "a": f"enc-{a}",
                "b": f"enc-{b}",
                "expected": str(msgs[a] + msgs[b]),
                "noise": str(int(ctx.noise(sk, s)[0])),
                "ciphertext": _strs(ctx.to_ints(s)[0]),
            }
        )

    entries = params.rows * (params.n + 1)
    # The budget counts Enc2 entries over all enc2 cases: they dominate the file's size.
    n_enc2 = min(counts.enc2, max_entries // entries) if counts.enc2 else 0
    omitted = None
    if counts.enc2 and n_enc2 == 0:
        omitted = (
            f"enc2 and mult cases omitted: one Enc2 has {params.rows} × {params.n + 1} = "
            f"{entries} entries, above the budget of {max_entries} (use a smaller N)"
        )
    m2 = [int(v) for v in rng.uniform_symmetric(small, n_enc2)]
    enc2_cases, mult_cases = [], []
    enc2_data = []
    for k in range(n_enc2):
        M = ctx.enc2(sk, [m2[k]], rng)
        enc2_data.append(M)
        enc2_cases.append(
            {"id": f"enc2-{k}", "m": str(m2[k]), "ciphertext": _strs(ctx.to_ints(M)[0])}
        )
    for k in range(counts.mult if n_enc2 else 0):
        i, j = k % n_enc2, k % n_small
        cj = ctx.ciphertext_from_ints([c_ints[j]])
        prod = ctx.mult(enc2_data[i], cj)
        mult_cases.append(
            {
                "id": f"mult-{k}",
                "enc2": f"enc2-{i}",
                "enc": f"enc-{j}",
                "expected": str(m2[i] * msgs[j]),
                "noise": str(int(ctx.noise(sk, prod)[0])),
                "digits": _strs(ctx.digits(cj)[0]),
                "ciphertext": _strs(ctx.to_ints(prod)[0]),
            }
        )

    doc: dict[str, Any] = {
        "format": FORMAT,
        "conventions": dict(CONVENTIONS),
        "seed": str(seed),
        "params": _params_fields(params),
        "summary": params.summary(),
        "secret_key": _strs(np.array(sk.ints(ctx.ring), dtype=object)),
        "cases": {"enc": enc_cases, "enc2": enc2_cases, "add": add_cases, "mult": mult_cases},
    }
    if omitted:
        doc["omitted"] = omitted
    return doc


def write_vectors(directory: str | Path, doc: dict[str, Any]) -> Path:
    """Write ``doc`` to DIRECTORY/vectors.json (creating the directory)."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    path = out / FILE_NAME
    with path.open("w", encoding="utf-8") as fh:
        json.dump(doc, fh, indent=1)
        fh.write("\n")
    return path


def load_vectors(path: str | Path) -> dict[str, Any]:
    """Read a vectors file (a directory means DIRECTORY/vectors.json)."""
    p = Path(path)
    if p.is_dir():
        p = p / FILE_NAME
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise VectorFormatError(f"cannot read {p}: {exc.strerror or exc}") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise VectorFormatError(f"{p} is not JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise VectorFormatError(f"{p}: top level must be an object, got {type(doc).__name__}")
    return doc


# -- verification (Python ints only) ---------------------------------------------------------
def _int(value: object, where: str) -> int:
    if not isinstance(value, str) or not _INT_RE.fullmatch(value):
        raise VectorFormatError(f"{where}: expected a decimal string, got {value!r}")
    return int(value)


def _opt_int(value: object, where: str) -> int | None:
    return None if value is None else _int(value, where)


def _get(obj: object, key: str, where: str) -> Any:
    if not isinstance(obj, dict) or key not in obj:
        raise VectorFormatError(f"{where}: missing field {key!r}")
    return obj[key]


def _vec(value: object, length: int, q: int, where: str) -> list[int]:
    """A list of ``length`` canonical entries in [0, q)."""
    if not isinstance(value, list) or len(value) != length:
        got = len(value) if isinstance(value, list) else type(value).__name__
        raise VectorFormatError(f"{where}: expected a list of {length} entries, got {got}")
    out = [_int(v, f"{where}[{k}]") for k, v in enumerate(value)]
    for k, v in enumerate(out):
        if not 0 <= v < q:
            raise VectorFormatError(f"{where}[{k}] = {v} is not a representative in [0, q = {q})")
    return out


def _params_from(doc: dict[str, Any]) -> ParamSet:
    raw = _get(doc, "params", "file")
    where = "params"
    try:
        ps = ParamSet(
            name=str(_get(raw, "name", where)),
            n=_int(_get(raw, "N", where), f"{where}.N"),
            p=_int(_get(raw, "p", where), f"{where}.p"),
            L=_int(_get(raw, "L", where), f"{where}.L"),
            base=_int(_get(raw, "base", where), f"{where}.base"),
            digits=_get(raw, "digits", where),
            error=_get(raw, "error", where),
            error_bound=_opt_int(raw.get("error_bound"), f"{where}.error_bound"),
            sigma=raw.get("sigma"),
            secret=_get(raw, "secret", where),
            secret_sigma=raw.get("secret_sigma"),
            demonstration=bool(raw.get("demonstration", False)),
        )
    except (ValueError, TypeError) as exc:
        if isinstance(exc, VectorFormatError):
            raise
        raise VectorFormatError(f"params: not a valid parameter set: {exc}") from None
    return ps


def _cases(doc: dict[str, Any], kind: str) -> list[dict[str, Any]]:
    cases = _get(doc, "cases", "file")
    items = _get(cases, kind, "cases")
    if not isinstance(items, list) or not all(isinstance(c, dict) for c in items):
        raise VectorFormatError(f"cases.{kind}: expected a list of objects")
    return items


def _lookup(table: dict[str, Any], ref: object, where: str) -> Any:
    if not isinstance(ref, str) or ref not in table:
        raise VectorFormatError(f"{where}: unknown case reference {ref!r}")
    return table[ref]


def _dot(a: Sequence[int], b: Sequence[int]) -> int:
    return sum(x * y for x, y in zip(a, b, strict=True))


def verify_vectors(doc: dict[str, Any]) -> VerifyReport:
    """Check every equation of a vectors document with Python ints (no vectorised code).

    Raises VectorFormatError when the file cannot be interpreted; otherwise returns the report
    (equations that do not hold are failed checks, not exceptions).
    """
    if _get(doc, "format", "file") != FORMAT:
        raise VectorFormatError(f"format must be {FORMAT!r}, got {doc.get('format')!r}")
    ps = _params_from(doc)
    raw = doc["params"]
    rep = VerifyReport()
    q, L, p, n1 = ps.q, ps.L, ps.p, ps.n + 1
    rep.add("params: q = L·p", _int(raw.get("q"), "params.q") == q, f"q = {q}")
    rep.add(
        "params: n_digits = ⌈log_B q⌉",
        _int(raw.get("n_digits"), "params.n_digits") == ps.n_digits,
        f"l = {ps.n_digits}",
    )
    rep.add("params: rows = l·(N+1)", _int(raw.get("rows"), "params.rows") == ps.rows)
    ref = Reference(ps)
    sk = _vec(_get(doc, "secret_key", "file"), ps.n, q, "secret_key")
    s = [1, *sk]
    base, l = ps.base, ps.n_digits

    def centred_phase(c: Sequence[int]) -> int:
        return cmod(_dot(c, s), q)

    def dec_noise(c: Sequence[int]) -> tuple[int, int]:
        ph = centred_phase(c)
        m = round_div(ph, L)
        return cmod(m, p), ph - L * m

    # enc: b recomputes from A, sk, m, e; Dec gives m; e is the exact noise
    encs: dict[str, tuple[int, list[int]]] = {}
    for k, case in enumerate(_cases(doc, "enc")):
        where = f"cases.enc[{k}]"
        cid = str(_get(case, "id", where))
        m = _int(_get(case, "m", where), f"{where}.m")
        e = _int(_get(case, "e", where), f"{where}.e")
        c = _vec(_get(case, "ciphertext", where), n1, q, f"{where}.ciphertext")
        encs[cid] = (m, c)
        b = (-_dot(c[1:], sk) + L * m + e) % q
        rep.add(f"{cid}: b = (-A·sk + L·m + e) mod q", b == c[0], f"b = {c[0]}, recomputed {b}")
        got, noise = dec_noise(c)
        rep.add(f"{cid}: Dec = m", got == m, f"Dec = {got}, m = {m}")
        rep.add(f"{cid}: noise = e", noise == e, f"noise {noise}, e {e}")
        rep.add(f"{cid}: |e| <= error_max", abs(e) <= ps.error_max, f"|{e}| vs {ps.error_max}")

    # enc2: every row minus m·B^i in column j is a fresh encryption of zero
    enc2s: dict[str, tuple[int, list[list[int]]]] = {}
    for k, case in enumerate(_cases(doc, "enc2")):
        where = f"cases.enc2[{k}]"
        cid = str(_get(case, "id", where))
        m = _int(_get(case, "m", where), f"{where}.m")
        rows = _get(case, "ciphertext", where)
        if not isinstance(rows, list) or len(rows) != ps.rows:
            raise VectorFormatError(f"{where}.ciphertext: expected {ps.rows} rows")
        mat = [_vec(r, n1, q, f"{where}.ciphertext[{t}]") for t, r in enumerate(rows)]
        enc2s[cid] = (m, mat)
        worst = 0
        zero = True
        for r, row in enumerate(mat):
            i, j = divmod(r, n1)
            o = list(row)
            o[j] = (o[j] - m * base**i) % q
            dm, dn = dec_noise(o)
            zero = zero and dm == 0
            worst = max(worst, abs(dn))
        rep.add(f"{cid}: rows − m·R decrypt to 0", zero)
        rep.add(f"{cid}: O noise <= error_max", worst <= ps.error_max, f"{worst} vs {ps.error_max}")

    for k, case in enumerate(_cases(doc, "add")):
        where = f"cases.add[{k}]"
        cid = str(_get(case, "id", where))
        ma, ca = _lookup(encs, _get(case, "a", where), f"{where}.a")
        mb, cb = _lookup(encs, _get(case, "b", where), f"{where}.b")
        c = _vec(_get(case, "ciphertext", where), n1, q, f"{where}.ciphertext")
        expected = _int(_get(case, "expected", where), f"{where}.expected")
        recomputed = [v % q for v in ref.add(ca, cb)]
        rep.add(f"{cid}: c = (c_a + c_b) mod q", recomputed == c)
        rep.add(f"{cid}: expected = m_a + m_b", expected == ma + mb, f"{expected} vs {ma + mb}")
        got, noise = dec_noise(c)
        rep.add(f"{cid}: Dec = expected", got == expected, f"Dec = {got}")
        if "noise" in case:
            rep.add(f"{cid}: noise", noise == _int(case["noise"], f"{where}.noise"))

    for k, case in enumerate(_cases(doc, "mult")):
        where = f"cases.mult[{k}]"
        cid = str(_get(case, "id", where))
        m1, mat = _lookup(enc2s, _get(case, "enc2", where), f"{where}.enc2")
        m2, c2 = _lookup(encs, _get(case, "enc", where), f"{where}.enc")
        d_raw = _get(case, "digits", where)
        if not isinstance(d_raw, list) or len(d_raw) != ps.rows:
            raise VectorFormatError(f"{where}.digits: expected {ps.rows} digits")
        d = [_int(v, f"{where}.digits[{t}]") for t, v in enumerate(d_raw)]
        c = _vec(_get(case, "ciphertext", where), n1, q, f"{where}.ciphertext")
        expected = _int(_get(case, "expected", where), f"{where}.expected")
        rep.add(f"{cid}: digits = D(c)", d == ref.decompose(c2))
        rep.add(f"{cid}: |digits| <= digit_max", all(abs(v) <= ps.digit_max for v in d))
        recomposed = [sum(d[i * n1 + j] * base**i for i in range(l)) % q for j in range(n1)]
        rep.add(f"{cid}: D(c)·R ≡ c (mod q)", recomposed == c2)
        prod = [sum(d[r] * mat[r][j] for r in range(ps.rows)) % q for j in range(n1)]
        rep.add(f"{cid}: c = D(c)·M mod q", prod == c)
        rep.add(f"{cid}: expected = m1·m2", expected == m1 * m2, f"{expected} vs {m1 * m2}")
        got, noise = dec_noise(c)
        rep.add(f"{cid}: Dec = expected", got == expected, f"Dec = {got}")
        if "noise" in case:
            rep.add(f"{cid}: noise", noise == _int(case["noise"], f"{where}.noise"))
    return rep


__all__ = [
    "CONVENTIONS",
    "DEFAULT_MAX_ENTRIES",
    "FILE_NAME",
    "FORMAT",
    "CaseCounts",
    "Check",
    "VectorFormatError",
    "VerifyReport",
    "export_vectors",
    "load_vectors",
    "verify_vectors",
    "write_vectors",
]

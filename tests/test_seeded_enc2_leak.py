"""The "seeded Enc2" transport of docs/crypto.md must not hand out the multiplier (issue 16, 4).

heform sends Enc2 matrices whole. docs/crypto.md sketches a compact form for multi-host use:
(seed, the b column, the l·N A-entries that m·R touched), the receiver re-expanding the rest
of A from the seed. The touched entries are (row r = i·(N+1) + j, column j), i < l, 1 <= j <= N.
If the seed also expands A *at those entries*, the receiver subtracts its re-expansion from
the sent value and reads m·B^i in the clear. This file implements that naive plan as a sender
would and breaks it as a receiver would, implements the correct plan (the touched entries'
masks from randomness that is never sent) and checks the detector finds nothing there.

``exposed_multiplier`` is the detector: any implementation of the feature should be run
through it (sent matrix, matrix regenerated from the seed it sends, known m).
It is a regression check, not a security proof: the argument is in docs/crypto.md.
"""

from __future__ import annotations

import pytest

from protocol.crypto.params import get_preset
from protocol.crypto.reference import cmod
from protocol.crypto.rng import CryptoRng
from protocol.crypto.secret import SecretContext

PS = get_preset("paper@N4")  # B = 10, so m·B^i shows as m followed by i zeros
CTX = SecretContext(PS)
N, N1, L_DIG, Q, BASE = PS.n, PS.n + 1, PS.n_digits, PS.q, PS.base
Mat = list[list[int]]

#: The l·N A-part positions (row, column) where R = g ⊗ I_{N+1} is non-zero.
TOUCHED = [(i * N1 + j, j) for i in range(L_DIG) for j in range(1, N1)]


def expand_a(seed: bytes) -> Mat:
    """The public expansion of a seed into an (l·(N+1)) × N matrix A over Z_q."""
    a = CTX.ring.uniform((PS.rows, N), CryptoRng.from_seed(seed))
    return [[int(v) for v in row] for row in CTX.ring.to_ints(a)]


def exposed_multiplier(sent: Mat, regenerated: Mat, m: int) -> list[tuple[int, int, int]]:
    """(row, column, i) of every A-entry where sent − regenerated ≡ ±m·B^i (mod q), m != 0.

    ``sent`` is the Enc2 as the receiver assembles it ([b, A] rows), ``regenerated`` the A the
    receiver can expand from what it was sent. Any hit means the transport exposes m·B^i.
    """
    assert m % Q != 0
    multiples = {(s * m * BASE**i) % Q: i for i in range(L_DIG) for s in (1, -1)}
    return [
        (r, c, multiples[(sent[r][c] - regenerated[r][c - 1]) % Q])
        for r in range(PS.rows)
        for c in range(1, N1)
        if (sent[r][c] - regenerated[r][c - 1]) % Q in multiples
    ]


def attacker_recover(message: dict[str, object]) -> int | None:
    """What a receiver without the key reads: m if the touched entries give it away."""
    regen = expand_a(message["seed"])  # type: ignore[arg-type]
    touched: dict[tuple[int, int], int] = message["touched"]  # type: ignore[assignment]
    diff = {(r, c): cmod(v - regen[r][c - 1], Q) for (r, c), v in touched.items()}
    guess = diff[(1, 1)]  # row i·(N+1) + j with i = 0, j = 1: m·B^0
    if all(diff[(i * N1 + j, j)] == cmod(guess * BASE**i, Q) for i, j in _ij()):
        return guess
    return None


def _ij() -> list[tuple[int, int]]:
    return [(r // N1, c) for r, c in TOUCHED]


def seeded_enc2(
    s: list[int], m: int, seed: bytes, noise: CryptoRng, *, unsent_masks: bool
) -> tuple[Mat, dict[str, object]]:
    """(the full Enc2 matrix, the compact message) of Enc2(m) under s = [1, sk].

    ``unsent_masks=False`` is the naive plan: A = expand(seed) everywhere. True is the correct
    one: at the touched entries A comes from ``noise`` (never sent) instead of the seed.
    """
    a = expand_a(seed)
    if unsent_masks:
        fresh = CTX.ring.to_ints(CTX.ring.uniform((len(TOUCHED),), noise))
        for (r, c), v in zip(TOUCHED, fresh, strict=True):
            a[r][c - 1] = int(v)
    errors = noise.uniform_symmetric(int(PS.error_bound or 0), PS.rows).tolist()
    full: Mat = []
    for r in range(PS.rows):
        b = (-sum(x * y for x, y in zip(a[r], s[1:], strict=True)) + errors[r]) % Q
        full.append([b, *a[r]])  # O = Enc(0): [b, A]
        i, j = divmod(r, N1)
        full[r][j] = (full[r][j] + m * BASE**i) % Q  # + m·R
    message = {
        "seed": seed,
        "b": [row[0] for row in full],
        "touched": {(r, c): full[r][c] for r, c in TOUCHED},
    }
    return full, message


def receiver_rebuild(message: dict[str, object]) -> Mat:
    """The receiver's Enc2: seed-expanded A, the sent b column and the sent touched entries."""
    a = expand_a(message["seed"])  # type: ignore[arg-type]
    rows = [[b, *a[r]] for r, b in enumerate(message["b"])]  # type: ignore[arg-type]
    for (r, c), v in message["touched"].items():  # type: ignore[attr-defined]
        rows[r][c] = v
    return rows


def row_noise(full: Mat, s: list[int], m: int) -> list[int]:
    """Per row r = i·(N+1) + j: (row·s − m·B^i·s_j) centred mod q, i.e. O_r·s = e_r."""
    out = []
    for r, row in enumerate(full):
        i, j = divmod(r, N1)
        out.append(cmod(sum(x * y for x, y in zip(row, s, strict=True)) - m * BASE**i * s[j], Q))
    return out


@pytest.fixture(scope="module")
def secret() -> list[int]:
    return CTX.secret_vector_ints(CTX.keygen(CryptoRng.from_seed("leak/key")))


M = 4321
SEED = b"public seed of A".ljust(32, b"\0")


def test_the_naive_plan_leaks_the_multiplier(secret: list[int]) -> None:
    full, msg = seeded_enc2(secret, M, SEED, CryptoRng.from_seed("leak/e"), unsent_masks=False)
    assert receiver_rebuild(msg) == full  # the transport works ...
    assert all(abs(e) <= PS.error_max for e in row_noise(full, secret, M))
    hits = exposed_multiplier(full, expand_a(SEED), M)  # ... and exposes every touched entry
    assert sorted((r, c) for r, c, _ in hits) == sorted(TOUCHED)
    assert attacker_recover(msg) == M
    regen = expand_a(SEED)
    assert cmod(full[1 * N1 + 1][1] - regen[1 * N1 + 1][0], Q) == 43210  # i = 1: m·B


def test_unsent_masks_at_the_touched_entries_hide_it(secret: list[int]) -> None:
    for m in (M, -M, 1):
        full, msg = seeded_enc2(
            secret, m, SEED, CryptoRng.from_seed(f"leak/{m}"), unsent_masks=True
        )
        assert receiver_rebuild(msg) == full  # the receiver still gets exactly this Enc2
        assert all(abs(e) <= PS.error_max for e in row_noise(full, secret, m))
        assert exposed_multiplier(full, expand_a(SEED), m) == []
        assert attacker_recover(msg) is None
        # only the touched entries differ from the seed's expansion, so the rest travels free
        regen = expand_a(SEED)
        differ = {
            (r, c) for r in range(PS.rows) for c in range(1, N1) if full[r][c] != regen[r][c - 1]
        }
        assert differ == set(TOUCHED)

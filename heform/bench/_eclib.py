"""eclib's Regev/GSW (public-key, base-2 gadget) in ``heform bench crypto``, where installed.

Timed beside the fast path at the same N and q, as a third column; every call goes through
:func:`~heform.bench._timing.slow_time` (predicted, cut at the deadline).
"""

from __future__ import annotations

import math
import secrets
from types import ModuleType
from typing import Final

import numpy as np

from heform.bench._rows import M1, M, Progress
from heform.bench._timing import DeadlinePassed, Predictor, Slow, deadline_alarm, slow_time, timed
from protocol.crypto.params import ParamSet

ECLIB_SIGMA: Final = 3.2


def bench_eclib(
    eclib: tuple[ModuleType, ModuleType],
    ps: ParamSet,
    pred: Predictor,
    deadline: float,
    samples: int,
    progress: Progress,
) -> dict[str, Slow]:
    """eclib's Regev Enc/Dec, GSW encryption and GSW×Regev product at this N and q."""
    regev, gsw = eclib
    n, q = ps.n, ps.q
    out: dict[str, Slow] = {}
    why = pred.skip("keygen", n, deadline)
    if why:
        return {op: Slow(note=f"eclib {why}") for op in ("enc", "dec", "enc2", "mult")}
    try:
        with deadline_alarm(deadline):
            t_key, (params, pk, esk) = timed(lambda: regev.keygen(n, ps.p, q, ECLIB_SIGMA))
    except DeadlinePassed:
        pred.record("keygen", n, deadline * 1.01)
        return {op: Slow(note="eclib keygen cut at the deadline") for op in ("enc", "dec")}
    pred.record("keygen", n, t_key)
    params.l = math.ceil(math.log2(q))
    params.N = (n + 1) * params.l
    out["enc"], ce = slow_time(
        "enc", n, lambda: regev.encrypt(params, pk, M), pred, deadline, samples
    )
    if ce is not None:
        out["dec"], _ = slow_time(
            "dec", n, lambda: regev.decrypt(params, esk, ce), pred, deadline, samples
        )
    out["enc2"], cg = slow_time(
        "enc2", n, lambda: gsw.encrypt(params, pk, M1), pred, deadline, samples
    )
    if ce is not None:
        if cg is None:
            # The product's cost does not depend on the entries: time it on a uniformly random
            # GSW-shaped matrix where eclib's own GSW encryption is out of reach.
            cg = np.array(
                [[secrets.randbelow(q) for _ in range(params.N)] for _ in range(n + 1)],
                dtype=object,
            )
        out["mult"], _ = slow_time(
            "mult", n, lambda: gsw.mult(params, cg, ce), pred, deadline, samples
        )
        if out["enc2"].seconds is None:
            out["mult"].note = "eclib mult on a random GSW-shaped matrix"
        out["mult_cold"] = out["mult"]  # eclib caches nothing either
    for s in out.values():
        if s.note and not s.note.startswith("eclib"):
            s.note = f"eclib {s.note}"
    progress.say(f"eclib N={n}: keygen {t_key:.2f} s")
    return out

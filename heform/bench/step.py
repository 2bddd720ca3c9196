"""`heform bench step`: one whole agent step in process, beside the pure-Python integers.

A step is what agent 1 of the paper's triangle does every Ts: quantize and encrypt its two
edges (6 Enc2, 5 Enc), the edge's evaluation (17 ×_C), decryption and the sum into u_1. Two
variants of this project's path are timed: ``pooled`` (the deployed configuration: the Enc2
masks O come from a ZeroPool filled beforehand, so only m·R is added online) and ``fresh``
(every Enc2 draws its O during the step). Beside them, in the same run, the same equations on
Python ints (heform.reproduce.reference_step), skipped where one step would exceed --deadline.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import asdict, dataclass
from typing import Any, Final

NAME: Final = "step"
HELP: Final = "time one whole agent step (encrypt, edge evaluation, decrypt) in process"

FULL_N: Final = (10, 30, 60, 90, 120)
QUICK_N: Final = (10,)
#: targets on the paper's modulus, pooled variant (ms)
TARGETS_MS: Final = {10: 5.0, 120: 40.0}
ENC2_PER_STEP: Final = 6


@dataclass
class StepRow:
    """One measured configuration."""

    N: int
    preset: str
    variant: str
    samples: int
    agent_ms_median: float
    edge_ms_median: float
    total_ms_median: float
    total_ms_p90: float
    reference_ms_median: float | None
    ratio: float | None
    target_ms: float | None
    decrypt_errors: int
    #: the edge's Ed25519 signature of the encoded result, and the agent's verification (µs)
    sign_us_median: float
    verify_signature_us_median: float
    #: the agent's result checks in finish: with the plaintext comparison (verify) and without
    check_us_median: float
    check_no_verify_us_median: float


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of the step benchmark."""
    parser.add_argument("--json", action="store_true", help="print rows as JSON")
    parser.add_argument("--quick", action="store_true", help="N = 10 only, few samples")
    parser.add_argument("--samples", type=int, default=30, help="steps timed per row")
    parser.add_argument(
        "--deadline", type=float, default=60.0, help="skip the reference above this (s/step)"
    )


def _preset(family: str, n: int) -> str:
    if family == "paper":
        return "paper" if n == 10 else f"paper-N{n}"
    return f"fast@N{n}"


def _measurements(count: int) -> list:  # list[AgentMeasurement]
    """Agent 1's measurements along the paper's plaintext trajectory (same for every row)."""
    import numpy as np

    from protocol.control.law import AgentMeasurement, rotation
    from protocol.control.scenario import paper_scenario
    from sim.runner import run

    res = run(paper_scenario(steps=count), "plain", "kinematic", 0)
    graph = res.scenario.graph
    out = []
    for t in range(count):
        p, theta = res.positions[t], float(res.orientations[t][0])
        rel = {j: rotation(-theta) @ (p[j] - p[0]) for j in graph.neighbours(0)}
        out.append(AgentMeasurement.from_mapping(0, {j: np.asarray(v) for j, v in rel.items()}))
    return out


def _bench(family: str, n: int, samples: int, deadline: float, meas: list) -> list[StepRow]:
    from agent_client.encrypted import EncryptedAgent
    from heform.reproduce.reference_step import ReferenceAgent
    from protocol.auth import EdgeSigner, TrustedEdges
    from protocol.control.scenario import paper_scenario
    from protocol.crypto.params import get_preset
    from protocol.crypto.rng import CryptoRng
    from protocol.evaluate import evaluate_step

    ps = get_preset(_preset(family, n))
    law = paper_scenario().agent_law(0)
    signer = EdgeSigner.generate()
    trust = TrustedEdges.of([signer.public_key])
    rows = []
    ref_ms: float | None = None
    if family == "paper":
        ref = ReferenceAgent(law, ps, seed=1)
        t0 = time.perf_counter()
        ref.step(meas[0])
        first = time.perf_counter() - t0
        if first <= deadline:
            times = [first]
            for m in meas[1 : max(1, min(samples, int(20.0 / max(first, 1e-3))))]:
                times.append(ref.step(m).seconds)
            ref_ms = 1e3 * statistics.median(times)
    for variant in ("pooled", "fresh"):
        pool = samples * ENC2_PER_STEP + 8 if variant == "pooled" else 0
        agent = EncryptedAgent(law, ps, rng=CryptoRng.from_seed(2), pool_capacity=pool)
        if agent.pool is not None:
            agent.pool.wait_filled(pool, timeout=600.0)
            # Offline work is done: stop the filler so it does not compete for the 2 cores.
            agent.pool.close()
        a_times, e_times = [], []
        sign_t, verify_t, check_t, check_nv_t = [], [], [], []
        for m in (meas * (1 + samples // len(meas)))[:samples]:
            t0 = time.perf_counter()
            inputs, private = agent.prepare(m)
            t1 = time.perf_counter()
            out = evaluate_step(agent.ctx, agent.eval_keys, inputs)
            t2 = time.perf_counter()
            agent.finish(out, private)
            t3 = time.perf_counter()
            a_times.append((t1 - t0) + (t3 - t2))
            e_times.append(t2 - t1)
            st, vt, ct, cn = _auth_and_check_us(agent, out, private, signer, trust)
            sign_t.append(st)
            verify_t.append(vt)
            check_t.append(ct)
            check_nv_t.append(cn)
        agent.close()
        totals = sorted(a + e for a, e in zip(a_times, e_times, strict=True))
        total = 1e3 * statistics.median(totals)
        rows.append(
            StepRow(
                N=n,
                preset=ps.name,
                variant=variant,
                samples=samples,
                agent_ms_median=1e3 * statistics.median(a_times),
                edge_ms_median=1e3 * statistics.median(e_times),
                total_ms_median=total,
                total_ms_p90=1e3 * totals[int(0.9 * (len(totals) - 1))],
                reference_ms_median=ref_ms,
                ratio=None if ref_ms is None else ref_ms / total,
                target_ms=TARGETS_MS.get(n) if family == "paper" and variant == "pooled" else None,
                decrypt_errors=agent.decrypt_errors,
                sign_us_median=statistics.median(sign_t),
                verify_signature_us_median=statistics.median(verify_t),
                check_us_median=statistics.median(check_t),
                check_no_verify_us_median=statistics.median(check_nv_t),
            )
        )
    return rows


def _auth_and_check_us(
    agent: Any, out: Any, private: Any, signer: Any, trust: Any
) -> tuple[float, float, float, float]:
    """µs of: signing the encoded result, verifying it, finish's checks with and without verify.

    The result is encoded as the edge sends it; the checks run on the step's decryptions (the
    expected integers are computed in prepare either way: a few integer products per edge).
    """
    from protocol.codec import encode
    from protocol.convert import outputs_to_wire
    from protocol.messages import StepResult

    data = encode(
        StepResult(agent_id=0, seq=1, edge_id="bench", eval_ms=0.0, edges=outputs_to_wire(out))
    )
    ksid = "ab" * 32
    t0 = time.perf_counter()
    att = signer.attachment("bench", "result", 0, ksid, 1, data)
    t1 = time.perf_counter()
    ok = trust.verify(att, "bench", "result", 0, ksid, 1, data)
    t2 = time.perf_counter()
    assert ok
    parts = []
    for pe, o in zip(private.edges, out, strict=True):
        parts.append(o.gradient)
        if pe.expect_comp is not None:
            parts.extend([o.compensation, o.xi_next])
    ints, noises = agent._dec_all(parts)
    verify = agent.verify
    t3 = time.perf_counter()
    agent._check(private, ints, noises)
    t4 = time.perf_counter()
    agent.verify = False
    agent._check(private, ints, noises)
    t5 = time.perf_counter()
    agent.verify = verify
    return 1e6 * (t1 - t0), 1e6 * (t2 - t1), 1e6 * (t4 - t3), 1e6 * (t5 - t4)


def run(args: argparse.Namespace) -> int:
    """Measure every row and print a table (or JSON)."""
    ns = QUICK_N if args.quick else FULL_N
    samples = min(args.samples, 5) if args.quick else args.samples
    meas = _measurements(max(samples, 10))
    rows: list[StepRow] = []
    jobs = [(f, n) for f in ("paper", "fast") for n in ns]
    for i, (family, n) in enumerate(jobs, 1):
        print(f"[{i}/{len(jobs)}] step {family} N={n} …", file=sys.stderr, flush=True)
        rows.extend(_bench(family, n, samples, args.deadline, meas))
    if args.json:
        print(json.dumps([asdict(r) for r in rows], indent=2))
        return 0
    head = f"{'preset':<14}{'variant':<8}{'agent ms':>10}{'edge ms':>10}{'total ms':>10}"
    print(head + f"{'p90 ms':>9}{'ref ms':>11}{'ratio':>8}{'target':>8}")
    auth_rows = rows
    for r in rows:
        ref = "—" if r.reference_ms_median is None else f"{r.reference_ms_median:.1f}"
        ratio = "—" if r.ratio is None else f"{r.ratio:.0f}×"
        target = (
            ""
            if r.target_ms is None
            else (f"{'met' if r.total_ms_median <= r.target_ms else 'MISSED'} ≤{r.target_ms:.0f}")
        )
        print(
            f"{r.preset:<14}{r.variant:<8}{r.agent_ms_median:>10.2f}{r.edge_ms_median:>10.2f}"
            f"{r.total_ms_median:>10.2f}{r.total_ms_p90:>9.2f}{ref:>11}{ratio:>8} {target}"
        )
    print(
        f"\n{'preset':<14}{'variant':<8}{'sign us':>9}{'verify-sig us':>15}"
        f"{'checks us':>11}{'no-verify us':>14}"
    )
    for r in auth_rows:
        print(
            f"{r.preset:<14}{r.variant:<8}{r.sign_us_median:>9.1f}"
            f"{r.verify_signature_us_median:>15.1f}{r.check_us_median:>11.1f}"
            f"{r.check_no_verify_us_median:>14.1f}"
        )
    return 0

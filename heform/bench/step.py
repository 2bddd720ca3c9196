"""`heform bench step`: one whole agent step in process, beside the pure-Python integers.

A step is what agent 1 of the paper's triangle does every Ts: quantize and encrypt its two
edges (6 Enc2, 5 Enc), the edge's evaluation (17 ×_C), decryption and the sum into u_1. Two
variants of this project's path are timed: ``pooled`` (the deployed configuration: the Enc2
masks O come from a ZeroPool filled beforehand, so only m·R is added online) and ``fresh``
(every Enc2 draws its O during the step). Beside them, in the same run, the same equations on
Python ints (heform.reproduce.reference_step), skipped where one step would exceed --deadline.

Rows of the Ring-LWE/RGSW family (``rlwe-4096`` in the full run, ``--ring NAME`` to choose)
time the same step on RLWE/RGSW (pooled: the agent's RgswPool of RGSW-of-zero, filled
beforehand) against issue 20's target, and state the wire bytes of one agent step and the
evaluation-key bytes from protocol.crypto.rlwe.wire's size functions (seeded parts where the
family allows them). Their signing figures stay empty until the wire slice encodes ring
ciphertexts.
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
#: ring presets of the full run
RING_PRESETS: Final = ("rlwe-4096",)
#: issue 20's targets for the ring family: whole step (ms), wire bytes per step, eval keys
RING_TARGET_MS: Final = 15.0
RING_TARGET_WIRE_BYTES: Final = 4_000_000
RING_TARGET_KEY_BYTES: Final = 8_000_000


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
    sign_us_median: float | None
    verify_signature_us_median: float | None
    #: the agent's result checks in finish: with the plaintext comparison (verify) and without
    check_us_median: float
    check_no_verify_us_median: float
    #: ring family only: bytes of one agent step both ways, and of the evaluation keys
    #: (uint64 words, seeded parts; the bit-packed least beside them)
    wire_bytes_per_step: int | None = None
    wire_bytes_per_step_packed: int | None = None
    eval_key_bytes: int | None = None
    eval_key_bytes_packed: int | None = None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of the step benchmark."""
    parser.add_argument("--json", action="store_true", help="print rows as JSON")
    parser.add_argument("--quick", action="store_true", help="N = 10 only, few samples")
    parser.add_argument("--samples", type=int, default=30, help="steps timed per row")
    parser.add_argument(
        "--deadline", type=float, default=60.0, help="skip the reference above this (s/step)"
    )
    parser.add_argument(
        "--ring", action="append", default=None, metavar="NAME",
        help="ring-family preset to time (repeatable; default rlwe-4096 in the full run, "
        "none with --quick)",
    )  # fmt: skip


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


def ring_wire_bytes(ps: Any, law: Any, mode: str = "evolve") -> dict[str, int]:
    """Bytes of one agent step (agent → edge and back) and of the evaluation keys.

    The ring family's step is packed (docs/crypto.md §7.9). Up, per edge: RGSW(X^σ·(z̄_x +
    z̄_y·X)) and RGSW(z̃̄), seeded; once a step the seeded RLWE A that holds every edge's ē (and
    the estimating edges' μ̄ and ȳ); per estimating edge the state RLWE(ξ̄̄) (an edge result in
    evolve mode: whole). Down, once a step: one gradient RLWE (2 slots per edge) and, with an
    estimating edge, one compensation RLWE; per estimating edge ξ̄̄(t+1); all whole (results
    have no seed). Keys: RGSW of c̄1, c̄2, 1, Ḡ, seeded.
    """
    from protocol.crypto.rlwe.wire import rgsw_bytes, rlwe_bytes

    out: dict[str, int] = {}
    for tag, packed in (("", False), ("_packed", True)):
        rgsw_s = rgsw_bytes(ps, seeded=True, packed=packed)
        rlwe_s = rlwe_bytes(ps, seeded=True, packed=packed)
        rlwe_f = rlwe_bytes(ps, packed=packed)
        up = rlwe_s if law.edges else 0
        down = rlwe_f if law.edges else 0
        if any(e.estimating for e in law.edges):
            down += rlwe_f
        for e in law.edges:
            up += 2 * rgsw_s
            if e.estimating:
                up += rlwe_f if mode == "evolve" else rlwe_s
                down += rlwe_f
        out[f"up{tag}"], out[f"down{tag}"] = up, down
        out[f"step{tag}"] = up + down
        out[f"keys{tag}"] = 4 * rgsw_s
    return out


def _bench_ring(name: str, samples: int, meas: list) -> list[StepRow]:
    from agent_client.encrypted import EncryptedAgent
    from protocol.control.scenario import paper_scenario
    from protocol.crypto.rlwe.params import get_ring_preset
    from protocol.crypto.rng import CryptoRng
    from protocol.evaluate import evaluate_step

    ps = get_ring_preset(name)
    law = paper_scenario().agent_law(0)
    sizes = ring_wire_bytes(ps, law)
    rows = []
    for variant in ("pooled", "fresh"):
        n_samples = samples if variant == "pooled" else max(1, min(samples, 10))
        # the packed step makes 2 RGSW per edge (docs/crypto.md §7.9)
        pool = n_samples * 2 * len(law.edges) + 8 if variant == "pooled" else 0
        agent = EncryptedAgent(law, ps, rng=CryptoRng.from_seed(2), pool_capacity=pool)
        if agent.pool is not None:
            agent.pool.wait_filled(pool, timeout=600.0)
            agent.pool.close()  # offline work done: the filler must not compete for the cores
        a_times, e_times, check_t, check_nv_t = [], [], [], []
        for m in (meas * (1 + n_samples // len(meas)))[:n_samples]:
            t0 = time.perf_counter()
            inputs, private = agent.prepare(m)
            t1 = time.perf_counter()
            out = evaluate_step(agent.ctx, agent.eval_keys, inputs)
            t2 = time.perf_counter()
            agent.finish(out, private)
            t3 = time.perf_counter()
            a_times.append((t1 - t0) + (t3 - t2))
            e_times.append(t2 - t1)
            ct, cn = _check_us(agent, out, private)
            check_t.append(ct)
            check_nv_t.append(cn)
        agent.close()
        totals = sorted(a + e for a, e in zip(a_times, e_times, strict=True))
        rows.append(
            StepRow(
                N=ps.n,
                preset=ps.name,
                variant=variant,
                samples=len(totals),
                agent_ms_median=1e3 * statistics.median(a_times),
                edge_ms_median=1e3 * statistics.median(e_times),
                total_ms_median=1e3 * statistics.median(totals),
                total_ms_p90=1e3 * totals[int(0.9 * (len(totals) - 1))],
                reference_ms_median=None,
                ratio=None,
                target_ms=RING_TARGET_MS if variant == "pooled" and "@" not in name else None,
                decrypt_errors=agent.decrypt_errors,
                sign_us_median=None,
                verify_signature_us_median=None,
                check_us_median=statistics.median(check_t),
                check_no_verify_us_median=statistics.median(check_nv_t),
                wire_bytes_per_step=sizes["step"],
                wire_bytes_per_step_packed=sizes["step_packed"],
                eval_key_bytes=sizes["keys"],
                eval_key_bytes_packed=sizes["keys_packed"],
            )
        )
    return rows


def _check_us(agent: Any, out: Any, private: Any) -> tuple[float, float]:
    """µs of finish's checks on this step's decryptions, with and without verify."""
    ints, noises = agent.decrypt_step(out, private)
    verify = agent.verify
    t0 = time.perf_counter()
    agent._check(private, ints, noises)
    t1 = time.perf_counter()
    agent.verify = False
    agent._check(private, ints, noises)
    t2 = time.perf_counter()
    agent.verify = verify
    return 1e6 * (t1 - t0), 1e6 * (t2 - t1)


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
    ints, noises = agent.decrypt_step(out, private)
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
    rings = args.ring if args.ring is not None else ([] if args.quick else list(RING_PRESETS))
    total = len(jobs) + len(rings)
    for i, (family, n) in enumerate(jobs, 1):
        print(f"[{i}/{total}] step {family} N={n} …", file=sys.stderr, flush=True)
        rows.extend(_bench(family, n, samples, args.deadline, meas))
    for i, name in enumerate(rings, len(jobs) + 1):
        print(f"[{i}/{total}] step {name} …", file=sys.stderr, flush=True)
        rows.extend(_bench_ring(name, samples, meas))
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
        sign = "—" if r.sign_us_median is None else f"{r.sign_us_median:.1f}"
        ver = "—" if r.verify_signature_us_median is None else f"{r.verify_signature_us_median:.1f}"
        print(
            f"{r.preset:<14}{r.variant:<8}{sign:>9}{ver:>15}{r.check_us_median:>11.1f}"
            f"{r.check_no_verify_us_median:>14.1f}"
        )
    ring_rows = [r for r in rows if r.wire_bytes_per_step is not None]
    if ring_rows:
        print(
            f"\n{'preset':<14}{'wire B/step':>13}{'packed':>12}{'target':>10}"
            f"{'eval keys B':>13}{'packed':>12}{'target':>10}"
        )
        for r in ring_rows:
            if r.variant != "pooled":
                continue
            assert r.wire_bytes_per_step_packed is not None and r.eval_key_bytes is not None
            w_ok = "met" if r.wire_bytes_per_step <= RING_TARGET_WIRE_BYTES else "MISSED"
            k_ok = "met" if r.eval_key_bytes <= RING_TARGET_KEY_BYTES else "MISSED"
            print(
                f"{r.preset:<14}{r.wire_bytes_per_step:>13,}{r.wire_bytes_per_step_packed:>12,}"
                f"{w_ok:>10}{r.eval_key_bytes:>13,}{r.eval_key_bytes_packed or 0:>12,}{k_ok:>10}"
            )
    return 0

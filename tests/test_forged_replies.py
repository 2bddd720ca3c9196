"""A forger on the bus without the ACL: it sniffs every step and answers it first.

For each step it sees, the forger publishes on the agent's reply keys, before the edge can
answer: a result whose gradients are trivial ciphertexts [Δ·L, 0, …, 0] of a huge command and
whose ``xi_next`` says μ̂ = 1000 (both decrypt to the forger's value under *any* key), once
unsigned and once signed with the forger's own Ed25519 key; and an unsigned ``error``
(UNKNOWN_KEY_SET, which would make the agent re-register). docs/reliability.md: none of it
may move the formation. In lockstep the run is deterministic, so "no effect" is exact: the
final μ̂ and distance errors equal the undisturbed run's.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any, Final

import numpy as np
import zenoh
from live_fleet import assert_converged, baseline, fleet_dir

from protocol import keys as K
from protocol.auth import EdgeSigner
from protocol.codec import decode, encode
from protocol.control.encoding import Encoding
from protocol.messages import (
    CiphertextBlock,
    EdgeOutput,
    ErrorMessage,
    StepRequest,
    StepResult,
)
from protocol.wire import ErrorCode, context_for

#: the forged command's integer (≈ 10^9 / scale: far beyond any real u)
FORGED_GRADIENT: Final = 10**9
FORGED_MU: Final = 1000.0


def trivial(template: CiphertextBlock, shape: tuple[int, ...], value: int) -> CiphertextBlock:
    """Blocks of ``shape`` whose every ciphertext is [value·L, 0, …, 0] (Dec = value, any key)."""
    params = context_for(template.param_set).params
    one = ((value * params.L) % params.q).to_bytes(template.width, "little")
    one += bytes(template.width * params.n)
    count = int(np.prod(shape)) if shape else 1
    return template.model_copy(update={"shape": shape, "data": one * count})


def forged_result(req: StepRequest) -> StepResult:
    """What the forger sends for ``req``: its command, its μ̂, well-formed in every field."""
    enc = Encoding()
    xi = round(FORGED_MU / (enc.s1 * enc.s2))
    edges = tuple(
        EdgeOutput(
            edge=e.edge,
            gradient=trivial(e.e, (2,), FORGED_GRADIENT),
            compensation=None if e.estimator is None else trivial(e.e, (2,), FORGED_GRADIENT),
            xi_next=None if e.estimator is None else trivial(e.e, (), xi),
        )
        for e in req.edges
    )
    return StepResult(agent_id=req.agent_id, seq=req.seq, edge_id="edge-1", eval_ms=0.1,
                      edges=edges)  # fmt: skip


class Forger:
    """Sniffs every agent's steps and answers each at once, three ways (module docstring)."""

    def __init__(self, session: zenoh.Session, fleet: str) -> None:
        self.session = session
        self.fleet = fleet
        self.signer = EdgeSigner.generate()  # not in any agent's trust file
        self.sent = 0
        self.lock = threading.Lock()
        self._sub = session.declare_subscriber(K.step_pattern(fleet), self._on_step)

    def _on_step(self, sample: zenoh.Sample) -> None:
        try:
            req = decode(sample.payload.to_bytes(), StepRequest)
        except Exception:
            return
        data = encode(forged_result(req))
        key = K.result_key(self.fleet, req.agent_id)
        att = self.signer.attachment(self.fleet, "result", req.agent_id, req.key_set_id,
                                     req.seq, data)  # fmt: skip
        err = ErrorMessage(code=ErrorCode.UNKNOWN_KEY_SET, message="register again",
                           seq=req.seq, agent_id=req.agent_id)  # fmt: skip
        self.session.put(key, data)
        self.session.put(key, data, attachment=att)
        self.session.put(K.error_key(self.fleet, req.agent_id), encode(err))
        with self.lock:
            self.sent += 3

    def close(self) -> None:
        """Stop sniffing."""
        self._sub.undeclare()


def test_forged_results_and_errors_from_the_bus_do_not_move_the_formation(
    tmp_path: Path,
) -> None:
    base = baseline()
    with fleet_dir(tmp_path) as f:
        f.start_router()
        forger = Forger(f.obs.session, f.fleet)
        try:
            f.start_edge()
            f.start_agents(3)
            f.start_sim(duration=30.0)
            out = f.finish()
        finally:
            forger.close()
    agents: list[dict[str, Any]] = out["agents"]
    dropped = [a["unauthenticated_replies"] for a in agents]
    print(
        f"[reliability] forger without ACL: {forger.sent} forged replies, dropped unread by the"
        f" agents {dropped}, rejected after decryption {[a['rejected_results'] for a in agents]},"
        f" mu_hat {out['mu_hat_final']} vs undisturbed {base['mu_hat_final']}"
    )
    assert forger.sent >= 3 * 300
    # Every agent saw forgeries (at least one per step it sent) and dropped them unread.
    assert all(d >= a["steps"] for d, a in zip(dropped, agents, strict=True))
    assert all(a["rejected_results"] == 0 for a in agents)
    assert all(a["registrations"] == 1 for a in agents)  # the forged errors changed nothing
    assert out["steps"] == 300 and out["decrypt_errors"] == 0
    # Lockstep is deterministic: the formation is the undisturbed run's, exactly.
    for label, mu in base["mu_hat_final"].items():
        assert out["mu_hat_final"][label] == mu, (label, out["mu_hat_final"], base["mu_hat_final"])
    for label, e in base["distance_errors"].items():
        assert out["distance_errors"][label] == e, label
    assert_converged(out)

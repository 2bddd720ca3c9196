"""The whole encrypted formation in one process: every agent's EncryptedAgent, the edge as a call.

Simulation, not a robot: ``heform simulate``, ``heform reproduce`` and the tests run the
paper's system this way (sim.runner drives it as a FormationController). The agents are
agent_client's own; the edge is protocol.evaluate's pure function, the one the edge daemon
runs. Keys come from the OS unless a test passes ``key_seed``: decryptions are exact, so the
run's integers do not depend on the key.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from agent_client.encrypted import EncryptedAgent, ResultRejected, StateMode
from protocol.control.dataflow import EdgeInput, EdgeOutput, EvalKeys
from protocol.control.encoding import AnyParams, Encoding, noise_scale
from protocol.control.law import AgentMeasurement
from protocol.crypto.params import get_preset
from protocol.crypto.rlwe.params import get_ring_preset, is_ring_preset
from protocol.crypto.rng import CryptoRng
from protocol.evaluate import evaluate_step

log = logging.getLogger("heform.agent")


#: the edge as a function of (the agent's public context, its evaluation keys, the step's inputs)
Evaluator = Callable[[Any, EvalKeys, Sequence[EdgeInput]], list[EdgeOutput]]


def resolve_params(preset: str | AnyParams) -> AnyParams:
    """A parameter set of either family from a preset name (``rlwe-…`` names the ring family)."""
    if not isinstance(preset, str):
        return preset
    return get_ring_preset(preset) if is_ring_preset(preset) else get_preset(preset)


class EncryptedController:
    """In-process encrypted formation: one EncryptedAgent per agent, the edge as a function call.

    Implements sim.runner.FormationController.
    """

    name = "encrypted"

    def __init__(
        self,
        scenario: object,
        preset: str | AnyParams = "paper",
        mode: StateMode = "evolve",
        key_seed: int | None = None,
        *,
        encoding: Encoding | None = None,
        evaluator: Evaluator = evaluate_step,
    ) -> None:
        params = resolve_params(preset)
        log.warning("parameter set %s: %s", params.name, params.security_note)
        # Keys from the OS unless a test asks for a public seed: decryptions are exact, so the
        # run's integers (and every figure) are the same whatever the keys.
        if key_seed is not None:
            log.warning("INSECURE: keys from the public seed %d (tests only)", key_seed)
        root = CryptoRng.from_seed(key_seed) if key_seed is not None else CryptoRng()
        graph = scenario.graph  # type: ignore[attr-defined]
        self.scenario = scenario
        self.params = params
        self.evaluator = evaluator
        self.agents = [
            EncryptedAgent(
                scenario.agent_law(i),  # type: ignore[attr-defined]
                params,
                encoding=encoding,
                mode=mode,
                rng=root.spawn(f"agent-{i}"),
                estimator=scenario.estimator,  # type: ignore[attr-defined]
            )
            for i in range(graph.n_agents)
        ]
        self.eval_seconds = 0.0

    def step(self, t: int, measurements: Sequence[AgentMeasurement]) -> list[npt.NDArray]:
        """u_i(t) per agent through the full encrypted round trip."""
        import time

        out = []
        for agent, m in zip(self.agents, measurements, strict=True):
            inputs, private = agent.prepare(m)
            t0 = time.perf_counter()
            results = self.evaluator(agent.ctx, agent.eval_keys, inputs)
            self.eval_seconds += time.perf_counter() - t0
            try:
                out.append(agent.finish(results, private))
            except ResultRejected:
                out.append(np.zeros(2))  # not applied: the robot stands still this step
        return out

    def mu_hat(self) -> dict[int, float]:
        """μ̂ of every edge from its estimating agent's decryption."""
        out: dict[int, float] = {}
        for a in self.agents:
            out.update(a.mu_hat())
        return dict(sorted(out.items()))

    def metrics(self) -> dict[str, float | int | None]:
        """Noise and decryption diagnostics over all agents."""
        watches = [a.noise_watch for a in self.agents if a.noise_watch.history]
        predicted = [w.predicted_failure_step() for w in watches]
        predicted = [p for p in predicted if p is not None]
        return {
            "noise_bits_used_max": max(a.noise_bits_used_max for a in self.agents),
            "noise_bits_budget": math.log2(noise_scale(self.params) / 2),
            "decrypt_errors": sum(a.decrypt_errors for a in self.agents),
            "rejected_results": sum(a.rejected_results for a in self.agents),
            "noise_growth_per_step": max((w.growth_per_step() for w in watches), default=0.0),
            "predicted_first_wrong_decryption_step": min(predicted) if predicted else None,
            "noise_warning_step": min(
                (w.warned_at for w in watches if w.warned_at is not None), default=None
            ),
            "preset": self.params.name,
            "security_bits": round(self.params.security.bits, 1),
        }

    def close(self) -> None:
        """Release agents' pools."""
        for a in self.agents:
            a.close()

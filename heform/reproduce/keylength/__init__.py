"""The paper's robustness study (Fig. "effect of key length N"): Monte Carlo over N with delays.

Scenario: the triangle with all sides 1.0 m at t = 0, d* = 0.8 m, agent 1 carrying μ = 0.1 on
both of its edges (``build_scenario`` with the paper's mismatch spec); the trace is agent 1's
distance error to agent 2, ‖z_12‖ − 0.8 (head side). The loop is the delay model of
:mod:`heform.reproduce.asyncsim`: the step time τ of each agent step delays its velocity update.

Series (implementation × parameters):

* this project's cryptosystem (``Context``) with the paper's parameters ``paper-N`` for N ≤ 120
  and the ``fast`` preset for N ≥ 256; and with the ``fast`` preset at every N;
* the pure-Python integers (``Reference``, :mod:`heform.reproduce.reference_step`), same
  parameters as the first.

Where τ comes from. Live runs: every agent step is a real encrypted step at that N, and its
measured time is its τ. Replay runs: the values are real encrypted steps too, on the cheapest
exact preset (``fast@N10``: decryption is exact at every N, so the decrypted integers — hence
u — do not depend on N; the agents check every decryption against the exact product), and τ is
resampled (seeded) from the measured times of that implementation at that N: from the live runs
for this project (or, without live runs, from sampled real steps), from sampled whole pure-Python
steps for the reference (too slow to run on every step), extrapolated where even one sample would
not fit. Every run has fresh keys.
"""

from __future__ import annotations

from heform.reproduce.keylength.config import (
    KeylengthConfig,
    Series,
    full_config,
    keylength_scenario,
    quick_config,
)
from heform.reproduce.keylength.experiment import run_keylength

__all__ = [
    "KeylengthConfig",
    "Series",
    "full_config",
    "keylength_scenario",
    "quick_config",
    "run_keylength",
]

"""Local stability of the discretised closed loop, checked before a run.

The discrete map x(t+1) = F(x(t)) with x = (p, ξ) is

    p(t+1) = p(t) + Ts · u(p, ξ),    ξ(t+1) = ξ(t) + Ts · κ · (e^tail(p) − ξ),

(the world-frame form: body rotations cancel in the equivariant law). We linearise it
analytically at the target shape (d^tail = d^head = d*, ξ = 0), where the three rigid-motion
modes (two translations, one rotation) sit exactly at λ = 1, and refuse gains whose Jacobian has
any |λ| > 1 + 1e-9.

    >>> from protocol.control.graphs import get_graph
    >>> from protocol.control.law import ControlGains
    >>> round(check_gains(get_graph("triangle"), ControlGains()).spectral_radius, 12)
    1.0
    >>> try:
    ...     check_gains(get_graph("triangle"), ControlGains(c1=10.0, c2=10.0))
    ... except UnstableGainsError as exc:
    ...     print(exc)
    closed loop unstable: spectral radius 2.050833 > 1 (c1=10, c2=10, kappa=1, Ts=0.1)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Final

import numpy as np
import numpy.typing as npt

from protocol.control.graphs import FormationGraph
from protocol.control.law import ControlGains, stacked_command, stacked_estimator_step

if TYPE_CHECKING:
    from protocol.control.scenario import Scenario

__all__ = [
    "STABILITY_TOL",
    "StabilityReport",
    "UnstableGainsError",
    "check_gains",
    "check_scenario",
    "closed_loop_jacobian",
    "numerical_jacobian",
]

# |λ| may exceed 1 by rounding only: the rigid-motion modes are exactly 1 in exact arithmetic.
STABILITY_TOL: Final[float] = 1e-9
# Two translations and one rotation of the plane.
RIGID_MODES: Final[int] = 3


class UnstableGainsError(ValueError):
    """Gains for which the discretised closed loop is not (locally) stable."""


@dataclass(frozen=True)
class StabilityReport:
    """Spectrum of the linearised discrete closed loop."""

    spectral_radius: float
    eigenvalues: npt.NDArray[np.complex128]
    unit_modes: int

    @property
    def marginal_modes(self) -> int:
        """Unit-modulus modes beyond the 3 rigid motions: a continuum of estimator equilibria."""
        return max(self.unit_modes - RIGID_MODES, 0)

    @property
    def slowest_decaying(self) -> float:
        """Largest |λ| among modes that decay (excludes the |λ| = 1 rigid/marginal modes)."""
        mags = np.abs(self.eigenvalues)
        decaying = mags[mags < 1.0 - 1e-7]
        return float(decaying.max()) if decaying.size else 0.0


def closed_loop_jacobian(
    graph: FormationGraph,
    gains: ControlGains,
    *,
    estimator: bool = True,
    positions: npt.NDArray[np.float64] | None = None,
    d_tail: Sequence[float] | None = None,
    d_head: Sequence[float] | None = None,
    xi: Sequence[float] | None = None,
) -> npt.NDArray[np.float64]:
    """∂F/∂x of the discrete map, analytically (defaults: target shape, d* at both ends, ξ = 0)."""
    n, m = graph.n_agents, graph.n_edges
    p = graph.positions if positions is None else np.asarray(positions, dtype=float)
    dt = np.asarray(graph.desired_distances if d_tail is None else d_tail, dtype=float)
    dh = np.asarray(graph.desired_distances if d_head is None else d_head, dtype=float)
    x = np.zeros(m) if xi is None or not estimator else np.asarray(xi, dtype=float)
    c1, c2, kappa, ts = gains.c1, gains.c2, gains.kappa, gains.ts
    dim = 2 * n + (m if estimator else 0)
    f = np.zeros((dim, dim))  # ∂(continuous vector field)/∂x
    for k, edge in enumerate(graph.edges):
        t, h = 2 * edge.tail, 2 * edge.head
        z = p[edge.tail] - p[edge.head]
        norm = float(np.linalg.norm(z))
        unit = z / norm
        outer = np.outer(unit, unit)
        proj = (np.eye(2) - outer) / norm  # ∂(z/‖z‖)/∂z
        # Tail: u_t += −c1 ẑ e^tail + c2 ẑ ξ_k;  head: u_h += +c1 ẑ e^head.  ∂z/∂p_t = I = −∂z/∂p_h.
        a_tail = -c1 * (outer + (norm - dt[k]) * proj) + c2 * x[k] * proj
        a_head = c1 * (outer + (norm - dh[k]) * proj)
        f[t : t + 2, t : t + 2] += a_tail
        f[t : t + 2, h : h + 2] -= a_tail
        f[h : h + 2, t : t + 2] += a_head
        f[h : h + 2, h : h + 2] -= a_head
        if estimator:
            s = 2 * n + k
            f[t : t + 2, s] += c2 * unit
            f[s, t : t + 2] += kappa * unit
            f[s, h : h + 2] -= kappa * unit
            f[s, s] -= kappa
    return np.eye(dim) + ts * f


def numerical_jacobian(
    graph: FormationGraph,
    gains: ControlGains,
    *,
    estimator: bool = True,
    positions: npt.NDArray[np.float64] | None = None,
    d_tail: Sequence[float] | None = None,
    d_head: Sequence[float] | None = None,
    xi: Sequence[float] | None = None,
    step: float = 1e-6,
) -> npt.NDArray[np.float64]:
    """Central finite differences of the stacked discrete map (cross-check of the analytic one)."""
    n, m = graph.n_agents, graph.n_edges
    p0 = graph.positions if positions is None else np.asarray(positions, dtype=float)
    dt = np.asarray(graph.desired_distances if d_tail is None else d_tail, dtype=float)
    dh = np.asarray(graph.desired_distances if d_head is None else d_head, dtype=float)
    x0 = np.concatenate(
        [p0.reshape(-1), np.zeros(m) if xi is None else np.asarray(xi, dtype=float)]
        if estimator
        else [p0.reshape(-1)]
    )

    def f_map(x: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        p = x[: 2 * n].reshape(n, 2)
        mu_hat = x[2 * n :] if estimator else np.zeros(m)
        p_next = p + gains.ts * stacked_command(graph, p, dt, dh, mu_hat, gains)
        if not estimator:
            return p_next.reshape(-1)
        return np.concatenate(
            [p_next.reshape(-1), stacked_estimator_step(graph, p, dt, mu_hat, gains)]
        )

    jac = np.zeros((x0.size, x0.size))
    for j in range(x0.size):
        dx = np.zeros(x0.size)
        dx[j] = step
        jac[:, j] = (f_map(x0 + dx) - f_map(x0 - dx)) / (2 * step)
    return jac


def _fmt(x: float) -> str:
    """Compact number for messages."""
    return f"{x:g}"


def check_gains(
    graph: FormationGraph, gains: ControlGains, *, estimator: bool = True
) -> StabilityReport:
    """Spectrum at the target shape; UnstableGainsError if Ts·κ ≥ 2 or any |λ| > 1 + 1e-9."""
    desc = (
        f"c1={_fmt(gains.c1)}, c2={_fmt(gains.c2)}, kappa={_fmt(gains.kappa)}, Ts={_fmt(gains.ts)}"
    )
    if estimator and gains.ts * gains.kappa >= 2.0:
        raise UnstableGainsError(
            f"estimator is unstable: Ts*kappa = {gains.ts * gains.kappa:g} >= 2 ({desc});"
            " its own pole 1 - Ts*kappa lies outside the unit circle"
        )
    eig = np.asarray(
        np.linalg.eigvals(closed_loop_jacobian(graph, gains, estimator=estimator)), np.complex128
    )
    radius = float(np.max(np.abs(eig)))
    unit = int(np.sum(np.abs(np.abs(eig) - 1.0) <= 1e-7))
    if radius > 1.0 + STABILITY_TOL:
        raise UnstableGainsError(f"closed loop unstable: spectral radius {radius:.6f} > 1 ({desc})")
    return StabilityReport(radius, eig, unit)


def check_scenario(scenario: Scenario) -> StabilityReport:
    """check_gains for a scenario's graph, gains and estimator setting."""
    return check_gains(scenario.graph, scenario.gains, estimator=scenario.estimator)

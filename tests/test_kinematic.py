"""Kinematic world: body-frame integration and measurements."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protocol.control.graphs import get_graph
from protocol.control.law import rotation
from sim.kinematic import KinematicWorld, MeasurementNoise


def _world(noise: MeasurementNoise | None = None, seed: int = 0) -> KinematicWorld:
    """Triangle at its target shape with three different body frames."""
    g = get_graph("triangle")
    return KinematicWorld(g, g.positions, [0.3, -2.0, 2.9], 0.1, noise=noise, seed=seed)


def test_integration_in_body_frame() -> None:
    """p(t+1) = p(t) + Ts·R(θ_i)·u_i exactly."""
    w = _world()
    p0 = w.positions()
    u = [np.array([1.0, 0.0]), np.array([0.0, 2.0]), np.array([-0.5, 0.5])]
    w.apply(u)
    expected = np.array(
        [p0[i] + 0.1 * rotation(th) @ u[i] for i, th in enumerate(w.orientations())]
    )
    np.testing.assert_allclose(w.positions(), expected, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(w.orientations(), [0.3, -2.0, 2.9])


def test_measurements_are_exact_in_body_frames() -> None:
    """r_ij = R(θ_i)ᵀ (p_j − p_i); the range is frame independent."""
    w = _world()
    p, th = w.positions(), w.orientations()
    for m in w.measure():
        i = m.agent
        assert set(m.relative) == set(w.graph.neighbours(i))
        for j, r in m.relative.items():
            np.testing.assert_allclose(r, rotation(th[i]).T @ (p[j] - p[i]), rtol=0, atol=1e-15)
            assert np.linalg.norm(r) == pytest.approx(0.8, abs=1e-12)


def test_range_bias_along_line_of_sight() -> None:
    """A bias b lengthens every biased range by b and keeps the bearing."""
    w = _world(MeasurementNoise(range_bias=0.05, biased_agents=(0,)))
    clean = _world().measure()
    for m, c in zip(w.measure(), clean, strict=True):
        for j, r in m.relative.items():
            expect = 0.85 if m.agent == 0 else 0.8
            assert np.linalg.norm(r) == pytest.approx(expect, abs=1e-12)
            assert math.atan2(r[1], r[0]) == pytest.approx(math.atan2(c.r(j)[1], c.r(j)[0]))


def test_noise_is_seeded() -> None:
    """Same seed, same noisy measurements; other seed, others; σ roughly as configured."""
    a = [m.r(j) for m in _world(MeasurementNoise(sigma=0.01), 4).measure() for j in m.relative]
    b = [m.r(j) for m in _world(MeasurementNoise(sigma=0.01), 4).measure() for j in m.relative]
    c = [m.r(j) for m in _world(MeasurementNoise(sigma=0.01), 5).measure() for j in m.relative]
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    w = _world(MeasurementNoise(sigma=0.01), 6)
    clean = np.array([m.r(j) for m in _world().measure() for j in m.relative])
    dev = np.concatenate(
        [np.array([m.r(j) for m in w.measure() for j in m.relative]) - clean for _ in range(200)]
    )
    assert dev.std() == pytest.approx(0.01, rel=0.1)


def test_noise_validation_and_command_count() -> None:
    """Negative σ refused; one command per agent required."""
    with pytest.raises(ValueError, match="sigma"):
        MeasurementNoise(sigma=-1.0)
    with pytest.raises(ValueError, match="expected 3 commands"):
        _world().apply([np.zeros(2)])

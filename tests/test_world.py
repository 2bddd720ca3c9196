"""pymunk world and LIDAR: velocity tracking, frames, contacts, neighbour fixes."""

from __future__ import annotations

import math

import numpy as np
import pymunk
import pytest

from protocol.control.graphs import Edge, FormationGraph, get_graph
from protocol.control.law import rotation
from sim import lidar as lidar_module
from sim.lidar import Lidar, LidarConfig, fit_circle_centre
from sim.world import COLLISION_SLOP, PymunkConfig, PymunkWorld

THETA = (0.4, -1.3, 2.2)


def _world(lidar: LidarConfig | None = None, seed: int = 0) -> PymunkWorld:
    """Paper triangle at its target shape."""
    g = get_graph("triangle")
    return PymunkWorld(g, g.positions, THETA, 0.1, lidar=lidar, seed=seed)


def test_space_and_joint_setup() -> None:
    """Slop 1e-3 m; pivot and gear joints with max_bias 0 and finite max_force."""
    w = _world()
    assert w.space.collision_slop == pytest.approx(COLLISION_SLOP)
    joints = w.space.constraints
    assert {type(j) for j in joints} == {pymunk.PivotJoint, pymunk.GearJoint}
    assert len(joints) == 6
    for j in joints:
        assert j.max_bias == 0.0 and math.isfinite(j.max_force) and j.max_force > 0
    assert all(c.body_type == pymunk.Body.KINEMATIC for c in w.controls)


def test_velocity_tracking_in_body_frame() -> None:
    """After one Ts the displacement is Ts·R(θ)·u within 1 mm; headings are kept."""
    w = _world()
    p0 = w.positions()
    u = [np.array([0.1, 0.0]), np.array([0.0, -0.1]), np.array([0.05, 0.05])]
    for _ in range(5):
        w.apply(u)
    expected = np.array([p0[i] + 0.5 * rotation(THETA[i]) @ u[i] for i in range(3)])
    np.testing.assert_allclose(w.positions(), expected, rtol=0, atol=1e-3)
    np.testing.assert_allclose(w.orientations(), THETA, rtol=0, atol=1e-9)
    assert w.max_speed_error(u) < 1e-9


def test_lidar_fixes_match_truth_without_noise() -> None:
    """Circle-fit centres equal the true body-frame relative positions to 1e-9 m."""
    w = _world()
    p, th = w.positions(), w.orientations()
    for m in w.measure():
        i = m.agent
        for j, r in m.relative.items():
            truth = rotation(th[i]).T @ (p[j] - p[i])
            np.testing.assert_allclose(r, truth, rtol=0, atol=1e-9)


def test_lidar_noise_is_seeded_and_bounded() -> None:
    """σ = 1 cm per ray: fixes reproducible under a seed and within a few mm of the truth."""
    cfg = LidarConfig(sigma=0.01)
    a = [m.r(j) for m in _world(cfg, 3).measure() for j in m.relative]
    b = [m.r(j) for m in _world(cfg, 3).measure() for j in m.relative]
    c = [m.r(j) for m in _world(cfg, 4).measure() for j in m.relative]
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    clean = [m.r(j) for m in _world().measure() for j in m.relative]
    err = np.linalg.norm(np.subtract(a, clean), axis=1)
    assert err.max() < 0.02


def _two_discs() -> tuple[pymunk.Space, pymunk.Body, pymunk.Circle, pymunk.Body]:
    """The sensor's disc (group 1) at the origin and one of the same radius 1 m ahead."""
    space = pymunk.Space()
    me = pymunk.Body(1, 1)
    mine = pymunk.Circle(me, 0.15)
    mine.filter = pymunk.ShapeFilter(group=1)
    other = pymunk.Body(1, 1)
    other.position = (1.0, 0.0)
    theirs = pymunk.Circle(other, 0.15)
    theirs.filter = pymunk.ShapeFilter(group=2)
    space.add(me, mine, other, theirs)
    return space, me, mine, other


def _random_discs(
    rng: np.random.Generator, offset: tuple[float, float]
) -> tuple[pymunk.Space, list[pymunk.Body]]:
    """12 discs of random size and pose, some overlapping, some beyond range, every third
    one off its body's centre by ``offset``; each in a shape-filter group of its own."""
    space = pymunk.Space()
    bodies = []
    for k in range(12):
        b = pymunk.Body(1, 1)
        b.position = tuple(rng.uniform(-4.0, 4.0, size=2))
        b.angle = float(rng.uniform(-math.pi, math.pi))
        c = pymunk.Circle(b, float(rng.uniform(0.05, 0.4)), offset=(0.0, 0.0) if k % 3 else offset)
        c.filter = pymunk.ShapeFilter(group=k + 1)
        space.add(b, c)
        bodies.append(b)
    return space, bodies


def test_lidar_scan_hits_and_ranges() -> None:
    """A single disc 1 m ahead: hits cluster around bearing 0 at range ≥ 0.85 m."""
    space, me, mine, other = _two_discs()
    lidar = Lidar(LidarConfig(n_rays=720))
    scan = lidar.scan(space, me, mine.filter, lambda b: 1 if b is other else -1)
    hit = scan.hit == 1
    # The disc subtends 2·asin(0.15) = 17.25°: rays at 0, ±0.5°, …, ±8.5° hit it.
    assert int(hit.sum()) == 35
    assert np.nanmin(scan.ranges) == pytest.approx(0.85, abs=1e-12)
    fix = Lidar.locate(scan, 0.15, [1])[1]
    assert fix.range == pytest.approx(1.0, abs=1e-9) and fix.bearing == pytest.approx(0, abs=1e-9)


def _assert_culled_scan_is_the_full_one(
    space: pymunk.Space,
    me: pymunk.Body,
    me_filter: pymunk.ShapeFilter,
    cfg: LidarConfig,
    seed: int,
    ids: dict[pymunk.Body, int],
) -> None:
    """Culled and all-rays scans of one robot, with the same noise draws, agree exactly."""
    scans = []
    for cull in (True, False):
        lidar = Lidar(cfg, seed=seed)  # the same noise draws for both
        scans.append(lidar.scan(space, me, me_filter, lambda b: ids.get(b, -1), cull=cull))
    np.testing.assert_array_equal(scans[0].ranges, scans[1].ranges)
    np.testing.assert_array_equal(scans[0].hit, scans[1].hit)


@pytest.mark.parametrize("seed", range(6))
def test_culled_scan_equals_casting_every_ray(seed: int) -> None:
    """Rays cast only toward shapes in range give the very scan of casting all of them."""
    space, bodies = _random_discs(np.random.default_rng(seed), offset=(0.1, 0.0))
    # Other shapes take the bounding-box cone: a wall and a box.
    static = space.static_body
    space.add(pymunk.Segment(static, (-3.0, 2.5), (3.0, 2.9), 0.05))
    box = pymunk.Body(body_type=pymunk.Body.STATIC)
    box.position = (2.0, -2.0)
    space.add(box, pymunk.Poly.create_box(box, (0.6, 0.3)))
    ids = {b: i for i, b in enumerate(bodies)}
    cfg = LidarConfig(n_rays=360, max_range=3.0, sigma=0.01 if seed % 2 else 0.0)
    for me in bodies:
        me_filter = next(iter(me.shapes)).filter
        _assert_culled_scan_is_the_full_one(space, me, me_filter, cfg, seed, ids)


@pytest.mark.parametrize("seed", range(8))
def test_disc_scan_equals_pymunks_own_casts_bit_for_bit(seed: int) -> None:
    """With only discs in range the scan is computed for all rays at once; it must be the very
    scan of casting every ray through pymunk (same ranges to the last bit, same hits)."""
    space, bodies = _random_discs(np.random.default_rng(100 + seed), offset=(0.1, -0.05))
    ids = {b: i for i, b in enumerate(bodies) if i != 5}  # body 5 is no robot: never a hit
    cfg = LidarConfig(n_rays=360, max_range=3.0, min_range=0.1, sigma=0.01 if seed % 2 else 0.0)
    analytic = 0
    for me in bodies:
        me_filter = next(iter(me.shapes)).filter
        found = space.point_query(me.position, cfg.max_range, me_filter)
        analytic += lidar_module._discs(found, me.position) is not None
        _assert_culled_scan_is_the_full_one(space, me, me_filter, cfg, seed, ids)
    assert analytic >= 6  # most robots took the all-rays-at-once path


def test_disc_scan_steps_aside_for_other_shapes_and_overlaps() -> None:
    """A wall in range, or a disc over the sensor, sends the scan back to per-ray casts."""
    space, me, mine, _ = _two_discs()
    found = space.point_query(me.position, 5.0, mine.filter)
    assert lidar_module._discs(found, me.position) is not None
    space.add(pymunk.Segment(space.static_body, (-1.0, 1.0), (1.0, 1.0), 0.02))
    found = space.point_query(me.position, 5.0, mine.filter)
    assert lidar_module._discs(found, me.position) is None
    over = pymunk.Body(1, 1)
    over.position = (0.05, 0.0)
    disc = pymunk.Circle(over, 0.2)
    disc.filter = pymunk.ShapeFilter(group=3)
    space2 = pymunk.Space()
    space2.add(over, disc)
    found = space2.point_query((0.0, 0.0), 5.0, mine.filter)
    assert found
    assert lidar_module._discs(found, pymunk.Vec2d(0.0, 0.0)) is None


def test_fit_circle_centre_matches_least_squares() -> None:
    """The 2×2 normal-equation steps reach lstsq's fit to rounding, on noisy hits too."""

    def lstsq_fit(pts: np.ndarray, radius: float) -> np.ndarray:
        mean = pts.mean(axis=0)
        c = mean + radius * mean / float(np.linalg.norm(mean))
        for _ in range(20):
            diff = pts - c
            dist = np.linalg.norm(diff, axis=1)
            step, *_ = np.linalg.lstsq(-diff / dist[:, None], -(dist - radius), rcond=None)
            c = c + step
        return c

    rng = np.random.default_rng(3)
    for _ in range(50):
        centre = rng.uniform(0.5, 3.0) * np.array([1.0, rng.uniform(-1, 1)])
        radius = 0.15
        toward = math.atan2(-centre[1], -centre[0])
        ang = toward + rng.uniform(-1.2, 1.2, size=int(rng.integers(2, 30)))
        pts = centre + radius * np.column_stack((np.cos(ang), np.sin(ang)))
        pts += rng.normal(0.0, 0.003, size=pts.shape)
        np.testing.assert_allclose(
            fit_circle_centre(pts, radius), lstsq_fit(pts, radius), rtol=0, atol=1e-12
        )


def test_fit_circle_centre() -> None:
    """Known-radius fit recovers the centre from a short visible arc."""
    centre, radius = np.array([0.6, -0.5]), 0.15
    toward = math.atan2(-centre[1], -centre[0])
    ang = toward + np.linspace(-0.8, 0.8, 9)
    pts = centre + radius * np.column_stack((np.cos(ang), np.sin(ang)))
    np.testing.assert_allclose(fit_circle_centre(pts, radius), centre, rtol=0, atol=1e-12)


def test_occluded_neighbour_keeps_last_fix() -> None:
    """A robot moving into the line of sight hides the neighbour; the last fix is held."""
    g = FormationGraph(3, (Edge(0, 1), Edge(1, 2), Edge(2, 0)), ((0, 0), (1.0, 0), (0.5, 0.6)))
    w = PymunkWorld(g, g.positions, (0.0, 0.0, 0.0), 0.1, config=PymunkConfig())
    first = w.measure()
    # Agent 3 drops onto the 1-2 line: agents 1 and 2 cannot see each other any more.
    w.robots[2].position = (0.5, 0.0)
    w.space.reindex_shapes_for_body(w.robots[2])
    again = w.measure()
    assert w.lidar_misses == 2
    np.testing.assert_array_equal(again[0].r(1), first[0].r(1))


def test_robots_collide_instead_of_overlapping() -> None:
    """Two robots driven into each other stop at ≈ 2r apart (contacts are real)."""
    g = FormationGraph(2, (Edge(0, 1),), ((0, 0), (1.0, 0)))
    w = PymunkWorld(g, g.positions, (0.0, 0.0), 0.1)
    for _ in range(30):
        w.apply([np.array([0.3, 0.0]), np.array([-0.3, 0.0])])
    gap = float(np.linalg.norm(w.positions()[0] - w.positions()[1]))
    assert 0.3 - 5e-3 <= gap <= 0.3 + 5e-3


def test_config_validation() -> None:
    """Non-physical parameters refused."""
    with pytest.raises(ValueError, match="radius"):
        PymunkConfig(radius=0.0)
    with pytest.raises(ValueError, match="at least 3 rays"):
        LidarConfig(n_rays=2)

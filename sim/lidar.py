"""Ray-cast LIDAR for the pymunk world: neighbour range and bearing in the robot's own frame.

Each scan casts ``n_rays`` rays from the robot's centre (its own disc is excluded through its
shape-filter group), at body-frame bearings 2πj/n. Hits are clustered by the body they struck
(identifying robots by body is a simulation shortcut a real robot would replace by tracking),
each cluster's hit points are fitted with a circle of the known robot radius, and the fitted
centre is the neighbour's position in the scanning robot's frame.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt
import pymunk

__all__ = ["Lidar", "LidarConfig", "LidarScan", "NeighbourFix", "fit_circle_centre"]

# Gauss–Newton iterations of the known-radius circle fit (converges in 3–5 from the guess).
FIT_ITERATIONS: Final[int] = 20
FIT_TOL: Final[float] = 1e-13


@dataclass(frozen=True, slots=True)
class LidarConfig:
    """Rays per scan, usable range (m), Gaussian range noise σ (m) and range bias (m)."""

    n_rays: int = 360
    max_range: float = 5.0
    min_range: float = 0.0
    sigma: float = 0.0
    bias: float = 0.0

    def __post_init__(self) -> None:
        """Sanity of the sensor parameters."""
        if self.n_rays < 3:
            raise ValueError(f"a LIDAR needs at least 3 rays, got {self.n_rays}")
        if not (0.0 <= self.min_range < self.max_range and math.isfinite(self.max_range)):
            raise ValueError(
                f"need 0 <= min_range < max_range, got {self.min_range}, {self.max_range}"
            )
        if not (math.isfinite(self.sigma) and self.sigma >= 0 and math.isfinite(self.bias)):
            raise ValueError(
                f"need finite sigma >= 0 and finite bias, got {self.sigma}, {self.bias}"
            )


@dataclass(frozen=True, slots=True)
class LidarScan:
    """One scan: body-frame bearings, ranges (NaN: no return) and the robot hit (−1: none)."""

    bearings: npt.NDArray[np.float64]
    ranges: npt.NDArray[np.float64]
    hit: npt.NDArray[np.int64]


@dataclass(frozen=True, slots=True)
class NeighbourFix:
    """A neighbour's centre as seen by the scanning robot: range, bearing (body frame), #hits."""

    range: float
    bearing: float
    hits: int

    @property
    def relative_position(self) -> npt.NDArray[np.float64]:
        """r_ij in the scanning robot's body frame."""
        return np.array([self.range * math.cos(self.bearing), self.range * math.sin(self.bearing)])


def fit_circle_centre(points: npt.NDArray[np.float64], radius: float) -> npt.NDArray[np.float64]:
    """Centre of a circle of known radius through points seen from the origin (least squares)."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    mean = pts.mean(axis=0)
    # The visible arc faces the sensor, so the centre lies one radius beyond it.
    c = mean + radius * mean / float(np.linalg.norm(mean))
    if len(pts) < 2:
        return c
    for _ in range(FIT_ITERATIONS):
        diff = pts - c
        dist = np.hypot(diff[:, 0], diff[:, 1])
        resid = dist - radius
        jx, jy = -diff[:, 0] / dist, -diff[:, 1] / dist
        # Gauss–Newton step from the 2×2 normal equations (hits span a visible arc, so JᵀJ is
        # well conditioned; lstsq where it is not): a tenth of lstsq's cost per iteration.
        a, b, d = float(jx @ jx), float(jx @ jy), float(jy @ jy)
        gx, gy = float(jx @ resid), float(jy @ resid)
        det = a * d - b * b
        if det > 1e-12 * max(a * d, 1e-300):
            step = np.array([(b * gy - d * gx) / det, (b * gx - a * gy) / det])
        else:
            step, *_ = np.linalg.lstsq(np.column_stack((jx, jy)), -resid, rcond=None)
        c = c + step
        if math.hypot(float(step[0]), float(step[1])) < FIT_TOL:
            break
    return c


class Lidar:
    """Seeded LIDAR model shared by all robots of a world."""

    def __init__(self, config: LidarConfig | None = None, *, seed: int = 0) -> None:
        """Precompute the body-frame bearings; seed the range-noise generator."""
        self.config = config or LidarConfig()
        self.bearings = 2.0 * np.pi * np.arange(self.config.n_rays) / self.config.n_rays
        self._rng = np.random.default_rng([seed, 0x11DA])

    def scan(
        self,
        space: pymunk.Space,
        body: pymunk.Body,
        shape_filter: pymunk.ShapeFilter,
        identify: Callable[[pymunk.Body], int],
        *,
        cull: bool = True,
    ) -> LidarScan:
        """Cast every ray from ``body``'s centre; ``identify`` maps a hit body to a robot index.

        With ``cull`` (the default) rays are cast only where a shape within range can be: a ray
        outside every such shape's angular sector finds nothing, so the scan is the same as
        casting all of them (tests/test_world.py compares both), at a fraction of the cost —
        ten robots' scans took 44 ms of every 100 ms step before.
        """
        cfg = self.config
        origin = body.position
        heading = body.angle
        ranges = np.full(cfg.n_rays, np.nan)
        hit = np.full(cfg.n_rays, -1, dtype=np.int64)
        # Draw noise for every ray so the random stream does not depend on what was hit.
        noise = self._rng.normal(0.0, cfg.sigma, size=cfg.n_rays) if cfg.sigma else None
        if cull:
            rays = np.flatnonzero(self._may_hit(space, origin, heading, shape_filter)).tolist()
        else:
            rays = range(cfg.n_rays)
        for j in rays:
            beta = self.bearings[j]
            world = heading + beta
            end = (
                origin[0] + cfg.max_range * math.cos(world),
                origin[1] + cfg.max_range * math.sin(world),
            )
            info = space.segment_query_first((origin[0], origin[1]), end, 0.0, shape_filter)
            if info is None or info.shape is None:
                continue
            rng = math.hypot(info.point[0] - origin[0], info.point[1] - origin[1]) + cfg.bias
            if noise is not None:
                rng += float(noise[j])
            if not cfg.min_range <= rng <= cfg.max_range:
                continue
            who = identify(info.shape.body)
            if who < 0:
                continue
            ranges[j] = rng
            hit[j] = who
        return LidarScan(self.bearings, ranges, hit)

    def _may_hit(
        self,
        space: pymunk.Space,
        origin: pymunk.Vec2d,
        heading: float,
        shape_filter: pymunk.ShapeFilter,
    ) -> npt.NDArray[np.bool_]:
        """Rays whose direction lies in the angular sector of some shape within range."""
        n = self.config.n_rays
        found = space.point_query(origin, self.config.max_range, shape_filter)
        mask = np.zeros(n, dtype=bool)
        if not found:
            return mask
        angles = heading + self.bearings
        for info in found:
            sector = _sector(info.shape, origin)
            if sector is None:
                return np.ones(n, dtype=bool)  # the origin touches it: any ray may hit
            centre, half = sector
            off = np.abs((angles - centre + math.pi) % (2.0 * math.pi) - math.pi)
            mask |= off <= half
        return mask

    @staticmethod
    def locate(scan: LidarScan, radius: float, targets: Iterable[int]) -> dict[int, NeighbourFix]:
        """Fit each target robot's centre from its cluster of hits (targets not hit are absent)."""
        out: dict[int, NeighbourFix] = {}
        for t in targets:
            mask = scan.hit == t
            if not np.any(mask):
                continue
            r = scan.ranges[mask]
            b = scan.bearings[mask]
            pts = np.column_stack((r * np.cos(b), r * np.sin(b)))
            c = fit_circle_centre(pts, radius)
            out[t] = NeighbourFix(
                float(np.hypot(c[0], c[1])), float(math.atan2(c[1], c[0])), int(mask.sum())
            )
        return out


#: widening of every sector (radians): far more than float rounding, far less than a ray step
SECTOR_MARGIN: Final[float] = 1e-6


def _sector(shape: pymunk.Shape, origin: pymunk.Vec2d) -> tuple[float, float] | None:
    """(direction, half-width) of a cone from ``origin`` that contains the shape; None if the
    origin lies on or in it (or too close to tell)."""
    if isinstance(shape, pymunk.Circle):
        centre = shape.body.local_to_world(shape.offset)
        dx, dy = centre[0] - origin[0], centre[1] - origin[1]
        d = math.hypot(dx, dy)
        r = shape.radius
        if d <= r * (1.0 + 1e-9) + 1e-12:
            return None
        return math.atan2(dy, dx), math.asin(r / d) + SECTOR_MARGIN
    # Any other shape: the cone of its bounding box's corners (the box is convex).
    bb = shape.bb
    pad = 1e-9
    inside_x = bb.left - pad <= origin[0] <= bb.right + pad
    if inside_x and bb.bottom - pad <= origin[1] <= bb.top + pad:
        return None
    corners = [(bb.left, bb.bottom), (bb.left, bb.top), (bb.right, bb.bottom), (bb.right, bb.top)]
    cx, cy = (bb.left + bb.right) / 2 - origin[0], (bb.bottom + bb.top) / 2 - origin[1]
    mid = math.atan2(cy, cx)
    offs = [
        (math.atan2(y - origin[1], x - origin[0]) - mid + math.pi) % (2 * math.pi) - math.pi
        for x, y in corners
    ]
    return mid, max(abs(o) for o in offs) + SECTOR_MARGIN

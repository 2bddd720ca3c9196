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
    xs, ys = pts[:, 0].tolist(), pts[:, 1].tolist()
    n = len(xs)
    mx, my = math.fsum(xs) / n, math.fsum(ys) / n
    # The visible arc faces the sensor, so the centre lies one radius beyond it.
    norm = math.hypot(mx, my)
    cx, cy = mx + radius * mx / norm, my + radius * my / norm
    if n < 2:
        return np.array([cx, cy])
    for _ in range(FIT_ITERATIONS):
        # Gauss–Newton step from the 2×2 normal equations, in plain floats: a cluster holds
        # tens of hits, where numpy's per-call cost was most of the fit (≈ 3× slower).
        a = b = d = gx = gy = 0.0
        for x, y in zip(xs, ys, strict=True):
            dx, dy = x - cx, y - cy
            dist = math.hypot(dx, dy)
            resid = dist - radius
            jx, jy = -dx / dist, -dy / dist
            a += jx * jx
            b += jx * jy
            d += jy * jy
            gx += jx * resid
            gy += jy * resid
        det = a * d - b * b
        if det > 1e-12 * max(a * d, 1e-300):
            sx, sy = (b * gy - d * gx) / det, (b * gx - a * gy) / det
        else:  # hits on a line through the centre: lstsq's minimum-norm step
            diff = pts - (cx, cy)
            dist_v = np.hypot(diff[:, 0], diff[:, 1])
            jac = np.column_stack((-diff[:, 0] / dist_v, -diff[:, 1] / dist_v))
            step, *_ = np.linalg.lstsq(jac, -(dist_v - radius), rcond=None)
            sx, sy = float(step[0]), float(step[1])
        cx, cy = cx + sx, cy + sy
        if math.hypot(sx, sy) < FIT_TOL:
            break
    return np.array([cx, cy])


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
        ten robots' scans took 44 ms of every 100 ms step before. When every shape in range is
        a disc (robots are), the rays are intersected with them all at once (``_cast_discs``).
        """
        cfg = self.config
        origin = body.position
        heading = body.angle
        ranges = np.full(cfg.n_rays, np.nan)
        hit = np.full(cfg.n_rays, -1, dtype=np.int64)
        # Draw noise for every ray so the random stream does not depend on what was hit.
        noise = self._rng.normal(0.0, cfg.sigma, size=cfg.n_rays) if cfg.sigma else None
        if cull:
            found = space.point_query(origin, cfg.max_range, shape_filter)
            rays = np.flatnonzero(self._may_hit(found, origin, heading)).tolist()
            discs = _discs(found, origin)
            if discs is not None:
                self._cast_discs(discs, rays, origin, heading, identify, noise, ranges, hit)
                return LidarScan(self.bearings, ranges, hit)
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

    def _cast_discs(
        self,
        discs: list[tuple[float, float, float, pymunk.Shape]],
        rays: list[int],
        origin: pymunk.Vec2d,
        heading: float,
        identify: Callable[[pymunk.Body], int],
        noise: npt.NDArray[np.float64] | None,
        ranges: npt.NDArray[np.float64],
        hit: npt.NDArray[np.int64],
    ) -> None:
        """Every ray at once against discs only: Chipmunk's own circle–segment test, in numpy.

        The same floating-point operations in the same order as ``cpCircleShape``'s segment
        query (and the nearest hit, as ``segment_query_first`` keeps it), so the ranges are
        those of casting each ray through pymunk (tests/test_world.py compares them bit for
        bit) at a tenth of the cost: pymunk's per-ray Python wrapper was most of a scan.
        """
        cfg = self.config
        if not rays or not discs:
            return
        ox, oy = float(origin[0]), float(origin[1])
        worlds = [heading + self.bearings[j] for j in rays]
        # Ray ends exactly as the per-ray cast computes them (math.cos, not numpy's).
        bx = np.array([ox + cfg.max_range * math.cos(w) for w in worlds])
        by = np.array([oy + cfg.max_range * math.sin(w) for w in worlds])
        # (disc, ray) arrays: one pass of numpy calls for all discs.
        cx = np.array([d[0] for d in discs])[:, None]
        cy = np.array([d[1] for d in discs])[:, None]
        r = np.array([d[2] for d in discs])[:, None]
        dax, day = ox - cx, oy - cy
        dbx, dby = bx[None, :] - cx, by[None, :] - cy
        aa = dax * dax + day * day
        ab = dax * dbx + day * dby
        bb = dbx * dbx + dby * dby
        qa = aa - 2.0 * ab + bb
        qb = ab - aa
        det = qb * qb - qa * (aa - r * r)
        ok = det >= 0.0
        t_all = np.full(det.shape, np.inf)
        t_all[ok] = (-qb[ok] - np.sqrt(det[ok])) / qa[ok]
        t_all[~((t_all >= 0.0) & (t_all <= 1.0))] = np.inf
        who = np.argmin(t_all, axis=0)  # the nearest disc (the first on a tie, as a cast keeps)
        best = t_all[who, np.arange(len(rays))]
        who[~np.isfinite(best)] = -1
        idx = np.flatnonzero(who >= 0)
        if idx.size == 0:
            return
        t = best[idx]
        px = ox * (1.0 - t) + bx[idx] * t  # cpvlerp(a, b, t)
        py = oy * (1.0 - t) + by[idx] * t
        # math.hypot, as the per-ray cast uses: numpy's hypot differs in the last bit at times.
        pts = zip(px.tolist(), py.tolist(), strict=True)
        rng = np.array([math.hypot(x - ox, y - oy) for x, y in pts])
        rng += cfg.bias
        sel = np.asarray(rays, dtype=np.int64)[idx]
        if noise is not None:
            rng += noise[sel]
        robot = np.array([identify(d[3].body) for d in discs], dtype=np.int64)[who[idx]]
        keep = (cfg.min_range <= rng) & (rng <= cfg.max_range) & (robot >= 0)
        ranges[sel[keep]] = rng[keep]
        hit[sel[keep]] = robot[keep]

    def _may_hit(
        self,
        found: list[pymunk.PointQueryInfo],
        origin: pymunk.Vec2d,
        heading: float,
    ) -> npt.NDArray[np.bool_]:
        """Rays whose direction lies in the angular sector of some shape within range."""
        n = self.config.n_rays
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


def _discs(
    found: list[pymunk.PointQueryInfo], origin: pymunk.Vec2d
) -> list[tuple[float, float, float, pymunk.Shape]] | None:
    """(centre x, centre y, radius, shape) of every shape in range if all are solid discs
    that do not contain the origin; None (cast ray by ray) otherwise."""
    out = []
    for info in found:
        shape = info.shape
        if not isinstance(shape, pymunk.Circle) or shape.sensor:
            return None
        centre = shape.body.local_to_world(shape.offset)
        cx, cy = float(centre[0]), float(centre[1])
        r = float(shape.radius)
        if math.hypot(cx - origin[0], cy - origin[1]) <= r * (1.0 + 1e-9) + 1e-12:
            return None
        out.append((cx, cy, r, shape))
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

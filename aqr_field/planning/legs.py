"""Clearance along legs: every straight leg between two waypoints kept clear of every canopy.

A canopy is a vertical cylinder (stem, canopy radius ``r``, top ``T``), as the orbit
planner sees it. A point is clear of a canopy by ``max(z - T, d - r)``: its height above
the top, or its horizontal distance ``d`` to the canopy's edge, whichever is larger (a
point above the top is clear however close it is horizontally; one beside the canopy is
clear however low). A leg's clearance is the least over its points and every canopy
(found exactly: along a straight leg it is a convex function), and a leg is accepted
when that is at least ``min_clearance_m``.

``clear_path`` turns one wanted leg into legs that are clear: the straight leg if it
is; around an orbit's centre on its circle (more waypoints, shorter chords) if both ends
are on one orbit; else up (no higher than the canopies under it need, at most the
transit altitude), across and down; every leg it returns is checked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "Canopies", "clear_path", "leg_clearance_m", "leg_is_clear", "point_clearance_m",
]

STEP_M = 0.02  # headroom above a canopy when a leg goes over the top
_SEARCH_STEPS = 40  # ternary search: (2/3)^40 of the leg, well under a millimetre

Point = tuple[float, float, float]


@dataclass(frozen=True)
class Canopies:
    """Canopies as vertical cylinders: stems ``(n, 2)`` ENU metres, radii and tops."""

    stems: np.ndarray
    radius: np.ndarray
    top: np.ndarray

    @classmethod
    def of(cls, plants) -> Canopies:
        """From any plant map (``x_m, y_m, height_m, canopy_radius_m`` in ENU)."""
        if plants is None or not len(plants.x_m):
            return cls(np.zeros((0, 2)), np.zeros(0), np.zeros(0))
        return cls(
            np.stack([np.asarray(plants.x_m, float), np.asarray(plants.y_m, float)], axis=1),
            np.asarray(plants.canopy_radius_m, dtype=float),
            np.asarray(plants.height_m, dtype=float),
        )

    def subset(self, idx: np.ndarray) -> Canopies:
        return Canopies(self.stems[idx], self.radius[idx], self.top[idx])

    def within(self, east: float, north: float, reach_m: float) -> Canopies:
        """The canopies whose edge is within ``reach_m`` of (east, north)."""
        d = np.hypot(self.stems[:, 0] - east, self.stems[:, 1] - north) - self.radius
        return self.subset(np.flatnonzero(d < reach_m))

    @property
    def tallest_m(self) -> float:
        return float(self.top.max()) if self.top.size else 0.0

    def near_segment(self, a: Point, b: Point, reach_m: float) -> np.ndarray:
        """Indices of canopies whose stem is within ``radius + reach_m`` of the leg (plan)."""
        if not self.top.size:
            return np.zeros(0, dtype=int)
        p, q = np.array(a[:2]), np.array(b[:2])
        d = q - p
        L2 = float(d @ d)
        rel = self.stems - p
        s = np.clip(rel @ d / L2, 0.0, 1.0) if L2 > 0 else np.zeros(len(rel))
        gap = np.hypot(*(rel - s[:, None] * d).T)
        return np.flatnonzero(gap < self.radius + reach_m)


def point_clearance_m(points: np.ndarray, canopies: Canopies) -> np.ndarray:
    """Clearance (metres) of each ENU point ``(n, 3)`` from the nearest canopy (inf: none)."""
    points = np.atleast_2d(np.asarray(points, dtype=float))
    if not canopies.top.size:
        return np.full(len(points), np.inf)
    out = np.full(len(points), np.inf)
    for start in range(0, len(points), 512):  # bounded memory for long tracks
        p = points[start : start + 512]
        d = np.hypot(
            p[:, None, 0] - canopies.stems[None, :, 0], p[:, None, 1] - canopies.stems[None, :, 1]
        )
        c = np.maximum(p[:, None, 2] - canopies.top[None, :], d - canopies.radius[None, :])
        out[start : start + 512] = c.min(axis=1)
    return out


def leg_clearance_m(a: Point, b: Point, canopies: Canopies, reach_m: float = 3.0) -> float:
    """The least clearance along the straight leg from ``a`` to ``b`` (inf: nothing near).

    Per canopy, ``max(z(s) - T, d(s) - r)`` is convex along the leg (a linear term and a
    distance), so a ternary search finds its least value; canopies farther than
    ``reach_m`` from the leg are not searched.
    """
    if min(a[2], b[2]) >= canopies.tallest_m + reach_m:
        return math.inf
    best = math.inf
    ax, ay, az = a
    dx, dy, dz = b[0] - ax, b[1] - ay, b[2] - az
    for i in canopies.near_segment(a, b, reach_m):
        cx, cy = canopies.stems[i]
        r, top = float(canopies.radius[i]), float(canopies.top[i])

        def f(t: float, cx=cx, cy=cy, r=r, top=top) -> float:
            return max(az + t * dz - top, math.hypot(ax + t * dx - cx, ay + t * dy - cy) - r)

        lo, hi = 0.0, 1.0
        for _ in range(_SEARCH_STEPS):
            m1, m2 = lo + (hi - lo) / 3, hi - (hi - lo) / 3
            if f(m1) <= f(m2):
                hi = m2
            else:
                lo = m1
        best = min(best, f(0.0), f(1.0), f((lo + hi) / 2))
    return best


def leg_is_clear(a: Point, b: Point, canopies: Canopies, clearance_m: float) -> bool:
    """Whether the leg keeps ``clearance_m`` from every canopy, exactly: a canopy is met
    where the leg is both below ``top + c`` (an interval of the leg, ``z`` is linear) and
    within ``r + c`` of its stem (an interval, from a quadratic); clear if they never meet."""
    ax, ay, az = a
    dx, dy, dz = b[0] - ax, b[1] - ay, b[2] - az
    L2 = dx * dx + dy * dy
    for i in canopies.near_segment(a, b, clearance_m + 1e-6):
        top = float(canopies.top[i]) + clearance_m
        # below the top: z(t) = az + t dz < top
        if dz == 0:
            if az >= top:
                continue
            lo, hi = 0.0, 1.0
        else:
            t = (top - az) / dz
            lo, hi = (0.0, min(t, 1.0)) if dz > 0 else (max(t, 0.0), 1.0)
            if lo >= hi:
                continue
        # near the stem: |p(t) - stem| < R
        R = float(canopies.radius[i]) + clearance_m
        ex, ey = ax - canopies.stems[i][0], ay - canopies.stems[i][1]
        if L2 == 0:
            if ex * ex + ey * ey < R * R:
                return False
            continue
        bq = ex * dx + ey * dy
        disc = bq * bq - L2 * (ex * ex + ey * ey - R * R)
        if disc <= 0:
            continue
        root = math.sqrt(disc)
        t0, t1 = (-bq - root) / L2, (-bq + root) / L2
        if max(t0, lo) < min(t1, hi):
            return False
    return True


def _clear(points: list[Point], canopies: Canopies, clearance_m: float) -> bool:
    return all(
        leg_is_clear(a, b, canopies, clearance_m) for a, b in zip(points, points[1:], strict=False)
    )


def clear_path(
    a: Point,
    b: Point,
    canopies: Canopies,
    clearance_m: float,
    transit_alt_m: float,
    centre: tuple[float, float] | None = None,
) -> list[Point] | None:
    """Clear legs from ``a`` to ``b`` (the points after ``a``, ending at ``b``), or None.

    ``centre``: the orbit both ends lie on, if any (then the path may follow its circle).
    """
    if _clear([a, b], canopies, clearance_m):
        return [b]
    if centre is not None:
        ra = math.hypot(a[0] - centre[0], a[1] - centre[1])
        rb = math.hypot(b[0] - centre[0], b[1] - centre[1])
        ta = math.atan2(a[1] - centre[1], a[0] - centre[0])
        dt = (math.atan2(b[1] - centre[1], b[0] - centre[0]) - ta + math.pi) % (2 * math.pi)
        dt -= math.pi
        for k in (1, 2, 3):
            half = abs(dt) / (2 * (k + 1))
            out = max(ra, rb) / math.cos(half)  # chords touch the outer circle, not inside it
            mids = [
                (
                    centre[0] + out * math.cos(ta + dt * j / (k + 1)),
                    centre[1] + out * math.sin(ta + dt * j / (k + 1)),
                    a[2] + (b[2] - a[2]) * j / (k + 1),
                )
                for j in range(1, k + 1)
            ]
            if _clear([a, *mids, b], canopies, clearance_m):
                return [*mids, b]
    # over the top: no higher than needed to clear every canopy under the leg
    near = canopies.near_segment(a, b, clearance_m)
    top = float(canopies.top[near].max()) + clearance_m + STEP_M if near.size else 0.0
    up = min(transit_alt_m, top)
    over = [(a[0], a[1], max(up, a[2])), (b[0], b[1], max(up, b[2])), b]
    if _clear([a, *over], canopies, clearance_m):
        return [p for prev, p in zip([a, *over], over, strict=False) if p != prev]
    return None

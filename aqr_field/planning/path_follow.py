"""Velocity guidance along a polyline: what the scout flies as offboard velocity setpoints.

An autopilot decelerates into every position target it is given (PX4 SITL averaged 67 %
of its cruise speed over the scout's cells flown as repositions), so the scout's route
is flown instead as velocity setpoints computed here, ten a second:

- progress ``s``: the arc length of the position's projection onto the path, never
  going back (a corner cut short still counts as passed);
- direction: towards a carrot ``LOOKAHEAD_M`` further along the path (pure pursuit),
  which rounds each corner off inside the cells;
- speed: the cruise speed, limited so that the vehicle can brake at ``BRAKE_M_S2`` to
  each corner's speed by half a lookahead before it (the turn has begun) and to a stop
  at the path's end. A pure-pursuit turn
  through deflection ``theta`` has curvature about ``2 sin(theta / 2) / L``, so its
  speed is held to ``sqrt(TURN_M_S2 * L / (2 sin(theta / 2)))``.

Everything is in ENU metres and seconds; pure functions of the state given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["BRAKE_M_S2", "LOOKAHEAD_M", "TURN_M_S2", "PathCommand", "PathFollower"]

LOOKAHEAD_M = 8.0  # the carrot's lead: corners rounded within about 2.5 m of the cell centre
BRAKE_M_S2 = 4.0  # braking followed in OFFBOARD (firmer than the auto modes' MPC_ACC_HOR 3)
TURN_M_S2 = 6.0  # sideways in a turn: about 31 deg of tilt (PX4 allows 45)
ARRIVED_M = 0.8  # the end counts as reached this close (the vehicle then holds there)
REVERSAL_SIN = math.sin(math.radians(150.0) / 2.0)  # a turn sharper than 150 deg ...
REVERSAL_M_S = 1.0  # ... is flown at walking pace
CLIMB_GAIN = 1.0  # vertical speed per metre of height error, 1/s


@dataclass(frozen=True)
class PathCommand:
    """One guidance output: the velocity to command, the vertices passed, whether done."""

    east_m_s: float
    north_m_s: float
    up_m_s: float
    passed: int  # vertices 0..passed-1 are behind the vehicle
    done: bool


class PathFollower:
    """Follow ``points`` (ENU (east, north), the first where the vehicle starts) at
    ``speed_m_s`` and ``alt_m``, stopping at the last point.

    Parameters
    ----------
    points : sequence of (east, north), m
        The path's vertices; the scout's cell centres.
    speed_m_s : float
        Cruise speed.
    alt_m : float
        Height to hold (the same frame as the altitude passed to ``command``).
    climb_m_s : float
        The most vertical speed commanded.
    """

    def __init__(
        self,
        points: list[tuple[float, float]],
        speed_m_s: float,
        alt_m: float,
        climb_m_s: float = 2.0,
    ):
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        if len(pts) < 2:
            raise ValueError("a path needs at least two points")
        seg = np.diff(pts, axis=0)
        length = np.hypot(seg[:, 0], seg[:, 1])
        self.points = pts
        self.seg_len = length
        self.s_at = np.concatenate([[0.0], np.cumsum(length)])  # arc length at each vertex
        self.total_m = float(self.s_at[-1])
        self.speed_m_s = float(speed_m_s)
        self.alt_m = float(alt_m)
        self.climb_m_s = float(climb_m_s)
        self.corner_m_s = [self._corner_speed(k) for k in range(len(pts))]
        # a vertex the path doubles back at: the carrot waits there until it is reached
        self.reversal = [0 < k < len(pts) - 1 and self.corner_m_s[k] == REVERSAL_M_S
                         for k in range(len(pts))]
        self.s = 0.0
        self._seg = 0

    def _corner_speed(self, k: int) -> float:
        """The speed allowed through vertex ``k``: 0 at the end, limited by the turn."""
        if k == len(self.points) - 1:
            return 0.0
        if k == 0:
            return self.speed_m_s
        a, b = self.points[k] - self.points[k - 1], self.points[k + 1] - self.points[k]
        na, nb = float(np.hypot(*a)), float(np.hypot(*b))
        if na < 1e-6 or nb < 1e-6:
            return self.speed_m_s
        cos = float(np.clip(np.dot(a, b) / (na * nb), -1.0, 1.0))
        half = math.sin(math.acos(cos) / 2.0)
        if half < 1e-6:
            return self.speed_m_s
        if half > REVERSAL_SIN:  # the path doubles back: nearly a stop, then the way back
            return REVERSAL_M_S
        return min(self.speed_m_s, math.sqrt(TURN_M_S2 * LOOKAHEAD_M / (2.0 * half)))

    def point_at(self, s: float) -> np.ndarray:
        """The path's point at arc length ``s`` (clamped to the path)."""
        s = min(max(s, 0.0), self.total_m)
        k = int(np.searchsorted(self.s_at, s, side="right")) - 1
        k = min(max(k, 0), len(self.seg_len) - 1)
        frac = (s - self.s_at[k]) / self.seg_len[k] if self.seg_len[k] > 0 else 0.0
        return self.points[k] + frac * (self.points[k + 1] - self.points[k])

    def _on_segment(self, k: int, pos: np.ndarray) -> tuple[float, float, float]:
        """(arc length, distance, t in [0, 1]) of ``pos``'s projection on segment ``k``."""
        a, d, L = self.points[k], self.points[k + 1] - self.points[k], self.seg_len[k]
        t = float(np.clip(np.dot(pos - a, d) / (L * L), 0.0, 1.0)) if L > 0 else 1.0
        return float(self.s_at[k] + t * L), float(np.hypot(*(a + t * d - pos))), t

    def _project(self, pos: np.ndarray) -> float:
        """Arc length of ``pos``'s projection: on the current segment, moving on to the
        next once past the current one's end or nearer the next near that end (a path
        that doubles back must not skip ahead onto its own return leg)."""
        s, dist, t = self._on_segment(self._seg, pos)
        while self._seg < len(self.seg_len) - 1:
            s_next, d_next, _ = self._on_segment(self._seg + 1, pos)
            to_vertex = self.s_at[self._seg + 1] - s
            at_vertex = float(np.hypot(*(self.points[self._seg + 1] - pos))) < ARRIVED_M
            if t >= 1.0 or at_vertex or (to_vertex < LOOKAHEAD_M and d_next < dist
                                         and not self.reversal[self._seg + 1]):
                self._seg += 1
                s, dist, t = s_next, d_next, self._on_segment(self._seg, pos)[2]
            else:
                break
        return s

    def command(self, east: float, north: float, alt: float) -> PathCommand:
        """The velocity to fly from ``(east, north, alt)``, and the progress along the path."""
        pos = np.array([east, north], dtype=float)
        self.s = max(self.s, self._project(pos))
        to_end = float(np.hypot(*(self.points[-1] - pos)))
        remaining = self.total_m - self.s
        done = to_end < ARRIVED_M and remaining < LOOKAHEAD_M  # not an earlier pass near it
        passed = int(np.searchsorted(self.s_at, self.s + 1e-9, side="right"))
        if done:
            passed = len(self.points)
        # the fastest speed from which every corner ahead (and the end) can still be met
        v = self.speed_m_s
        for k in range(1, len(self.points) - 1):
            ahead = self.s_at[k] - self.s
            if ahead <= 0:
                continue
            if ahead > (v * v) / (2 * BRAKE_M_S2) + LOOKAHEAD_M:
                break
            # the turn begins as the carrot rounds the corner: be at its speed half-way in
            ahead = max(ahead - LOOKAHEAD_M / 2.0, 0.0)
            v = min(v, math.sqrt(self.corner_m_s[k] ** 2 + 2.0 * BRAKE_M_S2 * ahead))
        lead = self.s + LOOKAHEAD_M
        for k in range(self._seg + 1, len(self.points)):
            if self.s_at[k] > lead:
                break
            if self.reversal[k]:
                lead = float(self.s_at[k])
                v = min(v, max(math.sqrt(2.0 * BRAKE_M_S2 * (lead - self.s)), REVERSAL_M_S))
                break
        carrot = self.point_at(lead)
        if remaining < LOOKAHEAD_M:
            # the last metres: straight at the end point, slowing as it comes near
            carrot = self.points[-1]
            v = min(v, math.sqrt(2.0 * BRAKE_M_S2 * to_end), 1.0 * to_end + 0.1)
        v = min(v, math.sqrt(2.0 * BRAKE_M_S2 * max(remaining, to_end)))
        d = carrot - pos
        n = float(np.hypot(*d))
        ve, vn = (0.0, 0.0) if done or n < 1e-6 else (float(d[0] / n * v), float(d[1] / n * v))
        up = max(-self.climb_m_s, min(self.climb_m_s, CLIMB_GAIN * (self.alt_m - alt)))
        return PathCommand(ve, vn, up, min(passed, len(self.points)), done)

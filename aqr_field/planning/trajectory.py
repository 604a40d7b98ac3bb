"""A time-parametrised path: what the scout flies as offboard position + velocity +
acceleration setpoints, so the autopilot tracks a planned motion instead of chasing
velocity commands.

PX4 follows bare velocity setpoints through its velocity loop's lag (on PX4 SITL the
velocity-flown route, ``planning.path_follow``, reached 80 % of the cruise speed where
the built-in sim's multirotor reaches 94 % with the same guidance). Given where to be,
how fast and how it accelerates at every instant, PX4's position controller feeds the
velocity and acceleration forward and only corrects the error.

- geometry: the points joined by straight lines, each corner rounded by a circular arc
  of radius up to cruise^2 / ``TURN_M_S2``, kept within half of each neighbouring
  segment; a turn sharper than ``REVERSAL_DEG`` is a stop at the vertex and the way back,
  as is a vertex with a dwell (``dwell_s``: the scout's INSPECT hover, held in OFFBOARD);
- speed: at most the cruise, ``sqrt(TURN_M_S2 r)`` on an arc, 0 at the start (the
  vehicle is holding), at a reversal and at the end, reached accelerating at
  ``ACCEL_M_S2`` and braking at ``BRAKE_M_S2`` (a forward and a backward pass over the
  arc length);
- time: ``s(t)`` from the profile, standing still at a dwell's vertex for its dwell; the
  setpoint at ``t`` is the point ``s(t)``, the speed along the tangent and the
  acceleration ``v dv/ds`` along it plus ``v^2 / r`` towards the arc's centre.

In flight the reference time runs with the clock but slows, then waits, for a vehicle
more than ``LAG_OK_M`` behind it (wind, a slow autopilot, a link outage), so the setpoint
never runs away from the vehicle; the vertices count as passed by the vehicle's own
progress (its projection onto the path, never going back), a vertex with a dwell once
the reference has held its dwell out. The dwell runs on the reference's time: a vehicle
that comes late (PX4 SITL: about 0.8 s after its reference) hovers there for the rest
of it and leaves with the reference, so the stop costs no more than planned; waiting
for it to arrive first cost PX4 SITL as much as a separate path per stop
(docs/vehicles.md). ENU metres and seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "ACCEL_M_S2",
    "BRAKE_M_S2",
    "TURN_M_S2",
    "PathTrajectory",
    "TrajectorySetpoint",
    "planned_time_s",
]

ACCEL_M_S2 = 4.0  # along the path, speeding up and braking: as the velocity guidance's braking
BRAKE_M_S2 = 4.0
TURN_M_S2 = 6.0  # sideways in an arc: about 31 deg of tilt (PX4 allows 45)
REVERSAL_DEG = 150.0  # a turn sharper than this stops at the vertex
ARRIVED_M = 0.8  # the end counts as reached this close (the vehicle then holds there)
SETTLED_M_S = 0.5  # ... or once the vehicle moves slower than this ...
SETTLED_S = 0.3  # ... for this long after the reference ended (a few readings) ...
SETTLED_WITHIN_M = 4.0  # ... this close to the end
LAG_OK_M = 3.0  # the reference time runs at full rate while the vehicle is this close ...
LAG_STOP_M = 6.0  # ... and waits for it this far behind
WINDOW_M = 4.0  # the vehicle's progress is searched this far ahead of the last
MAX_TICK_S = 0.5  # the most reference time one update may advance (a late loop)
_DS_M = 0.1  # the profile's sampling


@dataclass(frozen=True)
class TrajectorySetpoint:
    """Where to be (m, relative to the path's frame), how fast (m/s) and the
    acceleration (m/s^2), ENU; the vertices passed; whether the path is done."""

    east_m: float
    north_m: float
    up_m: float
    east_m_s: float
    north_m_s: float
    up_m_s: float
    east_m_s2: float
    north_m_s2: float
    passed: int  # vertices 0..passed-1 are behind the vehicle
    done: bool


class PathTrajectory:
    """``points`` (ENU (east, north); the first where the vehicle holds) flown at
    ``speed_m_s`` and ``alt_m``, stopping at the last; ``dwell_s`` (one per point, or
    none) is how long the plan holds at each point, stopped there.

    ``setpoint(t)`` is the plan at time ``t``; ``command(east, north, dt)`` advances the
    reference time by ``dt`` (waiting for a lagging vehicle) and returns its setpoint
    with the vertices the vehicle has passed.
    """

    def __init__(
        self,
        points: list[tuple[float, float]],
        speed_m_s: float,
        alt_m: float,
        accel_m_s2: float = ACCEL_M_S2,
        brake_m_s2: float = BRAKE_M_S2,
        turn_m_s2: float = TURN_M_S2,
        dwell_s: list[float] | None = None,
    ):
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        if len(pts) < 2:
            raise ValueError("a path needs at least two points")
        dwell = np.zeros(len(pts)) if dwell_s is None else np.asarray(dwell_s, dtype=float)
        if dwell.shape != (len(pts),) or (dwell < 0).any():
            raise ValueError("dwell_s needs one duration >= 0 per point")
        self.points = pts
        self.speed_m_s = float(speed_m_s)
        self.alt_m = float(alt_m)
        self._build(pts, self.speed_m_s, turn_m_s2, dwell)
        self._profile(accel_m_s2, brake_m_s2)
        self.duration_s = float(self.t[-1])
        self.total_m = float(self.s[-1])
        self.tau = 0.0
        self._i = 0  # the sample the vehicle's progress is at
        self._settled_s = 0.0  # how long the vehicle has been slow since the reference ended

    # ------------------------------------------------------------------ planning
    def _build(self, pts: np.ndarray, speed: float, turn: float, dwell: np.ndarray) -> None:
        """Samples every ``_DS_M`` or less: position, unit tangent, signed curvature
        (left positive), the speed allowed and the time held there; the arc length of each
        input vertex and the sample its dwell ends at."""
        keep = [0]  # vertices closer than 1 cm to the last kept one merge into it
        for k in range(1, len(pts)):
            if np.hypot(*(pts[k] - pts[keep[-1]])) > 0.01:
                keep.append(k)
        merged = [keep.index(next(j for j in reversed(keep) if j <= k)) for k in range(len(pts))]
        v_pts = pts[keep]
        n = len(v_pts)
        v_dwell = np.zeros(n)  # the dwells of merged vertices add up
        np.add.at(v_dwell, merged, dwell)
        seg = np.diff(v_pts, axis=0) if n > 1 else np.zeros((0, 2))
        seg_len = np.hypot(seg[:, 0], seg[:, 1])
        unit = seg / seg_len[:, None] if n > 1 else seg
        radius_des = speed * speed / turn
        cut = np.zeros(n)  # how far before / after vertex k its arc starts / ends
        radius = np.zeros(n)
        turn_sign = np.zeros(n)
        stop = np.zeros(n, dtype=bool)
        for k in range(1, n - 1):
            a, b = unit[k - 1], unit[k]
            theta = math.acos(float(np.clip(np.dot(a, b), -1.0, 1.0)))
            if theta > math.radians(REVERSAL_DEG) or v_dwell[k] > 0:
                stop[k] = True
            elif theta > 1e-3:
                half_tan = math.tan(theta / 2.0)
                r = min(radius_des, 0.5 * min(seg_len[k - 1], seg_len[k]) / half_tan)
                radius[k], cut[k] = r, r * half_tan
                turn_sign[k] = 1.0 if a[0] * b[1] - a[1] * b[0] > 0 else -1.0
        xy: list[np.ndarray] = [v_pts[0]]
        tangent: list[np.ndarray] = [unit[0] if n > 1 else np.array([1.0, 0.0])]
        curv, vlim, s, hold = [0.0], [0.0], [0.0], [0.0]
        vertex_s = np.zeros(n)
        dwell_end = np.zeros(n, dtype=int)  # the sample a vertex's dwell ends at (0: none)

        def emit(p: np.ndarray, t: np.ndarray, k_curv: float, v: float, ds: float,
                 held_s: float = 0.0) -> None:
            xy.append(p)
            tangent.append(t)
            curv.append(k_curv)
            vlim.append(v)
            s.append(s[-1] + ds)
            hold.append(held_s)

        def dwell_at(k: int) -> None:
            # the vertex again, reached ``v_dwell[k]`` after it: the plan stands still there
            if v_dwell[k] > 0:
                emit(xy[-1], tangent[-1], 0.0, 0.0, 0.0, float(v_dwell[k]))
                dwell_end[k] = len(s) - 1

        if n == 1:  # nowhere to go: a path of one sample, done at once (or after its dwell)
            emit(v_pts[0], tangent[0], 0.0, 0.0, 0.0)
        dwell_at(0)
        for k in range(n - 1):
            a = v_pts[k] + unit[k] * cut[k]
            b = v_pts[k + 1] - unit[k] * cut[k + 1]
            length = float(np.hypot(*(b - a)))
            m = max(1, math.ceil(length / _DS_M))
            for j in range(1, m + 1):
                emit(a + (b - a) * (j / m), unit[k], 0.0, speed, length / m)
            if k + 1 == n - 1 or stop[k + 1]:
                vlim[-1] = 0.0
                vertex_s[k + 1] = s[-1]
                dwell_at(k + 1)
            elif radius[k + 1] > 0:
                r, sign = radius[k + 1], turn_sign[k + 1]
                normal = np.array([-unit[k][1], unit[k][0]]) * sign
                centre = b + normal * r
                start = math.atan2(b[1] - centre[1], b[0] - centre[0])
                theta = math.acos(float(np.clip(np.dot(unit[k], unit[k + 1]), -1.0, 1.0)))
                arc = r * theta
                m = max(1, math.ceil(arc / _DS_M))
                v_arc = min(speed, math.sqrt(turn * r))
                for j in range(1, m + 1):
                    ang = start + sign * theta * j / m
                    p = centre + r * np.array([math.cos(ang), math.sin(ang)])
                    tan = np.array([-math.sin(ang), math.cos(ang)]) * sign
                    emit(p, tan, sign / r, v_arc, arc / m)
                    if j == (m + 1) // 2:
                        vertex_s[k + 1] = s[-1]
                vlim[-1 - m] = v_arc  # the arc's first point is its start too
            else:
                vertex_s[k + 1] = s[-1]
        self.xy = np.array(xy)
        self.tangent = np.array(tangent)
        self.curv = np.array(curv)
        self.vlim = np.array(vlim)
        self.s = np.array(s)
        self.hold = np.array(hold)
        self.vertex_s = vertex_s[merged]
        self._dwell_end = dwell_end[merged]

    def _profile(self, accel: float, brake: float) -> None:
        """Speed at each sample (forward and backward passes) and the time at it."""
        v = self.vlim.copy()
        ds = np.diff(self.s)
        for i in range(1, len(v)):
            v[i] = min(v[i], math.sqrt(v[i - 1] ** 2 + 2.0 * accel * ds[i - 1]))
        for i in range(len(v) - 2, -1, -1):
            v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2.0 * brake * ds[i]))
        self.v = v
        mean = v[:-1] + v[1:]
        dt = np.where(mean > 0, 2.0 * ds / np.where(mean > 0, mean, 1.0), 0.0) + self.hold[1:]
        self.t = np.concatenate([[0.0], np.cumsum(dt)])
        # a vertex with a dwell counts as passed once the reference has held it out
        self.vertex_release_t = np.where(self._dwell_end > 0, self.t[self._dwell_end], 0.0)
        # tangential acceleration over each interval, v dv/ds
        safe_ds = np.where(ds > 0, ds, 1.0)
        self.a_tan = np.where(ds > 0, (v[1:] ** 2 - v[:-1] ** 2) / (2.0 * safe_ds), 0.0)

    # ------------------------------------------------------------------ flying
    def setpoint(self, t: float, passed: int = 0, done: bool = False) -> TrajectorySetpoint:
        """The plan at time ``t`` (clamped to the path's duration)."""
        t = min(max(t, 0.0), self.duration_s)
        i = int(np.searchsorted(self.t, t, side="right"))
        i = min(max(i, 1), len(self.t) - 1)  # the interval (i-1, i) holds t
        span = self.t[i] - self.t[i - 1]
        f = (t - self.t[i - 1]) / span if span > 0 else 1.0
        p = self.xy[i - 1] + f * (self.xy[i] - self.xy[i - 1])
        speed = float(self.v[i - 1] + f * (self.v[i] - self.v[i - 1]))
        tan = self.tangent[i]
        normal = np.array([-tan[1], tan[0]])
        acc = tan * self.a_tan[i - 1] + normal * (speed * speed * self.curv[i])
        if t >= self.duration_s:
            speed, acc = 0.0, np.zeros(2)
        return TrajectorySetpoint(
            float(p[0]), float(p[1]), self.alt_m,
            float(tan[0] * speed), float(tan[1] * speed), 0.0,
            float(acc[0]), float(acc[1]),
            passed, done,
        )

    def progress_m(self, east: float, north: float) -> float:
        """The vehicle's arc length along the path: its nearest sample within
        ``WINDOW_M`` ahead of the last (the first of equals, so a path that doubles back
        is not skipped ahead onto its own return leg)."""
        end = int(np.searchsorted(self.s, self.s[self._i] + WINDOW_M, side="right"))
        window = self.xy[self._i:end]
        d = np.hypot(window[:, 0] - east, window[:, 1] - north)
        self._i += int(np.argmin(d))
        return float(self.s[self._i])

    def command(
        self,
        east: float,
        north: float,
        dt_s: float,
        speed_m_s: float = math.inf,
        fix: tuple[float, float] | None = None,
    ) -> TrajectorySetpoint:
        """Advance the reference by ``dt_s`` (less, or not at all, while the vehicle at
        ``(east, north)`` lags behind it) and return its setpoint. Done once the reference
        has ended and the vehicle (or the autopilot's own ``fix``, the frame it holds the
        end in, which may sit a metre or two from a filtered ``(east, north)``) is within
        ``ARRIVED_M`` of the end or, slower than ``SETTLED_M_S`` for ``SETTLED_S``, within
        ``SETTLED_WITHIN_M``."""
        progress = self.progress_m(east, north)
        ref = float(np.interp(self.tau, self.t, self.s))
        rate = min(1.0, max(0.0, (LAG_STOP_M - (ref - progress)) / (LAG_STOP_M - LAG_OK_M)))
        dt = min(max(dt_s, 0.0), MAX_TICK_S)
        ended = self.tau >= self.duration_s
        self._settled_s = self._settled_s + dt if ended and speed_m_s < SETTLED_M_S else 0.0
        self.tau = min(self.tau + rate * dt, self.duration_s)
        to_end = float(np.hypot(*(self.points[-1] - (east, north))))
        if fix is not None:
            to_end = min(to_end, float(np.hypot(*(self.points[-1] - fix))))
        near = to_end < ARRIVED_M or (self._settled_s >= SETTLED_S and to_end < SETTLED_WITHIN_M)
        done = ended and near
        passed = len(self.points) if done else int(
            np.searchsorted(self.vertex_s, progress + 1e-9, side="right"))
        held = np.flatnonzero(self.vertex_release_t[:passed] > self.tau + 1e-9)
        if held.size:  # still dwelling there
            passed = int(held[0])
        return self.setpoint(self.tau, passed, done)


def planned_time_s(
    points: list[tuple[float, float]],
    speed_m_s: float,
    accel_m_s2: float = ACCEL_M_S2,
    brake_m_s2: float = BRAKE_M_S2,
    turn_m_s2: float = TURN_M_S2,
    dwell_s: list[float] | None = None,
) -> float:
    """The time the trajectory through ``points`` takes, from a hover to a hover, with its
    dwells: the least any vehicle held to these limits can fly it in."""
    return PathTrajectory(points, speed_m_s, 0.0, accel_m_s2, brake_m_s2, turn_m_s2,
                          dwell_s).duration_s

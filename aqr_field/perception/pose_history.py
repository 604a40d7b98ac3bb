"""The vehicle's recent poses from telemetry, so a frame can be paired with the pose at exposure."""

from __future__ import annotations

import bisect
import math
from collections import deque

from aqr_field.vehicles.base import CameraPoseStamp

__all__ = ["PoseHistory", "POSE_HISTORY_S", "MAX_EXTRAPOLATE_S"]

POSE_HISTORY_S = 30.0  # telemetry kept for pairing; far more than any camera latency
MAX_EXTRAPOLATE_S = 1.0  # a pose asked for past the newest sample: predicted this far at most


class PoseHistory:
    """Recent vehicle poses (ENU, relative altitude, yaw), interpolated at a past instant.

    Positions and altitude interpolate linearly, yaw along the shorter arc; a time
    between samples gets the blend of its neighbours, a time after the newest sample is
    extrapolated from the last two (at most ``MAX_EXTRAPOLATE_S``), a time before the
    oldest or further ahead gets ``None`` (no pose, so no georeferencing).
    """

    def __init__(self, keep_s: float = POSE_HISTORY_S):
        self.keep_s = keep_s
        self._t: deque[float] = deque()
        self._pose: deque[tuple[float, float, float, float]] = deque()

    def add(self, t_s: float, east: float, north: float, up: float, yaw_deg: float) -> None:
        if self._t and t_s <= self._t[-1]:
            return  # out of order or repeated: the history is monotonic in time
        if not all(math.isfinite(v) for v in (t_s, east, north, up, yaw_deg)):
            return
        self._t.append(t_s)
        self._pose.append((east, north, up, yaw_deg % 360.0))
        while self._t and self._t[0] < t_s - self.keep_s:
            self._t.popleft()
            self._pose.popleft()

    def __len__(self) -> int:
        return len(self._t)

    def at(self, t_s: float, pitch_deg: float) -> CameraPoseStamp | None:
        """The pose at ``t_s`` with the camera at ``pitch_deg``, or None outside the history."""
        n = len(self._t)
        if n == 0 or t_s < self._t[0]:
            return None
        if n == 1:
            if t_s - self._t[0] > MAX_EXTRAPOLATE_S:
                return None
            e, no, u, y = self._pose[0]
            return CameraPoseStamp(e, no, u, y, pitch_deg)
        i = bisect.bisect_right(self._t, t_s)
        if i >= n:
            if t_s - self._t[-1] > MAX_EXTRAPOLATE_S:
                return None
            i = n - 1
        t0, t1 = self._t[i - 1], self._t[i]
        a, b = self._pose[i - 1], self._pose[i]
        w = (t_s - t0) / (t1 - t0)
        yaw = a[3] + w * ((b[3] - a[3] + 180.0) % 360.0 - 180.0)
        return CameraPoseStamp(
            a[0] + w * (b[0] - a[0]),
            a[1] + w * (b[1] - a[1]),
            a[2] + w * (b[2] - a[2]),
            yaw % 360.0,
            pitch_deg,
        )

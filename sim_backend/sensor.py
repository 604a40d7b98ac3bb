"""The scout's disease sensor: positives within a horizontal radius, each counted once.

The paper's "spherical sensor of radius 8 m during movement and 14 m during Inspect"
is measured here as horizontal (ground) distance from the drone (SPEC: a 3-D sphere of
8 m from 15 m altitude would reach no plant). A positive is a diseased or dead plant.
"""

from __future__ import annotations

import numpy as np

from sim_backend.plantation import Plantation

__all__ = ["MOVING_RADIUS_M", "INSPECT_RADIUS_M", "ScoutSensor", "coverage_matrix"]

MOVING_RADIUS_M = 8.0
INSPECT_RADIUS_M = 14.0


class ScoutSensor:
    """Detects positives near the drone and remembers which were already counted.

    Parameters
    ----------
    plantation : Plantation
        Plants in the same horizontal frame as the positions passed to :meth:`sense`.
    moving_radius_m, inspect_radius_m : float
        Horizontal detection radius while moving and on INSPECT, metres.
    """

    def __init__(
        self,
        plantation: Plantation,
        moving_radius_m: float = MOVING_RADIUS_M,
        inspect_radius_m: float = INSPECT_RADIUS_M,
    ):
        self.plantation = plantation
        self.moving_radius_m = float(moving_radius_m)
        self.inspect_radius_m = float(inspect_radius_m)
        self._positive = plantation.positive
        self.detected = np.zeros(len(plantation), dtype=bool)

    @property
    def n_positive(self) -> int:
        return int(self._positive.sum())

    @property
    def n_detected(self) -> int:
        return int(self.detected.sum())

    def reset(self) -> None:
        """Forget every detection (a new episode over the same plantation)."""
        self.detected[:] = False

    def sense(self, x: float, y: float, inspect: bool = False) -> np.ndarray:
        """Positives newly within range of a drone over ``(x, y)`` (m); marks them detected.

        Returns the plant indices detected for the first time this episode.
        """
        r = self.inspect_radius_m if inspect else self.moving_radius_m
        near = self.plantation.query_radius(x, y, r)
        new = near[self._positive[near] & ~self.detected[near]]
        self.detected[new] = True
        return new


def coverage_matrix(plantation: Plantation, xy: np.ndarray, radius_m: float) -> np.ndarray:
    """Which positives a sensor at each point of ``xy`` sees.

    Parameters
    ----------
    plantation : Plantation
    xy : (k, 2) float
        Sensor positions, metres.
    radius_m : float
        Horizontal radius, metres.

    Returns
    -------
    (k, n_positive) bool
        Column ``j`` is the ``j``-th positive plant, ``np.flatnonzero(plantation.positive)[j]``.
    """
    pos = plantation.positive
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    # dense distances: k x n_positive is small (100 cells x ~250 positives), and exact
    dx = xy[:, 0:1] - plantation.x_m[pos][None, :]
    dy = xy[:, 1:2] - plantation.y_m[pos][None, :]
    return dx * dx + dy * dy <= radius_m * radius_m

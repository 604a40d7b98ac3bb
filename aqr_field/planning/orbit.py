"""Orbit planner: the paper's multi-angle inspection of one plant, checked for clearance.

The paper orbits a diseased plant at ``N = 6`` azimuths 60 deg apart, ``r = 1.2 m`` from
its stem, in two passes at 0.5 m and 2.0 m, the camera yawed and pitched at the plant's
centroid (here: the stem at half the plant's height): 12 frames. The paper claims 1.2 m
clears neighbours 1.5 m away; it does not clear their *canopies* (a mature coffee plant's
canopy reaches 0.7-0.9 m from its stem), so every waypoint is checked against the known
plants around it. A waypoint is in conflict with a plant when it is lower than that
plant's top plus ``min_clearance_m`` and nearer than ``min_clearance_m`` (horizontally)
to the edge of its canopy. A conflicting waypoint is pushed radially outward, along its
azimuth, to the nearest clear radius within ``max_push_m``; if there is none it is
dropped. The plan says which waypoints moved (``moved_m``) and which were dropped and why.

Waypoints are ordered for flying: the low pass by increasing azimuth, then the high pass
by decreasing azimuth, so the change of pass is a climb in place. The straight legs
between them are checked too (segment-to-canopy distance at the lower end's height, the
orbited plant's own canopy included): a leg that passes too near a canopy (a dropped
waypoint leaves a chord across a neighbour) is split, climbing in place to the transit
height (every canopy top plus the clearance), crossing, and descending in place onto the
next waypoint (``OrbitPlan.approach``). The first waypoint is always approached from
above, so the way in from the capture altitude never descends through a canopy.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple, Protocol

import numpy as np

from aqr_field.errors import ConfigError

__all__ = [
    "DroppedWaypoint",
    "OrbitPlan",
    "OrbitWaypoint",
    "leg_clearance_m",
    "plan_orbit",
]

SELF_MATCH_M = 0.1  # a mapped plant whose stem is this close to the centre is the target


class PlantMap(Protocol):
    """Plant map protocol (ENU arrays, metres); ``sim_backend.plantation.Plantation`` is one."""

    x_m: np.ndarray
    y_m: np.ndarray
    height_m: np.ndarray
    canopy_radius_m: np.ndarray


class GeodeticFrame(Protocol):
    """What the planner needs of ``aqr_field.field.geo.GridMap``."""

    def enu_to_geodetic(self, e, n, u=0.0): ...


@dataclass(frozen=True)
class OrbitWaypoint:
    """One orbit stop: where to hover and where to point the camera.

    ``east, north, up`` are ENU metres; ``yaw_deg`` is the compass heading to the plant
    (0 = north, clockwise); ``pitch_deg`` the gimbal pitch at the centroid (0 = level,
    negative = down); ``lat, lon`` degrees and ``alt_rel`` metres above the field's ground
    (``None`` when no grid was given); ``azimuth_deg`` the compass bearing of the waypoint
    seen from the plant; ``pass_alt_m`` its pass; ``moved_m`` how far it was pushed out.
    """

    east: float
    north: float
    up: float
    yaw_deg: float
    pitch_deg: float
    lat: float | None
    lon: float | None
    alt_rel: float | None
    azimuth_deg: float
    pass_alt_m: float
    moved_m: float = 0.0


class DroppedWaypoint(NamedTuple):
    azimuth_deg: float
    pass_alt_m: float
    reason: str


@dataclass(frozen=True)
class OrbitPlan:
    """The waypoints to fly, best order first, and the ones the clearance check removed."""

    center_enu: tuple[float, float]
    target_up: float
    waypoints: list[OrbitWaypoint]
    dropped: list[DroppedWaypoint] = field(default_factory=list)
    # per waypoint, the ENU points (east, north, up) to fly through before it, in order
    approach: list[list[tuple[float, float, float]]] = field(default_factory=list)
    transit_up: float = 0.0  # the height a split leg crosses at

    @property
    def moved(self) -> list[OrbitWaypoint]:
        return [w for w in self.waypoints if w.moved_m > 0]

    def summary(self) -> list[str]:
        """One line per waypoint that was not flown as planned."""
        lines = [
            f"azimuth {w.azimuth_deg:.0f} deg, pass {w.pass_alt_m:g} m: moved out "
            f"{w.moved_m:.2f} m for clearance"
            for w in self.moved
        ]
        lines += [
            f"azimuth {d.azimuth_deg:.0f} deg, pass {d.pass_alt_m:g} m: dropped, {d.reason}"
            for d in self.dropped
        ]
        return lines


def plan_orbit(
    center_enu: Sequence[float],
    plant_height_m: float,
    neighbours: PlantMap | None,
    radius_m: float = 1.2,
    n_azimuths: int = 6,
    pass_alts_m: Sequence[float] = (0.5, 2.0),
    min_clearance_m: float = 0.5,
    grid: GeodeticFrame | None = None,
    *,
    start_azimuth_deg: float = 0.0,
    max_push_m: float = 1.0,
    plant_radius_m: float | None = None,
) -> OrbitPlan:
    """Plan the multi-angle orbit around one plant.

    Parameters
    ----------
    center_enu : (east, north) or (east, north, up)
        The plant's stem, ENU metres (plants stand on ``up = 0``; a third value is ignored).
    plant_height_m : float
        The plant's height, metres; the camera aims at half of it.
    neighbours : plant map or None
        Known plants around it (ENU). A plant within 0.1 m of the centre is taken to be
        the target itself and is not a neighbour.
    radius_m : float
        Orbit radius from the stem, metres (paper: 1.2).
    n_azimuths : int
        Waypoints per pass, evenly spaced (paper: 6, 60 deg apart).
    pass_alts_m : sequence of float
        Pass altitudes above the ground, metres (paper: 0.5 and 2.0).
    min_clearance_m : float
        Required horizontal distance to any canopy edge the waypoint is not above, metres.
    grid : GridMap, optional
        Converts waypoints to lat/lon/relative altitude; without it they stay ``None``.
    start_azimuth_deg : float
        Compass bearing of the first waypoint seen from the plant, degrees.
    max_push_m : float
        How far a conflicting waypoint may be pushed outward before it is dropped, metres.
    plant_radius_m : float, optional
        The target's own canopy radius: when given, the orbit also keeps
        ``min_clearance_m`` from the target's canopy below its top.

    Returns
    -------
    OrbitPlan
    """
    _check_inputs(plant_height_m, radius_m, n_azimuths, pass_alts_m, min_clearance_m, max_push_m)
    ce, cn = float(center_enu[0]), float(center_enu[1])
    target_up = plant_height_m / 2
    obstacles = _obstacles(ce, cn, neighbours, plant_height_m, plant_radius_m)

    azimuths = (start_azimuth_deg + np.arange(n_azimuths) * 360.0 / n_azimuths) % 360.0
    waypoints: list[OrbitWaypoint] = []
    dropped: list[DroppedWaypoint] = []
    for k, pass_alt in enumerate(pass_alts_m):
        order = azimuths if k % 2 == 0 else azimuths[::-1]
        for az in order:
            az = float(az)
            d = np.array([np.sin(np.radians(az)), np.cos(np.radians(az))])  # east, north
            s, reason = _clear_radius(
                np.array([ce, cn]), d, radius_m, pass_alt, min_clearance_m, obstacles,
                radius_m + max_push_m,
            )
            if s is None:
                dropped.append(DroppedWaypoint(az, float(pass_alt), reason))
                continue
            e, n = ce + s * d[0], cn + s * d[1]
            lat = lon = alt_rel = None
            if grid is not None:
                lat, lon, alt_rel = (float(v) for v in grid.enu_to_geodetic(e, n, pass_alt))
            waypoints.append(
                OrbitWaypoint(
                    east=float(e),
                    north=float(n),
                    up=float(pass_alt),
                    yaw_deg=(az + 180.0) % 360.0,  # from the waypoint back at the stem
                    pitch_deg=float(np.degrees(np.arctan2(target_up - pass_alt, s))),
                    lat=lat,
                    lon=lon,
                    alt_rel=alt_rel,
                    azimuth_deg=az,
                    pass_alt_m=float(pass_alt),
                    moved_m=float(s - radius_m),
                )
            )
    transit_up = float(max([*obstacles.top, plant_height_m, *pass_alts_m])) + min_clearance_m
    approach = _approaches(waypoints, obstacles, min_clearance_m, transit_up)
    return OrbitPlan((ce, cn), target_up, waypoints, dropped, approach, transit_up)


def leg_clearance_m(a: Sequence[float], b: Sequence[float], plants: PlantMap) -> float:
    """Least horizontal distance from the straight leg ``a -> b`` (ENU, metres) to the
    edge of any canopy of ``plants`` the leg is not above (at the lower end's height);
    negative inside a canopy, inf if no canopy reaches the leg's height."""
    obs = _Obstacles(
        np.stack([np.asarray(plants.x_m, float), np.asarray(plants.y_m, float)], axis=1),
        np.asarray(plants.canopy_radius_m, float),
        np.asarray(plants.height_m, float),
        [],
    )
    gaps = _leg_gaps(np.asarray(a, float), np.asarray(b, float), obs, 0.0)
    return float(gaps.min(initial=np.inf))


def _leg_gaps(a: np.ndarray, b: np.ndarray, obs: _Obstacles, clearance_m: float) -> np.ndarray:
    """Per canopy the leg is not ``clearance_m`` above: segment-to-stem distance minus radius."""
    low = min(float(a[2]), float(b[2]))
    keep = np.flatnonzero(low < obs.top + clearance_m)
    if keep.size == 0:
        return np.zeros(0)
    p, q = a[:2], b[:2]
    d = q - p
    length2 = float(d @ d)
    rel = obs.stems[keep] - p
    t = np.clip(rel @ d / length2, 0.0, 1.0) if length2 > 0 else np.zeros(len(keep))
    nearest = p + t[:, None] * d
    return np.hypot(*(obs.stems[keep] - nearest).T) - obs.radius[keep]


def _approaches(
    waypoints: list[OrbitWaypoint], obs: _Obstacles, clearance_m: float, transit_up: float
) -> list[list[tuple[float, float, float]]]:
    """Per waypoint the points to fly through before it: from above for the first and
    after any leg that would pass within ``clearance_m`` of a canopy, else none."""
    out: list[list[tuple[float, float, float]]] = []
    for k, wp in enumerate(waypoints):
        above = (wp.east, wp.north, transit_up)
        if k == 0:
            out.append([above])
            continue
        prev = waypoints[k - 1]
        a = np.array([prev.east, prev.north, prev.up])
        b = np.array([wp.east, wp.north, wp.up])
        if _leg_gaps(a, b, obs, clearance_m).min(initial=np.inf) < clearance_m:
            out.append([(prev.east, prev.north, transit_up), above])
        else:
            out.append([])
    return out


@dataclass(frozen=True)
class _Obstacles:
    """Canopies as vertical cylinders: stems ``(n, 2)``, radii and tops (metres), labels."""

    stems: np.ndarray
    radius: np.ndarray
    top: np.ndarray
    labels: list[str]


def _obstacles(
    ce: float,
    cn: float,
    plants: PlantMap | None,
    plant_height_m: float,
    plant_radius_m: float | None,
) -> _Obstacles:
    stems, radius, top, labels = [], [], [], []
    if plants is not None and len(plants.x_m):
        x, y = np.asarray(plants.x_m, dtype=float), np.asarray(plants.y_m, dtype=float)
        ids = np.flatnonzero(np.hypot(x - ce, y - cn) > SELF_MATCH_M)
        stems.append(np.stack([x[ids], y[ids]], axis=1))
        radius.append(np.asarray(plants.canopy_radius_m, dtype=float)[ids])
        top.append(np.asarray(plants.height_m, dtype=float)[ids])
        labels += [f"plant {i}" for i in ids]
    if plant_radius_m is not None:
        stems.append(np.array([[ce, cn]]))
        radius.append(np.array([plant_radius_m], dtype=float))
        top.append(np.array([plant_height_m], dtype=float))
        labels.append("the target plant")
    if not stems:
        return _Obstacles(np.zeros((0, 2)), np.zeros(0), np.zeros(0), [])
    return _Obstacles(np.concatenate(stems), np.concatenate(radius), np.concatenate(top), labels)


def _clear_radius(
    center: np.ndarray,
    direction: np.ndarray,
    radius_m: float,
    alt_m: float,
    clearance_m: float,
    obs: _Obstacles,
    limit_m: float,
) -> tuple[float | None, str]:
    """Smallest radius >= ``radius_m`` along ``direction`` with clearance, or None and why.

    Each canopy inflated by the clearance blocks an interval of the ray
    ``p(s) = center + s * direction``: ``|p(s) - stem| < r + c`` solves to
    ``s in (b - sqrt(D), b + sqrt(D))`` with ``b = d . (stem - center)``,
    ``D = b^2 - |stem - center|^2 + (r + c)^2``.
    """
    # only canopies the waypoint is not safely above, and only those the ray passes near
    keep = np.flatnonzero(alt_m < obs.top + clearance_m)
    rel = obs.stems[keep] - center
    reach = obs.radius[keep] + clearance_m
    b = rel @ direction
    disc = b**2 - np.einsum("ij,ij->i", rel, rel) + reach**2
    hit = disc > 0
    keep, rel, b, root = keep[hit], rel[hit], b[hit], np.sqrt(disc[hit])
    lo, hi = b - root, b + root

    s = radius_m
    reason = ""
    while True:
        inside = np.flatnonzero((lo < s) & (s < hi))
        if inside.size == 0:
            return s, ""
        j = inside[np.argmax(hi[inside])]
        if not reason:
            gap = float(np.hypot(*(s * direction - rel[j]))) - obs.radius[keep[j]]
            where = (
                f"{gap:.2f} m from the canopy of {obs.labels[keep[j]]}"
                if gap >= 0
                else f"{-gap:.2f} m inside the canopy of {obs.labels[keep[j]]}"
            )
            reason = (
                f"{where} (minimum clearance {clearance_m:g} m) and no clear spot within "
                f"{limit_m - radius_m:g} m further out"
            )
        s = float(hi[j]) + 1e-9  # just past this canopy's exclusion zone
        if s > limit_m:
            return None, reason


def _check_inputs(
    plant_height_m: float,
    radius_m: float,
    n_azimuths: int,
    pass_alts_m: Sequence[float],
    min_clearance_m: float,
    max_push_m: float,
) -> None:
    if not plant_height_m > 0:
        raise ConfigError(f"orbit: plant height must be positive, got {plant_height_m}")
    if not radius_m > 0:
        raise ConfigError(f"orbit.radius_m: must be positive, got {radius_m}")
    if not (isinstance(n_azimuths, (int, np.integer)) and n_azimuths >= 1):
        raise ConfigError(f"orbit.azimuths: must be a positive integer, got {n_azimuths}")
    if not pass_alts_m or not all(a > 0 for a in pass_alts_m):
        raise ConfigError(f"altitudes.orbit_passes_m: must be positive, got {list(pass_alts_m)}")
    if not min_clearance_m >= 0:
        raise ConfigError(f"safety.min_clearance_m: must be >= 0, got {min_clearance_m}")
    if not max_push_m >= 0:
        raise ConfigError(f"orbit: max_push_m must be >= 0, got {max_push_m}")


# A camera fixed to the frame sees the plant centred only from one distance per height:
# nearly straight down there is no orbit at all, and far out the plant is too small.
FIXED_MOUNT_MIN_RADIUS_M = 0.6
FIXED_MOUNT_MAX_RADIUS_M = 6.0
FIXED_MOUNT_STEEPEST_DEG = 80.0


def fixed_mount_passes(
    pass_alts_m: Sequence[float], target_up_m: float, mount_pitch_deg: float
) -> list[tuple[float, float]]:
    """``(pass altitude, radius)`` pairs that keep the plant centred with a fixed camera.

    A camera fixed at ``mount_pitch_deg`` (negative = down) at height ``h`` looks at the
    plant's centroid (``target_up_m``) from a horizontal distance
    ``r = (h - target_up) / tan(-pitch)``. Passes whose radius falls outside
    ``[FIXED_MOUNT_MIN_RADIUS_M, FIXED_MOUNT_MAX_RADIUS_M]`` (too close to the canopy, or
    the plant too small) are left out; a mount steeper than 80 deg down leaves none.
    """
    down = -float(mount_pitch_deg)
    if down > FIXED_MOUNT_STEEPEST_DEG or down <= 0.0:
        return []
    passes = []
    for h in pass_alts_m:
        r = (float(h) - target_up_m) / np.tan(np.radians(down))
        if FIXED_MOUNT_MIN_RADIUS_M <= r <= FIXED_MOUNT_MAX_RADIUS_M:
            passes.append((float(h), float(r)))
    return passes

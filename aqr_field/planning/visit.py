"""One plant's visit as flown: its Eq. 4 capture pose, its orbit, and clear legs between them.

The visit starts at the capture pose over the plant (``planning.framing``), takes the
capture frame there, then flies the orbit (``planning.plan_orbit``, planned with the
mission's clearance plus the flight margin, the plant's own canopy included), each leg
made clear by ``planning.legs.clear_path`` (round the orbit's circle, or up, across and
down), in the order that flies least (the nearest clear waypoint next, so each side of
the plant gets both passes before the one crossing over the top), and ends above the
last waypoint at the transit altitude. A waypoint no
clear leg reaches is left out. The visit's cost comes from ``planning.energy``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from aqr_field.field.camera import Camera
from aqr_field.planning.energy import Cost, FlightModel
from aqr_field.planning.framing import FramingPose, frame_pose, plant_size
from aqr_field.planning.legs import Canopies, clear_path
from aqr_field.planning.orbit import OrbitPlan, fixed_mount_passes, plan_orbit
from aqr_field.planning.tour import Visit

__all__ = [
    "CRUISE_FROM_M", "Stop", "VisitPlan", "VisitSettings", "plan_visit", "transit_legs",
    "travel_cost",
]

NEIGHBOUR_REACH_M = 4.0  # canopies this near the orbit's circle can meet its legs
CRUISE_FROM_M = 4.0  # a level transit leg this long flies at the cruise speed


@dataclass(frozen=True)
class Stop:
    """A point to fly to (ENU), the camera there, and which frame to take (None: none)."""

    east: float
    north: float
    up: float
    yaw_deg: float = float("nan")
    pitch_deg: float = -90.0
    frame: str | None = None  # "capture" or "orbit"
    waypoint: int = -1  # the orbit waypoint's index

    @property
    def point(self) -> tuple[float, float, float]:
        return (self.east, self.north, self.up)


@dataclass(frozen=True)
class VisitSettings:
    """What every visit of one flight shares (from the mission and the vehicle)."""

    camera: Camera
    model: FlightModel
    speed_m_s: float
    transit_up_m: float  # this drone's cruising height between visits
    clearance_m: float  # the mission's min_clearance_m
    margin_m: float  # added to the clearance for the flight's tracking and estimate error
    orbit_radius_m: float
    orbit_azimuths: int
    orbit_passes_m: tuple[float, ...]
    yaw_deg: float = 0.0  # the capture frame's yaw (along the rows)
    grid: object = None
    cruise_m_s: float | None = None  # long level legs between visits (None: speed_m_s)
    # a camera fixed to the frame at this pitch (no gimbal): each orbit pass is flown at
    # the radius the mount looks at the plant from (``orbit.fixed_mount_passes``)
    fixed_pitch_deg: float | None = None


@dataclass(frozen=True)
class VisitPlan:
    plant: int
    pose: FramingPose
    stops: list[Stop]
    visit: Visit
    orbit: OrbitPlan | None = None
    skipped: list[int] = field(default_factory=list)  # orbit waypoints no clear leg reaches
    # the plant as mapped when planned (east, north, class_id, sigma_m): the same visit
    # is planned again from it (a resumed run finishing one cut short)
    planned_from: tuple[float, float, int, float] | None = None


def plan_visit(
    plant_id: int,
    east: float,
    north: float,
    class_id: int,
    sigma_m: float,
    prize: float,
    s: VisitSettings,
    canopies: Canopies,
    plants=None,
    orbit: bool = True,
) -> VisitPlan | None:
    """The visit of the plant mapped at (east, north), or None when no capture pose is clear."""
    height, radius = plant_size(east, north, class_id, plants)
    need = s.clearance_m + s.margin_m
    pose = frame_pose(
        s.camera, east, north, class_id, height_m=height, radius_m=radius,
        max_up_m=s.transit_up_m, sigma_m=sigma_m + s.margin_m, clearance_m=need,
        canopies=canopies if canopies.top.size else None, yaw_deg=s.yaw_deg,
    )
    if pose is None:
        return None
    stops = [Stop(pose.east, pose.north, pose.up, pose.yaw_deg, pose.pitch_deg, "capture")]
    plan, skipped = None, []
    if orbit:
        passes = [(s.orbit_radius_m, s.orbit_passes_m)]
        if s.fixed_pitch_deg is not None:
            fixed = fixed_mount_passes(s.orbit_passes_m, height / 2, s.fixed_pitch_deg)
            passes = [(r, (h,)) for h, r in fixed]
        # every leg of the orbit stays within this of the plant: only these canopies matter
        reach = max([r for r, _ in passes], default=s.orbit_radius_m)
        canopies = canopies.within(east, north, reach + NEIGHBOUR_REACH_M)
        rings = [
            plan_orbit(
                (east, north, 0.0), height, _Subset(canopies), radius_m=r,
                n_azimuths=s.orbit_azimuths, pass_alts_m=heights, min_clearance_m=need,
                grid=s.grid, plant_radius_m=radius,
            )
            for r, heights in passes
        ]
        plan = rings[0] if len(rings) == 1 else OrbitPlan(
            (east, north), height / 2, [w for o in rings for w in o.waypoints],
            [d for o in rings for d in o.dropped])
        here = stops[0].point
        left = dict(enumerate(plan.waypoints))
        while left:
            # the cheapest clear way to any waypoint not yet flown (a side of the plant
            # done in both passes before crossing over the top to the other)
            best = None
            for k, wp in left.items():
                target = (wp.east, wp.north, wp.up)
                path = clear_path(here, target, canopies, need, s.transit_up_m, (east, north))
                if path is None:
                    continue
                c = s.model.waypoints([here, *path], s.speed_m_s).time_s
                if best is None or c < best[0] - 1e-9:
                    best = (c, k, path)
            if best is None:
                skipped += sorted(left)
                break
            _, k, path = best
            wp = left.pop(k)
            stops += [Stop(*p) for p in path[:-1]]
            stops.append(Stop(wp.east, wp.north, wp.up, wp.yaw_deg, wp.pitch_deg, "orbit", k))
            here = path[-1]
        if here != stops[0].point:
            stops.append(Stop(here[0], here[1], max(s.transit_up_m, here[2])))
    cost = s.model.waypoints([st.point for st in stops], s.speed_m_s)
    cost += s.model.frame() * sum(st.frame is not None for st in stops)
    visit = Visit(plant_id, prize, stops[0].point, stops[-1].point, cost)
    return VisitPlan(plant_id, pose, stops, visit, plan, skipped,
                     (float(east), float(north), int(class_id), float(sigma_m)))


def transit_legs(a, b, speed_m_s: float, cruise_m_s: float) -> list[tuple[tuple, float]]:
    """Between visits: level at the higher end's height, then straight down (or up first).

    Each leg with its speed: the level leg at ``cruise_m_s`` when it is at least
    ``CRUISE_FROM_M`` long (it is at the transit height, above every canopy, where an
    overshoot meets nothing), every other at ``speed_m_s``.
    """
    a, b = tuple(map(float, a)), tuple(map(float, b))
    level = cruise_m_s if math.hypot(b[0] - a[0], b[1] - a[1]) >= CRUISE_FROM_M else speed_m_s
    if a[2] >= b[2]:
        legs = [((b[0], b[1], a[2]), level), (b, speed_m_s)]
    else:
        legs = [((a[0], a[1], b[2]), speed_m_s), (b, level)]
    out, here = [], a
    for p, v in legs:
        if math.dist(here, p) > 1e-6:
            out.append((p, v))
            here = p
    return out


def travel_cost(
    model: FlightModel, speed_m_s: float, a, b, cruise_m_s: float | None = None
) -> Cost:
    """Between visits (``transit_legs``): each leg stopped at its end."""
    total, here = Cost(), tuple(map(float, a))
    for p, v in transit_legs(a, b, speed_m_s, cruise_m_s or speed_m_s):
        total += model.move(math.hypot(p[0] - here[0], p[1] - here[1]), p[2] - here[2], v)
        here = p
    return total


@dataclass(frozen=True)
class _Subset:
    """Canopies as a plant map (what ``plan_orbit`` reads)."""

    canopies: Canopies

    @property
    def x_m(self) -> np.ndarray:
        return self.canopies.stems[:, 0]

    @property
    def y_m(self) -> np.ndarray:
        return self.canopies.stems[:, 1]

    @property
    def height_m(self) -> np.ndarray:
        return self.canopies.top

    @property
    def canopy_radius_m(self) -> np.ndarray:
        return self.canopies.radius

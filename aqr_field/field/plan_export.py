"""The scout's plan before flight: its route as waypoints, a QGroundControl ``.plan`` and
GeoJSON, so an operator can inspect what will fly in QGroundControl or any GIS tool.

The route comes from the mission's policy package (its Q-table through
``aqr_field.policy.routes.plan_route``) or, when the mission names no package or the
file is not there, from a lawnmower over the grid, and the plan says which.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aqr_field import __version__
from aqr_field.atomic_io import write_atomic
from aqr_field.errors import MissionError, PolicyError
from aqr_field.field.geo import GridMap
from aqr_field.flight.scout_phase import INSPECT_HOVER_S  # the plan hovers as long as the executor
from aqr_field.mission import Mission
from aqr_field.policy.package import load_package
from aqr_field.policy.routes import plan_route

__all__ = [
    "ScoutPlan",
    "Waypoint",
    "build_geojson",
    "build_qgc_plan",
    "plan_scout",
    "write_json_atomic",
]

# MAVLink enums used in the .plan (common.xml)
MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_CHANGE_SPEED = 178
SPEED_TYPE_GROUND = 1
MAV_FRAME_MISSION = 2
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
MAV_AUTOPILOT_PX4 = 12
MAV_TYPE_QUADROTOR = 2


@dataclass(frozen=True)
class Waypoint:
    """One place the scout flies to: a cell centre at the scout altitude."""

    col: int
    row: int
    lat: float
    lon: float
    alt_rel_m: float
    hold_s: float
    step: int  # index of the route step that arrives here (0 = the start cell)


@dataclass(frozen=True)
class ScoutPlan:
    """The scout route of a mission.

    ``route`` is the route kind flown (``value-coverage``, ``greedy``, ``lawnmower``);
    ``source`` says in one line where it came from (package path, or why a lawnmower);
    ``fallback`` is True when a learned route was asked for but no package was found.
    """

    route: str
    source: str
    fallback: bool
    steps: int
    inspects: int
    waypoints: list[Waypoint]


def plan_scout(
    mission: Mission,
    policy: str | Path | None = None,
    route: str | None = None,
    start: tuple[int, int] = (0, 0),
) -> ScoutPlan:
    """Plan the scout route of ``mission`` (pure: reads the package, writes nothing).

    ``policy`` overrides the mission's package path, ``route`` its route kind. A
    package that exists but is broken raises (``PackageError``/``PolicyError``); only a
    missing one falls back to a lawnmower.
    """

    kind = route or mission.scout.route
    grid = mission.grid_map()
    qtable = None
    fallback = False
    if kind == "lawnmower":
        source = "lawnmower over the grid (asked for; no policy used)"
    else:
        path = Path(policy).expanduser() if policy is not None else mission.policy_path
        if path is None:
            source = f"lawnmower: the mission names no policy package to plan '{kind}' from"
            fallback = True
        elif not path.exists():
            source = f"lawnmower: policy package {path} not found (no '{kind}' route)"
            fallback = True
        else:

            package = load_package(path)
            if mismatch := package.grid_problem(mission):
                raise PolicyError(f"{path}: {mismatch}")
            qtable = package.qtable
            source = f"{kind} route from the Q-table of {path}"
        if fallback:
            kind = "lawnmower"
    if not (0 <= start[0] < grid.cols and 0 <= start[1] < grid.rows):
        raise MissionError(f"scout start cell {start} is outside the {grid.cols}x{grid.rows} grid")
    steps = plan_route(kind, qtable, grid.cols, grid.rows, start=start,
                       steps=mission.scout.steps)
    return ScoutPlan(
        route=kind,
        source=source,
        fallback=fallback,
        steps=len(steps),
        inspects=sum(1 for s in steps if s.action == "INSPECT"),
        waypoints=_waypoints(grid, mission.altitudes.scout_m, steps, start),
    )


def _waypoints(grid: GridMap, alt: float, steps: list, start: tuple[int, int]) -> list[Waypoint]:
    """Cell centres in visiting order, one per change of cell; INSPECTs add hover time."""
    cells: list[tuple[int, int, float, int]] = [(start[0], start[1], 0.0, 0)]
    for i, step in enumerate(steps, start=1):
        col, row = int(step.col), int(step.row)
        inspect = step.action == "INSPECT"
        last_col, last_row, hold, first = cells[-1]
        if (col, row) == (last_col, last_row):
            cells[-1] = (col, row, hold + (INSPECT_HOVER_S if inspect else 0.0), first)
        else:
            cells.append((col, row, INSPECT_HOVER_S if inspect else 0.0, i))
    out = []
    for col, row, hold, step_i in cells:
        lat, lon = grid.cell_center(col, row)
        out.append(Waypoint(col, row, float(lat), float(lon), alt, hold, step_i))
    return out


# ---------------------------------------------------------------------------- QGC .plan
def _simple_item(seq: int, command: int, frame: int, params: list, alt: float | None) -> dict:
    item: dict[str, Any] = {
        "type": "SimpleItem",
        "autoContinue": True,
        "command": command,
        "doJumpId": seq,
        "frame": frame,
        "params": params,
    }
    if alt is not None:
        item.update({"Altitude": alt, "AltitudeMode": 1, "AMSLAltAboveTerrain": None})
    return item


def build_qgc_plan(mission: Mission, plan: ScoutPlan) -> dict[str, Any]:
    """A QGroundControl ``.plan`` document: takeoff above home, the cruise speed, one
    NAV_WAYPOINT per route cell at the scout altitude (relative to home), return to
    launch; the geofence polygon, and the field's origin corner (where the simulator
    places the drones) as planned home and as rally point at the scout altitude (the
    return altitude) above home.
    """
    grid = mission.grid_map()
    home = [grid.origin_lat, grid.origin_lon, grid.origin_alt]
    alt = mission.altitudes.scout_m
    items = [
        _simple_item(1, MAV_CMD_NAV_TAKEOFF, MAV_FRAME_GLOBAL_RELATIVE_ALT,
                     [0, 0, 0, None, home[0], home[1], alt], alt),
        # QGC's cruiseSpeed only informs its time estimate; this sets the vehicle's
        _simple_item(2, MAV_CMD_DO_CHANGE_SPEED, MAV_FRAME_MISSION,
                     [SPEED_TYPE_GROUND, mission.speeds.cruise_m_s, -1, 0, 0, 0, 0], None),
    ]
    for wp in plan.waypoints:
        # params: hold s, acceptance radius m, pass radius m, yaw (NaN = keep), lat, lon, alt
        items.append(_simple_item(len(items) + 1, MAV_CMD_NAV_WAYPOINT,
                                  MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                  [wp.hold_s, 0, 0, None, wp.lat, wp.lon, wp.alt_rel_m], alt))
    items.append(_simple_item(len(items) + 1, MAV_CMD_NAV_RETURN_TO_LAUNCH, MAV_FRAME_MISSION,
                              [0, 0, 0, 0, 0, 0, 0], None))
    fence = mission.geofence_area()
    return {
        "fileType": "Plan",
        "version": 1,
        "groundStation": f"aqr-field {__version__}",
        "mission": {
            "version": 2,
            "firmwareType": MAV_AUTOPILOT_PX4,
            "vehicleType": MAV_TYPE_QUADROTOR,
            "cruiseSpeed": mission.speeds.cruise_m_s,
            "hoverSpeed": mission.speeds.cruise_m_s,
            "globalPlanAltitudeMode": 1,
            "plannedHomePosition": home,
            "items": items,
        },
        "geoFence": {
            "version": 2,
            "circles": [],
            "polygons": [{"inclusion": True, "version": 1,
                          "polygon": [[lat, lon] for lat, lon in fence.polygon]}],
        },
        # QGC and MAVSDK read rally points as relative altitude (frame 3): the return's
        # altitude above home, never the ground's AMSL altitude
        "rallyPoints": {"version": 2, "points": [[home[0], home[1], alt]]},
    }


# ---------------------------------------------------------------------------- GeoJSON
def _ring(latlons: list[tuple[float, float]]) -> list[list[float]]:
    """A closed GeoJSON ring ([lon, lat]), counter-clockwise as RFC 7946 asks."""
    ring = [[lon, lat] for lat, lon in latlons]
    area2 = sum(a[0] * b[1] - b[0] * a[1] for a, b in zip(ring, ring[1:] + ring[:1], strict=True))
    if area2 < 0:
        ring.reverse()
    return ring + [ring[0]]


def build_geojson(mission: Mission, plan: ScoutPlan) -> dict[str, Any]:
    """A GeoJSON FeatureCollection: field, grid cells, scout route and waypoints, geofence."""
    grid = mission.grid_map()
    features: list[dict[str, Any]] = [{
        "type": "Feature",
        "geometry": {"type": "Polygon", "coordinates": [_ring(grid.field_corners())]},
        "properties": {"kind": "field", "mission": mission.name, "width_m": grid.width_m,
                       "length_m": grid.length_m, "heading_deg": grid.heading_deg},
    }]
    for row in range(grid.rows):
        for col in range(grid.cols):
            features.append({
                "type": "Feature",
                "geometry": {"type": "Polygon",
                             "coordinates": [_ring(grid.cell_corners(col, row))]},
                "properties": {"kind": "cell", "col": col, "row": row,
                               "index": row * grid.cols + col},
            })
    features.append({
        "type": "Feature",
        "geometry": {"type": "LineString",
                     "coordinates": [[wp.lon, wp.lat] for wp in plan.waypoints]},
        "properties": {"kind": "scout-route", "route": plan.route, "source": plan.source,
                       "steps": plan.steps, "alt_rel_m": mission.altitudes.scout_m},
    })
    for i, wp in enumerate(plan.waypoints):
        features.append({
            "type": "Feature",
            "geometry": {"type": "Point", "coordinates": [wp.lon, wp.lat]},
            "properties": {"kind": "waypoint", "seq": i, "col": wp.col, "row": wp.row,
                           "step": wp.step, "hold_s": wp.hold_s, "alt_rel_m": wp.alt_rel_m},
        })
    fence = mission.geofence_area()
    features.append({
        "type": "Feature",
        "geometry": {"type": "Polygon", "coordinates": [_ring(fence.polygon)]},
        "properties": {"kind": "geofence", "max_alt_m": fence.max_alt_m},
    })
    return {"type": "FeatureCollection", "features": features}


def write_json_atomic(path: str | Path, document: dict[str, Any]) -> Path:
    """Write ``document`` as JSON to ``path`` through a temp file and ``os.replace``, so a
    reader never sees half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, (json.dumps(document, indent=2, allow_nan=False) + "\n").encode())
    return path

"""Is a mission ready to fly? The one validation ``aqr-fly check`` and ``aqr-fly fly`` share.

``check`` used to pass a mission that ``fly`` then refused (no policy package), and a
fence that left part of the route outside passed both until the geofence failsafe cut
the flight short. Both commands now call :func:`check_ready`, so what ``check`` passes
is what ``fly`` will take off with: the package loads and fits the grid, the scout
route, the capture area and every orbit lie inside the fence, under its ceiling.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from aqr_field.errors import MissionError, PackageError
from aqr_field.field.plan_export import ScoutPlan, plan_scout
from aqr_field.flight.executor import preflight_plan
from aqr_field.mission import Mission
from aqr_field.perception.detector import OnnxDetector
from aqr_field.perception.gcp import ground_control_points
from aqr_field.perception.scout_perception import load_scout_detector
from aqr_field.policy.package import PolicyPackage, load_package
from aqr_field.vehicles.fleet import sim_wind_verdict

__all__ = ["Readiness", "check_ready", "fence_problems", "fence_margin_warning"]

# a real vehicle's horizontal position error, 1 sigma, metres: a u-blox M8's 2.5 m CEP
# (SPEC), CEP = 1.1774 sigma for a circular normal
REAL_GPS_SIGMA_M = 2.5 / 1.1774


@dataclass(frozen=True)
class Readiness:
    """What a ready mission flies: its package and scout plan, and notes for the operator."""

    package: PolicyPackage
    plan: ScoutPlan
    detector: OnnxDetector | None = None  # the scout's, loaded (None: scout.detector oracle)
    warnings: list[str] = field(default_factory=list)


def check_ready(
    mission: Mission, route: str | None = None, simulated: bool = True
) -> Readiness:
    """The package, scout plan and warnings of ``mission``; ``MissionError`` (one line per
    problem, each naming the mission file) when it cannot fly as written.

    ``route`` overrides the mission's scout route kind (``fly --route``); ``simulated``
    (a rehearsal, or a mission with simulated vehicles) also weighs the mission's
    simulated wind against the airframe's limit.
    """
    label = str(mission.source) if mission.source is not None else mission.name
    wind_problem, wind_warning = sim_wind_verdict(mission) if simulated else (None, None)
    if wind_problem:
        raise MissionError(f"{label}: {wind_problem}")
    path = mission.policy_path
    if path is None:
        raise MissionError(f"{label}: policy: a mission needs a policy package to fly "
                           "(build one with `aqr-fly train` + `aqr-fly package`)")
    if not path.exists():
        raise MissionError(f"{label}: policy: {path} does not exist; flying needs it (build "
                           "one with `aqr-fly train` + `aqr-fly package`)")
    key = mission.policy_public_key_path
    if key is not None and not key.is_file():
        raise MissionError(f"{label}: policy_public_key: {key} is not a file (the .pub that "
                           "`aqr-fly keygen` writes)")
    try:  # tampered, truncated, not a package; with a key: unsigned or signed by another
        package = load_package(path, public_key=key, require_signature=key is not None)
    except PackageError as err:
        if key is None:
            raise
        raise PackageError(f"policy_public_key {key}: {err}") from None
    problems = preflight_plan(mission, package)
    if problems:
        raise MissionError([f"{label}: {p}" for p in problems])
    detector = load_scout_detector(mission, package)  # a model without a working detector
    ground_control_points(mission)  # ConfigError: field.gcp_file unreadable, an id twice
    plan = plan_scout(mission, route=route)
    problems = fence_problems(mission)
    if problems:
        raise MissionError([f"{label}: {p}" for p in problems])
    warnings = [wind_warning] if wind_warning else []
    if note := fence_margin_warning(mission, simulated):
        warnings.append(note)
    if note := package.other_field_warning(mission):
        warnings.append(note)
    return Readiness(package, plan, detector, warnings)


def fence_problems(mission: Mission) -> list[str]:
    """Where the flight would leave the fence, which the mission loader cannot see.

    The scout route (cell centres, from and back to the origin corner) and the capture
    area lie in the field, which the loader already requires the fence to contain. An
    orbit reaches ``orbit.radius_m`` beyond a plant, so around plants at the field's
    edge it leaves the field: the fence must contain the field grown by that radius.
    """
    grid, fence = mission.grid_map(), mission.geofence_area()
    field_shape = grid.field_shape()
    radius = mission.orbit.radius_m
    rest = fence.outside_part(field_shape.buffer(radius))
    if rest is None:
        return []
    p = rest.representative_point()
    return [
        f"geofence: orbits ({radius:g} m around plants at the field's edge) would leave the "
        f"fence (e.g. at {p.x:.1f} m east, {p.y:.1f} m north of the field's origin); keep "
        f"the fence at least {radius:g} m outside the field"
    ]


def fence_margin_warning(mission: Mission, simulated: bool = True) -> str | None:
    """A fence the orbits clear by less than twice the position error, or None.

    The geofence failsafe acts on the filtered position, which errs by the GPS's error:
    an orbit around a plant at the field's edge flown 0.1 m inside the fence (a 1.3 m
    margin) read 2.2 m outside it and returned the capture drone with half its battery
    left. ``simulated``: the error is the simulated receiver's (``Mission.simulated_gps``:
    white noise and bias), else a u-blox M8's.
    """
    gps = mission.simulated_gps()
    sigma = math.hypot(gps.sigma_m, gps.bias_sigma_m) if simulated else REAL_GPS_SIGMA_M
    grid, fence = mission.grid_map(), mission.geofence_area()
    gap = fence.shape.exterior.distance(grid.field_shape())
    radius = mission.orbit.radius_m
    need = radius + 2.0 * sigma
    if gap >= need:
        return None
    source = "sim.gps" if simulated else "a u-blox M8's 2.5 m CEP"
    return (f"geofence: the fence comes {gap:.1f} m from the field, {gap - radius:.1f} m beyond "
            f"the orbits ({radius:g} m), inside twice the position error (2 x {sigma:.1f} m, "
            f"{source}): a stray fix trips the geofence failsafe and cuts the flight short; "
            f"keep it at least {math.ceil(need * 10) / 10:.1f} m outside the field")

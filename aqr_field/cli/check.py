"""``aqr-fly check MISSION.yaml [--json]``: validate a mission and summarise what it will fly.

Exit 0 when the mission can fly as written (warnings, e.g. a battery estimate short of
the reserve, are printed but do not fail it), 2 when it cannot, with one line per
problem. The validation is ``fly``'s own (``aqr_field.readiness``): a mission ``check``
passes is one ``fly`` takes off with.
A vehicle whose estimated flight (``planning.energy``) cannot keep the battery
reserve is one such problem.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

from rich.table import Table

from aqr_field.cli.argtypes import whole_number
from aqr_field.cli.terminal import make_console
from aqr_field.errors import AqrError, MissionError
from aqr_field.flight.capture_tour import PLAN_MARGIN_FRAC
from aqr_field.mission import Mission, load_mission
from aqr_field.perception.frames import describe_source
from aqr_field.planning.energy import (
    PX4_FIXED_VISIT_S,
    PX4_VISIT_S,
    RETURN_MARGIN,
    Cost,
    FlightModel,
    Px4FlightModel,
)
from aqr_field.planning.orbit import fixed_mount_passes
from aqr_field.readiness import Readiness, check_ready
from aqr_field.vehicles.base import PX4_ALTITUDE_DRIFT_M


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "check",
        help="validate a mission file and print its summary and flight estimate",
        description="Validate MISSION.yaml and print the field, grid, altitudes, geofence, "
        "vehicles, policy and an estimated flight time and battery use. Exit 0 if "
        "valid, 2 if not.",
    )
    p.add_argument("mission", metavar="MISSION.yaml", help="mission file")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument(
        "--orbits",
        type=whole_number(0),
        default=None,
        metavar="N",
        help="orbital inspections to budget for (default: the mission's capture.top_k)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:

    try:
        mission = load_mission(args.mission)
        ready = check_ready(mission)
    except AqrError as err:
        if args.json:  # scripts get JSON on stdout too; the dispatcher prints the lines
            problems = err.problems if isinstance(err, MissionError) else [str(err)]
            print(json.dumps({"file": str(args.mission), "valid": False,
                              "problems": problems}, indent=2))
        raise
    summary = summarise(mission, ready, orbits=args.orbits)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        _print_tables(summary)
    for warning in summary["warnings"]:
        print(f"warning: {warning}", file=sys.stderr)
    if summary["problems"]:
        raise MissionError([f"{args.mission}: {p}" for p in summary["problems"]])
    return 0


def altitude_drift_m(mission: Mission) -> float:
    """The height-drift margin the capture vehicles' orbits keep: PX4's for MAVSDK ones."""
    px4 = any(v.backend == "mavsdk" for v in mission.vehicles if v.flies_capture)
    return PX4_ALTITUDE_DRIFT_M if px4 else 0.0


def summarise(mission: Mission, ready: Readiness, orbits: int | None = None) -> dict[str, Any]:
    """Everything ``check`` reports, as plain JSON-ready data."""

    grid = mission.grid_map()
    fence = mission.geofence_area()
    warnings = list(ready.warnings)
    policy = {"path": str(mission.policy_path), "exists": True,
              "status": f"ok ({ready.package.signature})"}
    plan = ready.plan

    drift = altitude_drift_m(mission)
    least = mission.safety.min_agl_m + drift
    low = [h for h in mission.altitudes.orbit_passes_m if h < least]
    if low:
        why = f" + {drift:g} m for PX4's height drift" if drift else ""
        warnings.append(
            f"orbit: pass(es) at {', '.join(f'{h:g}' for h in low)} m are flown at "
            f"{least:g} m above the ground (safety.min_agl_m {mission.safety.min_agl_m:g} m"
            f"{why})"
        )
    cam = mission.scout.camera
    scout: dict[str, Any] = {
        "detector": mission.scout.detector,
        "camera": describe_source(cam.source) if mission.scout.detector == "model" else None,
        "frame": f"{cam.width}x{cam.height}, HFOV {cam.hfov_deg:g} deg, pitch "
        f"{cam.pitch_deg:g} deg, every {cam.period_s:g} s",
    }
    if mission.scout.detector == "oracle":
        warnings.append("scout.detector: oracle is the simulator's proximity sensor "
                        "(training and comparison); a real scout maps nothing with it")
    detector = ready.detector
    if detector is not None:
        scout["model"] = {
            "input_size": list(detector.input_size),
            "classes": [detector.names[i] for i in sorted(detector.names)],
            "bytes": detector.model_bytes,
        }
        envelope = trained_envelope(detector.metadata)
        if envelope is not None:
            scout["model"]["trained_for"] = envelope
            outside = _outside_envelope(mission, envelope)
            if outside:
                warnings.append(outside)
    for v in mission.vehicles:
        if v.flies_capture and v.backend == "mavsdk" and v.fixed_pitch_deg is None:
            warnings.append(
                f"orbit: {v.name} is declared with a gimbal (camera_mount: gimbal): on a "
                "vehicle without one (PX4 SITL's quad) the camera stays at -90 deg and every "
                "orbit frame looks straight down; declare camera_mount: fixed and its "
                "mount_pitch_deg"
            )
        if v.flies_capture and v.fixed_pitch_deg is not None:
            # a typical mature plant (1.2 m): its centroid at 0.6 m
            fixed = fixed_mount_passes(mission.orbit_pass_heights(drift), 0.6, v.fixed_pitch_deg)
            if not fixed:
                warnings.append(
                    f"orbit: skipped: {v.name}'s camera is fixed at {v.fixed_pitch_deg:g} deg, "
                    "no orbit pass keeps a plant in view (a gimbal, or a mount at -30 to -60 "
                    "deg, makes orbits possible)"
                )
            else:
                warnings.append(
                    f"orbit: {v.name}'s camera is fixed at {v.fixed_pitch_deg:g} deg: passes "
                    + ", ".join(f"{h:g} m at radius {r:.1f} m" for h, r in fixed)
                    + " (for a 1.2 m plant)"
                )
    estimate = estimate_flight(mission, plan, orbits=orbits)
    problems = [_battery_problem(mission, v, estimate) for v in estimate["vehicles"]
                if not v["fits_reserve"]]

    f = mission.field
    return {
        "mission": mission.name,
        "file": str(mission.source),
        "valid": True,
        "field": {
            "kind": "bounds" if f.bounds is not None else "corner",
            "origin": [grid.origin_lat, grid.origin_lon],
            "heading_deg": grid.heading_deg,
            "width_m": round(grid.width_m, 2),
            "length_m": round(grid.length_m, 2),
            "area_m2": round(grid.area_m2, 1),
            "area_ha": round(grid.area_m2 / 10_000, 4),
            "ground_alt_amsl_m": f.ground_alt_amsl_m,
            "corners": [list(c) for c in grid.field_corners()],
        },
        "grid": {"cols": grid.cols, "rows": grid.rows,
                 "cell_width_m": round(grid.cell_width_m, 2),
                 "cell_length_m": round(grid.cell_length_m, 2)},
        "capture_grid": {"cols": mission.capture_grid.cols, "rows": mission.capture_grid.rows,
                         "top_k": mission.capture.top_k},
        "altitudes": mission.altitudes.model_dump(),
        "speeds": mission.speeds.model_dump(),
        "geofence": {
            "kind": "polygon" if mission.geofence.polygon is not None else "margin",
            "margin_m": None if mission.geofence.polygon is not None
            else (15.0 if mission.geofence.margin_m is None else mission.geofence.margin_m),
            "vertices": len(fence.polygon),
            "max_alt_m": fence.max_alt_m,
            "area_ha": round(_polygon_area_m2(fence.polygon_enu) / 10_000, 4),
        },
        "battery": mission.battery.model_dump(),
        "safety": mission.safety.model_dump(),
        "vehicles": [v.model_dump() for v in mission.vehicles],
        "policy": policy,
        "scout_detector": scout,
        "output": str(mission.output_dir),
        "scout_route": {"route": plan.route, "source": plan.source, "steps": plan.steps,
                        "waypoints": len(plan.waypoints),
                        "distance_m": round(estimate["scout"]["route_m"], 1)},
        "estimate": estimate,
        "warnings": warnings,
        "problems": problems,
    }


def trained_envelope(metadata: dict[str, str]) -> dict[str, list[float]] | None:
    """The altitudes and ground sample distance a detector says it was trained for (its
    ``altitudes_m`` and ``gsd_m_per_px`` metadata, written by ``detector train``)."""
    try:
        return {key: [float(v) for v in json.loads(metadata[key])]
                for key in ("altitudes_m", "gsd_m_per_px")}
    except (KeyError, ValueError, TypeError):
        return None


def _outside_envelope(mission: Mission, envelope: dict[str, list[float]]) -> str | None:
    """A warning when the scout's frames have a ground sample distance the detector was
    not trained for (altitude and camera together: m per pixel at nadir)."""
    cam = mission.scout.camera
    altitude = mission.altitudes.scout_m
    gsd = altitude * 2 * math.tan(math.radians(cam.hfov_deg) / 2) / cam.width
    lo, hi = envelope["gsd_m_per_px"]
    if lo * 0.999 <= gsd <= hi * 1.001:
        return None
    a_lo, a_hi = envelope["altitudes_m"]
    return (f"scout.detector: frames at {altitude:g} m with this camera are {gsd * 100:.2f} "
            f"cm/px; the model was trained for {lo * 100:.2f}-{hi * 100:.2f} cm/px "
            f"({a_lo:g}-{a_hi:g} m with its training camera): expect fewer and worse boxes")


def _battery_problem(mission, v: dict, estimate: dict) -> str:
    """What does not fit, and what to change, in one line."""
    b = mission.battery
    need_min = v["battery_frac"] * b.capacity_min / (1.0 - b.reserve_frac)
    fixes = [f"battery.capacity_min >= {math.ceil(need_min)}"]
    if v["role"] in ("scout", "both"):
        fixes.append("fewer scout.steps")
    if v["role"] in ("capture", "both"):
        fixes.append("fewer orbits (--orbits)" if mission.capture.policy == "planner"
                     else "fewer capture.steps")
    fixes.append("a smaller field or a lower battery.reserve_frac")
    return (f"battery: {v['name']} needs about {v['battery_frac']:.0%} of a "
            f"{b.capacity_min:g}-min battery and cannot keep the {b.reserve_frac:.0%} reserve; "
            f"set {', or '.join(fixes)}")


def _polygon_area_m2(xy) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * abs(sum(x[i] * y[i - 1] - x[i - 1] * y[i] for i in range(len(x))))


def estimate_flight(mission, plan, orbits: int | None = None) -> dict[str, Any]:
    """Flight time and battery share per vehicle from ``planning.energy``'s model.

    The scout flies its route through the cell centres (a pass-through cost per waypoint,
    a stop where it inspects, INSPECT hovers), home at the field's origin corner. The
    capture planner flies visits (capture frame + orbit, ``NOMINAL_HOP_M`` apart) until
    the battery left is the reserve, the planning margin and the return: as many as fit,
    or ``orbits``; the ``dqn`` policy flies ``capture.steps`` subgrid steps and ``orbits``
    (default ``top_k``) orbits.
    """
    grid = mission.grid_map()
    alt, sp = mission.altitudes, mission.speeds
    model = FlightModel.for_mission(mission)
    rtl = alt.scout_m

    # scout: take off, fly to the first cell, the route, INSPECT hovers, home, land
    pts = [grid.cell_center_enu(w.col, w.row) for w in plan.waypoints]
    route_m = sum(math.dist(a, b) for a, b in zip(pts, pts[1:], strict=False))
    hold_s = sum(w.hold_s for w in plan.waypoints)
    scout = model.takeoff(alt.scout_m) + model.leg(math.dist((0.0, 0.0), pts[0]), sp.cruise_m_s)
    # the scout passes through cells at speed, but stops in the cells it inspects
    for a, b, w in zip(pts, pts[1:], plan.waypoints[1:], strict=False):
        scout += model.scout_leg(math.dist(a, b), sp.cruise_m_s, stop=w.hold_s > 0)
    scout += model.hover(hold_s)
    # a 'both' vehicle goes on to capture from the route's end: no return in between
    scout_return = model.return_home(math.dist(pts[-1], (0.0, 0.0)), rtl, rtl)
    scout_on = scout
    scout += scout_return

    centre = grid.field_to_enu(grid.width_m / 2, grid.length_m / 2)
    to_centre = math.dist((0.0, 0.0), (float(centre[0]), float(centre[1])))
    visit = _nominal_visit(mission, model)
    planner = mission.capture.policy == "planner"
    fit = 1  # visits the battery allows (the planner needs at least one)
    if planner:
        # a 'both' vehicle starts its capture with what the scout flight left
        both = any(v.role == "both" for v in mission.vehicles)
        start = (Cost() if both else model.takeoff(alt.capture_m))
        start += model.leg(to_centre, sp.capture_m_s)
        back = model.return_home(to_centre, alt.capture_m, rtl)
        usable = (1.0 - mission.battery.reserve_frac - PLAN_MARGIN_FRAC
                  - RETURN_MARGIN * back.frac - start.frac - (scout_on.frac if both else 0.0))
        fit = max(int(usable // visit.frac), 0)
        orbits = fit if orbits is None else min(orbits, fit)
        capture = start + visit * orbits + back
    else:
        orbits = mission.capture.top_k if orbits is None else orbits
        side = math.ceil(math.sqrt(mission.capture.top_k))
        step_m = 0.5 * (side * grid.cell_width_m / mission.capture_grid.cols
                        + side * grid.cell_length_m / mission.capture_grid.rows)
        capture = model.takeoff(alt.scout_m) + model.leg(to_centre, sp.cruise_m_s)
        capture += model.vertical(alt.capture_m - alt.scout_m)
        capture += (model.leg(step_m, sp.capture_m_s) + model.frame()) * mission.capture.steps
        capture += visit * orbits + model.return_home(to_centre, alt.capture_m, rtl)

    usable = 1.0 - mission.battery.reserve_frac
    vehicles = []
    for v in mission.vehicles:
        if v.flies_scout and v.flies_capture:
            c = scout_on + capture
        else:
            c = (scout if v.flies_scout else Cost()) + (capture if v.flies_capture else Cost())
        vehicles.append({"name": v.name, "role": v.role, "time_s": round(c.time_s, 1),
                         "time_min": round(c.time_s / 60.0, 1), "battery_frac": round(c.frac, 3),
                         "fits_reserve": c.frac <= usable and (fit > 0 or not v.flies_capture)})
    return {
        "is_estimate": True,
        "scout": {"time_s": round(scout.time_s, 1), "battery_frac": round(scout.frac, 3),
                  "return_s": round(scout_return.time_s, 1),
                  "route_m": route_m, "inspect_hover_s": hold_s},
        "capture": {"time_s": round(capture.time_s, 1), "battery_frac": round(capture.frac, 3),
                    "policy": mission.capture.policy, "steps": mission.capture.steps,
                    "orbits": orbits, "orbit_s": round(visit.time_s, 1)},
        "vehicles": vehicles,
        "assumptions": [
            f"planning.energy's battery and time model ({_fitted_on(model)}), the "
            f"mission's wind {model.wind_m_s:g} m/s",
            "home and landing at the field's origin corner",
            (f"the planner visits as many plants as the battery allows ({orbits}), each a "
             f"capture frame and an orbit, {NOMINAL_HOP_M:g} m apart"
             if planner else f"{mission.capture.steps} DQN steps and {orbits} orbits"),
        ],
    }


def _fitted_on(model: FlightModel) -> str:
    if isinstance(model, Px4FlightModel):
        return "PX4 SITL's fitted take-off, cell and frame costs: the vehicles fly PX4"
    return "fitted to the built-in simulator's flights"


NOMINAL_HOP_M = 4.0  # between visited plants: a cluster's plants are a row or two apart


def _nominal_visit(mission, model: FlightModel) -> Cost:
    """One visit: hop from the last plant, the capture frame, the orbit's passes, back up;
    on PX4, the mean visit PX4 SITL flew (``planning.energy.PX4_VISIT_S``; with a fixed
    camera, one orbit pass: ``PX4_FIXED_VISIT_S``)."""
    if isinstance(model, Px4FlightModel):
        fixed = any(v.fixed_pitch_deg is not None for v in mission.vehicles if v.flies_capture)
        return model.hover(PX4_FIXED_VISIT_S if fixed else PX4_VISIT_S)
    n, r = mission.orbit.azimuths, mission.orbit.radius_m
    up = mission.altitudes.capture_m
    ring = [(r * math.sin(2 * math.pi * k / n), r * math.cos(2 * math.pi * k / n))
            for k in range(n)]
    points = [(0.0, 0.0, up)]
    for i, h in enumerate(mission.orbit_pass_heights(altitude_drift_m(mission))):
        points += [(e, nn, h) for e, nn in (ring if i % 2 == 0 else ring[::-1])]
    points.append((*points[-1][:2], up))
    speed = mission.speeds.capture_m_s
    return (model.leg(NOMINAL_HOP_M, speed) + model.frame()
            + model.orbit(points[1:-1], speed) + model.waypoints(
                [points[0], points[1]], speed) + model.waypoints(points[-2:], speed))


def _print_tables(s: dict[str, Any]) -> None:

    f, g, a, sp = s["field"], s["grid"], s["altitudes"], s["speeds"]
    t = Table(title=f"mission {s['mission']}  ({s['file']})", show_header=False,
              title_justify="left")
    t.add_column("", style="bold")
    t.add_column("")
    shape = (f"lat/lon box from {f['origin'][0]:.6f}, {f['origin'][1]:.6f}"
             if f["kind"] == "bounds" else
             f"corner {f['origin'][0]:.6f}, {f['origin'][1]:.6f}, rows at "
             f"{f['heading_deg']:g} deg")
    t.add_row("field", shape)
    t.add_row("size", f"{f['width_m']:.1f} m x {f['length_m']:.1f} m = {f['area_ha']:.2f} ha "
                      f"(ground {f['ground_alt_amsl_m']:g} m AMSL)")
    t.add_row("scout grid", f"{g['cols']} x {g['rows']} cells of {g['cell_width_m']:.2f} m x "
                            f"{g['cell_length_m']:.2f} m")
    c = s["capture_grid"]
    t.add_row("capture subgrid", f"{c['cols']} x {c['rows']} over the top-{c['top_k']} region")
    t.add_row("altitudes", f"scout {a['scout_m']:g} m, capture {a['capture_m']:g} m, orbit "
                           f"passes {', '.join(f'{h:g}' for h in a['orbit_passes_m'])} m "
                           "(above ground)")
    t.add_row("speeds", f"cruise {sp['cruise_m_s']:g} m/s, capture {sp['capture_m_s']:g} m/s, "
                        f"climb {sp['climb_m_s']:g} m/s")
    fence = s["geofence"]
    how = (f"field + {fence['margin_m']:g} m margin" if fence["kind"] == "margin"
           else f"polygon of {fence['vertices']} vertices")
    t.add_row("geofence", f"{how} ({fence['area_ha']:.2f} ha), ceiling {fence['max_alt_m']:g} m")
    b = s["battery"]
    t.add_row("battery", f"{b['capacity_min']:g} min, keep {b['reserve_frac']:.0%} for return")
    for v in s["vehicles"]:
        link = v["connection"] or "built-in simulator"
        t.add_row(f"vehicle {v['name']}", f"{v['role']}, {v['backend']} ({link})")
    p = s["policy"]
    t.add_row("policy", f"{p['path'] or '-'}: {p['status']}")
    d = s["scout_detector"]
    if d["detector"] == "model":
        model = d.get("model")
        what = (f"ONNX {model['input_size'][0]}x{model['input_size'][1]}, classes "
                f"{', '.join(model['classes'])}" if model else "the package's (not checked: "
                "no package yet)")
        t.add_row("scout detector", f"model: {what}; camera {d['camera']}, {d['frame']}")
    else:
        t.add_row("scout detector", "oracle: the simulator's proximity sensor (8 m / 14 m)")
    r = s["scout_route"]
    t.add_row("scout route", f"{r['route']}: {r['steps']} steps, {r['waypoints']} waypoints, "
                             f"{r['distance_m']:.0f} m")
    t.add_row("runs under", s["output"])
    console = make_console()
    console.print(t)

    e = s["estimate"]
    est = Table(title="estimated flight (an estimate, not a measurement)", title_justify="left",
                caption="assumes: " + "; ".join(e["assumptions"]), caption_justify="left")
    for col in ("vehicle", "role", "time", "battery", "reserve kept"):
        est.add_column(col)
    for v in e["vehicles"]:
        est.add_row(v["name"], v["role"], f"{v['time_min']:.1f} min", f"{v['battery_frac']:.0%}",
                    "yes" if v["fits_reserve"] else "[red]no[/red]")
    console.print(est)

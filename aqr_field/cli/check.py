"""``aqr-fly check MISSION.yaml [--json]``: validate a mission and summarise what it will fly.

Exit 0 when the mission can fly as written (warnings, e.g. a battery estimate short of
the reserve, are printed but do not fail it), 2 when it cannot, with one line per
problem. The validation is ``fly``'s own (``aqr_field.readiness``): a mission ``check``
passes is one ``fly`` takes off with.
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
from aqr_field.mission import Mission, load_mission
from aqr_field.perception.frames import describe_source
from aqr_field.planning.orbit import fixed_mount_passes
from aqr_field.readiness import Readiness, check_ready

# dwell per capture action and per orbit frame: turn to the plant, settle, trigger
CAPTURE_DWELL_S = 1.0
ORBIT_FRAME_DWELL_S = 1.0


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
    return 0


def summarise(mission: Mission, ready: Readiness, orbits: int | None = None) -> dict[str, Any]:
    """Everything ``check`` reports, as plain JSON-ready data."""

    grid = mission.grid_map()
    fence = mission.geofence_area()
    warnings = list(ready.warnings)
    policy = {"path": str(mission.policy_path), "exists": True,
              "status": f"ok ({ready.package.signature})"}
    plan = ready.plan

    low = [h for h in mission.altitudes.orbit_passes_m if h < mission.safety.min_agl_m]
    if low:
        warnings.append(
            f"orbit: pass(es) at {', '.join(f'{h:g}' for h in low)} m are flown at "
            f"safety.min_agl_m ({mission.safety.min_agl_m:g} m above the ground)"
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
    for v in mission.vehicles:
        if v.flies_capture and v.fixed_pitch_deg is not None:
            # a typical mature plant (1.2 m): its centroid at 0.6 m
            fixed = fixed_mount_passes(mission.orbit_pass_heights(), 0.6, v.fixed_pitch_deg)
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
    for v in estimate["vehicles"]:
        if not v["fits_reserve"]:
            warnings.append(
                f"battery: {v['name']} needs about {v['battery_frac']:.0%} of a "
                f"{mission.battery.capacity_min:g}-min battery, leaving less than the "
                f"{mission.battery.reserve_frac:.0%} reserve"
            )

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
    }


def _polygon_area_m2(xy) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * abs(sum(x[i] * y[i - 1] - x[i - 1] * y[i] for i in range(len(x))))


def estimate_flight(mission, plan, orbits: int | None = None) -> dict[str, Any]:
    """Flight time and battery share per vehicle from distances and the mission's speeds.

    An estimate: straight legs at constant speed (no acceleration, no wind), home at
    the field's origin corner, and ``orbits`` orbital inspections (default ``top_k``).
    """
    grid = mission.grid_map()
    alt, sp = mission.altitudes, mission.speeds
    orbits = mission.capture.top_k if orbits is None else orbits

    # scout: climb, fly to the first cell, the route, INSPECT hovers, home, descend
    pts = [grid.cell_center_enu(w.col, w.row) for w in plan.waypoints]
    route_m = sum(math.dist(a, b) for a, b in zip(pts, pts[1:], strict=False))
    to_first, back = math.dist((0.0, 0.0), pts[0]), math.dist(pts[-1], (0.0, 0.0))
    hold_s = sum(w.hold_s for w in plan.waypoints)
    scout_s = (2 * alt.scout_m / sp.climb_m_s + (to_first + route_m + back) / sp.cruise_m_s
               + hold_s)

    # capture: to the field centre and back, capture steps over a region of about
    # sqrt(top_k) x sqrt(top_k) scout cells cut into the capture subgrid, and orbits
    centre = grid.field_to_enu(grid.width_m / 2, grid.length_m / 2)
    transit_m = 2 * math.dist((0.0, 0.0), (float(centre[0]), float(centre[1])))
    side = math.ceil(math.sqrt(mission.capture.top_k))
    step_m = 0.5 * (side * grid.cell_width_m / mission.capture_grid.cols
                    + side * grid.cell_length_m / mission.capture_grid.rows)
    capture_steps_s = mission.capture.steps * (step_m / sp.capture_m_s + CAPTURE_DWELL_S)
    orbit_s = _orbit_time_s(mission)
    capture_s = (2 * alt.capture_m / sp.climb_m_s + transit_m / sp.cruise_m_s
                 + capture_steps_s + orbits * orbit_s)

    usable = 1.0 - mission.battery.reserve_frac
    vehicles = []
    for v in mission.vehicles:
        t = (scout_s if v.flies_scout else 0.0) + (capture_s if v.flies_capture else 0.0)
        frac = t / 60.0 / mission.battery.capacity_min
        vehicles.append({"name": v.name, "role": v.role, "time_s": round(t, 1),
                         "time_min": round(t / 60.0, 1), "battery_frac": round(frac, 3),
                         "fits_reserve": frac <= usable})
    return {
        "is_estimate": True,
        "scout": {"time_s": round(scout_s, 1), "route_m": route_m,
                  "inspect_hover_s": hold_s},
        "capture": {"time_s": round(capture_s, 1), "steps": mission.capture.steps,
                    "orbits": orbits, "orbit_s": round(orbit_s, 1)},
        "vehicles": vehicles,
        "assumptions": [
            "straight legs at the mission's speeds, no acceleration, no wind",
            "home and landing at the field's origin corner",
            f"capture region about {side}x{side} scout cells; one subgrid move and "
            f"{CAPTURE_DWELL_S:g} s dwell per capture step",
            f"{orbits} orbital inspection(s) of {len(mission.altitudes.orbit_passes_m)} passes "
            f"x {mission.orbit.azimuths} frames, {ORBIT_FRAME_DWELL_S:g} s per frame",
        ],
    }


def _orbit_time_s(mission) -> float:
    """One orbit: descend to each pass, go round the azimuths, climb back to capture height."""
    n, r = mission.orbit.azimuths, mission.orbit.radius_m
    sp, alt = mission.speeds, mission.altitudes
    chord = 2 * r * math.sin(math.pi / n)
    per_pass = (r + (n - 1) * chord) / sp.capture_m_s + n * ORBIT_FRAME_DWELL_S
    heights = [alt.capture_m, *mission.orbit_pass_heights(), alt.capture_m]
    vertical = sum(abs(b - a) for a, b in zip(heights, heights[1:], strict=False))
    return len(alt.orbit_passes_m) * per_pass + vertical / sp.climb_m_s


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

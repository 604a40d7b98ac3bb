"""``aqr-fly plan MISSION.yaml --qgc out.plan --geojson out.geojson``: the scout plan as files
an operator can open in QGroundControl or any GIS tool before flying."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from aqr_field.errors import ConfigError
from aqr_field.field.plan_export import build_geojson, build_qgc_plan, plan_scout, write_json_atomic
from aqr_field.mission import load_mission

ROUTES = ("value-coverage", "greedy", "lawnmower")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "plan",
        help="export the scout route as a QGroundControl .plan and GeoJSON",
        description="Plan the scout route of MISSION.yaml (from its policy package, or a "
        "lawnmower when there is none) and write it as a QGroundControl .plan (waypoints "
        "at the scout altitude, geofence, rally point) and/or GeoJSON (field, grid cells, "
        "route, waypoints, geofence).",
    )
    p.add_argument("mission", metavar="MISSION.yaml", help="mission file")
    p.add_argument("--qgc", type=Path, metavar="OUT.plan", help="write a QGroundControl plan")
    p.add_argument("--geojson", type=Path, metavar="OUT.geojson", help="write GeoJSON")
    p.add_argument("--policy", type=Path, metavar="PKG.aqrpkg",
                   help="policy package to plan from (default: the mission's policy)")
    p.add_argument("--route", choices=ROUTES, default=None,
                   help="route kind (default: the mission's scout.route)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:

    outputs = [(flag, path) for flag, path in (("--qgc", args.qgc), ("--geojson", args.geojson))
               if path is not None]
    for flag, path in outputs:
        if path.is_dir():
            raise ConfigError(f"{flag} {path}: is a folder; give a file name")
    if args.qgc is not None and args.geojson is not None and \
            args.qgc.resolve() == args.geojson.resolve():
        raise ConfigError(f"--qgc and --geojson both name {args.qgc}")
    if args.policy is not None and not args.policy.exists():
        raise ConfigError(f"--policy {args.policy}: no such file")

    mission = load_mission(args.mission)
    plan = plan_scout(mission, policy=args.policy, route=args.route)
    documents = {"--qgc": build_qgc_plan, "--geojson": build_geojson}
    built = [(flag, path, documents[flag](mission, plan)) for flag, path in outputs]

    print(f"mission {mission.name}: {plan.route} route, {plan.steps} steps, "
          f"{len(plan.waypoints)} waypoints at {mission.altitudes.scout_m:g} m")
    print(f"route source: {plan.source}")
    if plan.fallback:
        print(f"warning: {plan.source}", file=sys.stderr)
    for flag, path, doc in built:
        try:
            write_json_atomic(path, doc)
        except OSError as err:
            raise ConfigError(f"{flag} {path}: cannot write ({err.strerror or err})") from None
        print(f"wrote {path}")
    if not built:
        print("nothing written: give --qgc OUT.plan and/or --geojson OUT.geojson")
    return 0

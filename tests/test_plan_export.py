"""``aqr-fly plan``: the scout route as a QGroundControl .plan that MAVSDK's own importer
reads back, and as GeoJSON whose cells and route sit where the grid says."""

from __future__ import annotations

import asyncio
import json
from itertools import pairwise
from pathlib import Path

import numpy as np
import pytest
import yaml
from pymap3d.vincenty import vdist
from test_package import make_run_folder

from aqr_field.cli import main
from aqr_field.field.geo import Geofence
from aqr_field.field.plan_export import (
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_NAV_RETURN_TO_LAUNCH,
    MAV_CMD_NAV_TAKEOFF,
    MAV_CMD_NAV_WAYPOINT,
    build_qgc_plan,
    plan_scout,
)
from aqr_field.mission import load_mission
from aqr_field.policy.package import build_package

MISSIONS = Path(__file__).resolve().parents[1] / "missions"


def mission_copy(tmp_path: Path, name: str = "demo", **changes) -> Path:
    """A shipped mission copied into tmp_path, its policy pointing at ``policy.aqrpkg`` there."""
    data = yaml.safe_load((MISSIONS / f"{name}.yaml").read_text())
    data["policy"] = "policy.aqrpkg"
    data["output"] = "runs"
    data.update(changes)
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def make_package(tmp_path: Path, cols: int = 10, rows: int = 10) -> Path:
    run = make_run_folder(tmp_path / "train", seed=7, cols=cols, rows=rows)
    out = tmp_path / "policy.aqrpkg"
    build_package(run / "qtable.json", run / "capture.npz", out)
    return out


# ---------------------------------------------------------------- route source
def test_no_package_falls_back_to_a_lawnmower_and_says_so(tmp_path, capsys):
    path = mission_copy(tmp_path)
    qgc, geo = tmp_path / "out.plan", tmp_path / "out.geojson"
    assert main(["plan", str(path), "--qgc", str(qgc), "--geojson", str(geo)]) == 0
    out, err = capsys.readouterr()
    assert "lawnmower" in out and "not found" in out
    assert "warning: lawnmower: policy package" in err
    assert qgc.exists() and geo.exists()
    plan = json.loads(qgc.read_text())
    cells = {(w["col"], w["row"]) for w in _waypoint_features(geo)}
    assert len(cells) == 100  # the lawnmower covers the whole grid
    assert len(plan["mission"]["items"]) == len(_waypoint_features(geo)) + 3


def test_package_route_comes_from_its_q_table(tmp_path):
    make_package(tmp_path)
    mission = load_mission(mission_copy(tmp_path))
    plan = plan_scout(mission)
    assert not plan.fallback and plan.route == "value-coverage"
    assert "Q-table of" in plan.source and str(tmp_path / "policy.aqrpkg") in plan.source
    lawn = plan_scout(mission, route="lawnmower")
    assert lawn.route == "lawnmower"
    # value-coverage starts where the table's value says, not in lawnmower order
    assert [(w.col, w.row) for w in plan.waypoints] != [(w.col, w.row) for w in lawn.waypoints]


def test_package_with_another_grid_is_refused(tmp_path, capsys):
    make_package(tmp_path, cols=9, rows=10)
    path = mission_copy(tmp_path)
    out_file = tmp_path / "x.plan"
    assert main(["plan", str(path), "--qgc", str(out_file)]) == 2
    err = capsys.readouterr().err
    assert "9x10" in err and "10x10" in err and "Traceback" not in err
    assert not out_file.exists()


def test_tampered_package_is_refused_not_replaced_by_a_lawnmower(tmp_path, capsys):
    pkg = make_package(tmp_path)
    pkg.write_bytes(pkg.read_bytes()[:-40] + b"\0" * 40)
    out_file = tmp_path / "x.plan"
    assert main(["plan", str(mission_copy(tmp_path)), "--qgc", str(out_file)]) == 2
    assert "error:" in capsys.readouterr().err
    assert not out_file.exists()


def test_bad_mission_writes_nothing(tmp_path, capsys):
    path = mission_copy(tmp_path, vehicles=[{"name": "a", "role": "both", "backend": "px4"}])
    out_file, geo = tmp_path / "x.plan", tmp_path / "x.geojson"
    assert main(["plan", str(path), "--qgc", str(out_file), "--geojson", str(geo)]) == 2
    assert "vehicles[0].backend" in capsys.readouterr().err
    assert not out_file.exists() and not geo.exists()


def test_output_that_is_a_folder_is_refused(tmp_path, capsys):
    assert main(["plan", str(mission_copy(tmp_path)), "--qgc", str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err


def test_rewrite_is_atomic_and_leaves_no_temp_files(tmp_path):
    path = mission_copy(tmp_path)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    qgc = out_dir / "scout.plan"
    qgc.write_text("old")
    assert main(["plan", str(path), "--qgc", str(qgc)]) == 0
    assert json.loads(qgc.read_text())["fileType"] == "Plan"
    assert [p.name for p in out_dir.iterdir()] == ["scout.plan"]


# ---------------------------------------------------------------- the .plan
def test_qgc_plan_items_are_cell_centres_at_scout_altitude(tmp_path):
    mission = load_mission(mission_copy(tmp_path, "rotated_field"))
    plan = plan_scout(mission)
    doc = build_qgc_plan(mission, plan)
    assert (doc["fileType"], doc["version"]) == ("Plan", 1)
    items = doc["mission"]["items"]
    grid = mission.grid_map()
    assert items[0]["command"] == MAV_CMD_NAV_TAKEOFF
    assert items[0]["params"][4:7] == [grid.origin_lat, grid.origin_lon, 15.0]
    assert items[1]["command"] == MAV_CMD_DO_CHANGE_SPEED and items[1]["params"][1] == 5.0
    assert items[-1]["command"] == MAV_CMD_NAV_RETURN_TO_LAUNCH
    assert [i["doJumpId"] for i in items] == list(range(1, len(items) + 1))
    wps = items[2:-1]
    assert len(wps) == len(plan.waypoints)
    for item, wp in zip(wps, plan.waypoints, strict=True):
        assert item["command"] == MAV_CMD_NAV_WAYPOINT and item["frame"] == 3
        lat, lon, alt = item["params"][4:7]
        assert alt == 15.0 and item["Altitude"] == 15.0
        assert grid.cell_of(lat, lon) == (wp.col, wp.row)
    # consecutive waypoints of a lawnmower-style sweep are one cell (10.5 m or 7.5 m) apart
    steps = [float(vdist(*a["params"][4:6], *b["params"][4:6])[0]) for a, b in pairwise(wps)]
    assert all(min(abs(s - 10.5), abs(s - 7.5)) < 0.01 for s in steps)
    home = doc["mission"]["plannedHomePosition"]
    assert home == [grid.origin_lat, grid.origin_lon, 1000.0]
    fence = doc["geoFence"]["polygons"][0]
    assert fence["inclusion"] is True and len(fence["polygon"]) == 4
    assert doc["rallyPoints"]["points"] == [[home[0], home[1], 15.0]]  # relative, not AMSL


async def _import_and_upload_with_mavsdk(plan_path: Path):
    """MAVSDK's own QGC importer, on a system reached over loopback UDP from a second
    MAVSDK instance acting as the autopilot (as MAVSDK's system tests do); the imported
    items are then uploaded to that autopilot's MissionRawServer."""
    from mavsdk.asyncio import Configuration, Mavsdk
    from mavsdk.asyncio.component_type import ComponentType
    from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
    from mavsdk.asyncio.plugins.mission_raw_server import MissionRawServerAsync

    from sim_backend.mavlink_autopilot import free_udp_port

    port = free_udp_port()
    autopilot = Mavsdk(Configuration.create_with_component_type(ComponentType.AUTOPILOT))
    ground = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    server = stream = None
    try:
        await ground.add_any_connection(f"udpin://127.0.0.1:{port}")
        await autopilot.add_any_connection(f"udpout://127.0.0.1:{port}")
        server = MissionRawServerAsync(await autopilot.server_component())
        stream = server.subscribe_incoming_mission()
        incoming = asyncio.ensure_future(stream.__anext__())
        system = await ground.first_autopilot(10.0)
        assert system is not None, "the MAVSDK autopilot peer did not appear"
        mission_raw = MissionRawAsync(system)
        data = await mission_raw.import_qgroundcontrol_mission(str(plan_path))
        await mission_raw.upload_mission(data.mission_items)
        result, received = await incoming
        return data, result, received
    finally:
        if stream is not None:
            await stream.aclose()
        if server is not None:
            server.destroy()
        autopilot.destroy()
        ground.destroy()


def test_mavsdk_imports_the_plan_and_an_autopilot_accepts_it(tmp_path):
    path = mission_copy(tmp_path, "px4_sitl")
    qgc = tmp_path / "scout.plan"
    assert main(["plan", str(path), "--qgc", str(qgc)]) == 0
    doc = json.loads(qgc.read_text())
    data, result, received = asyncio.run(
        asyncio.wait_for(_import_and_upload_with_mavsdk(qgc), timeout=30))
    items = data.mission_items
    assert len(items) == len(doc["mission"]["items"])
    assert [it.command for it in items] == [i["command"] for i in doc["mission"]["items"]]
    assert items[1].param2 == pytest.approx(5.0)  # DO_CHANGE_SPEED to the cruise speed
    for it, want in zip(items[2:-1], doc["mission"]["items"][2:-1], strict=True):
        assert it.frame == 3 and it.z == pytest.approx(15.0)
        assert it.x == round(want["params"][4] * 1e7) and it.y == round(want["params"][5] * 1e7)
    assert len(data.geofence_items) == len(doc["geoFence"]["polygons"][0]["polygon"])
    assert len(data.rally_items) == 1
    rally = data.rally_items[0]  # relative altitude, as QGC and MAVSDK read it: not AMSL
    assert rally.frame == 3 and rally.z == pytest.approx(doc["mission"]["items"][0]["params"][6])
    assert result.name == "SUCCESS"
    assert [(it.command, it.x, it.y) for it in received.mission_items] == \
        [(it.command, it.x, it.y) for it in items]


# ---------------------------------------------------------------- GeoJSON
def _features(path: Path, kind: str) -> list[dict]:
    doc = json.loads(path.read_text())
    assert doc["type"] == "FeatureCollection"
    return [f for f in doc["features"] if f["properties"]["kind"] == kind]


def _waypoint_features(path: Path) -> list[dict]:
    return [f["properties"] for f in _features(path, "waypoint")]


def _signed_area(ring: list[list[float]]) -> float:
    return 0.5 * sum(a[0] * b[1] - b[0] * a[1] for a, b in pairwise(ring))


@pytest.mark.parametrize("name", ["demo", "rotated_field"])
def test_geojson_cells_route_and_fence(tmp_path, name):
    path = mission_copy(tmp_path, name)
    geo = tmp_path / "out.geojson"
    assert main(["plan", str(path), "--geojson", str(geo), "--route", "lawnmower"]) == 0
    mission = load_mission(path)
    grid = mission.grid_map()
    cells = _features(geo, "cell")
    assert len(cells) == 100
    for f in cells:
        p = f["properties"]
        assert p["index"] == p["row"] * 10 + p["col"]
        ring = f["geometry"]["coordinates"][0]
        assert ring[0] == ring[-1] and len(ring) == 5
        assert _signed_area(ring) > 0  # counter-clockwise, RFC 7946
        lon, lat = np.mean(ring[:-1], axis=0)  # [lon, lat] order
        assert grid.cell_of(lat, lon) == (p["col"], p["row"])
        # the ring's sides are one cell long, measured geodesically
        side = float(vdist(ring[0][1], ring[0][0], ring[1][1], ring[1][0])[0])
        assert side == pytest.approx(grid.cell_width_m, abs=0.02)
    (route,) = _features(geo, "scout-route")
    assert route["geometry"]["type"] == "LineString"
    assert route["properties"]["route"] == "lawnmower"
    (fence_f,) = _features(geo, "geofence")
    fence = Geofence.from_polygon(grid, [(lat, lon) for lon, lat in
                                         fence_f["geometry"]["coordinates"][0][:-1]], 40.0)
    lons, lats = np.array(route["geometry"]["coordinates"]).T
    e, n, _ = grid.geodetic_to_enu(lats, lons)
    assert fence.contains_enu(e, n).all()

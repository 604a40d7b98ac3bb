"""Mission schema: the shipped missions load, derived geometry is right, bad values are named."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import yaml
from pymap3d.vincenty import vdist

from aqr_field.errors import MissionError
from aqr_field.mission import load_mission, parse_connection_url

MISSIONS = Path(__file__).resolve().parents[1] / "missions"


@pytest.mark.parametrize("path", sorted(MISSIONS.glob("*.yaml")), ids=lambda p: p.name)
def test_shipped_missions_load(path):
    mission = load_mission(path)
    grid = mission.grid_map()
    assert grid.cols * grid.rows == 100
    assert mission.vehicle_for("scout") and mission.vehicle_for("capture")
    assert mission.source == path.resolve()


def test_demo_paths_resolve_relative_to_the_mission_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the cwd must not matter
    mission = load_mission(MISSIONS / "demo.yaml")
    assert mission.policy_path == (MISSIONS.parent / "policies" / "demo.aqrpkg").resolve()
    assert mission.output_dir == (MISSIONS.parent / "runs" / "demo").resolve()
    assert mission.resolve("/abs/x") == Path("/abs/x")


def test_demo_grid_origin_and_ground_altitude():
    mission = load_mission(MISSIONS / "demo.yaml")
    grid = mission.grid_map()
    b = mission.field.bounds
    assert (grid.origin_lat, grid.origin_lon) == (b.lat_min, b.lon_min)
    assert grid.origin_alt == mission.field.ground_alt_amsl_m


def test_margin_geofence_is_the_field_grown_by_the_margin():
    mission = load_mission(MISSIONS / "rotated_field.yaml")
    fence = mission.geofence_area()
    grid = mission.grid_map()
    margin = mission.geofence.margin_m
    # fence corner 0 lies margin*sqrt(2) from the field's origin corner, diagonally outward
    d = float(vdist(*fence.polygon[0], grid.origin_lat, grid.origin_lon)[0])
    assert d == pytest.approx(margin * np.sqrt(2), abs=0.05)
    # a point 1 m inside the fence edge is inside, 1 m beyond it is outside
    e, n = grid.field_to_enu(np.array([-margin + 1, -margin - 1]), np.array([30.0, 30.0]))
    assert fence.contains_enu(e, n).tolist() == [True, False]
    assert fence.contains_enu(float(e[0]), float(n[0]), 39.0) is True
    assert fence.contains_enu(float(e[0]), float(n[0]), 41.0) is False
    assert fence.distance_inside_m(float(e[0]), float(n[0])) == pytest.approx(1.0, abs=1e-6)
    assert fence.distance_inside_m(float(e[1]), float(n[1])) == pytest.approx(-1.0, abs=1e-6)


def _write(tmp_path: Path, data: dict) -> Path:
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _demo() -> dict:
    return yaml.safe_load((MISSIONS / "demo.yaml").read_text())


def test_explicit_polygon_geofence(tmp_path):
    data = _demo()
    b = data["field"]["bounds"]
    d = 0.0005
    data["geofence"] = {"max_alt_m": 30, "polygon": [
        [b["lat_min"] - d, b["lon_min"] - d], [b["lat_min"] - d, b["lon_max"] + d],
        [b["lat_max"] + d, b["lon_max"] + d], [b["lat_max"] + d, b["lon_min"] - d]]}
    mission = load_mission(_write(tmp_path, data))
    fence = mission.geofence_area()
    assert fence.max_alt_m == 30 and len(fence.polygon) == 4
    e, n = mission.grid_map().cell_center_enu(5, 5)
    assert fence.contains_enu(e, n)


def test_polygon_that_misses_the_field_is_refused(tmp_path):
    data = _demo()
    b = data["field"]["bounds"]
    data["geofence"] = {"max_alt_m": 30, "polygon": [
        [b["lat_min"], b["lon_min"]], [b["lat_min"], b["lon_max"]],
        [b["lat_min"] + 0.0001, b["lon_max"]]]}
    with pytest.raises(MissionError, match=r"geofence\.polygon: does not contain the field"):
        load_mission(_write(tmp_path, data))


def test_every_problem_is_reported_at_once(tmp_path):
    data = _demo()
    data["altitudes"]["scout_m"] = -3
    data["vehicles"][1]["backend"] = "px4"
    data["speeds"]["cruise"] = 5
    with pytest.raises(MissionError) as info:
        load_mission(_write(tmp_path, data))
    problems = info.value.problems
    assert len(problems) == 3
    assert all(p.startswith(f"{tmp_path / 'm.yaml'}: ") for p in problems)
    assert any("altitudes.scout_m: input should be greater than 0 (got -3)" in p for p in problems)
    assert any("vehicles[1].backend:" in p for p in problems)
    assert any("speeds.cruise: unknown key; did you mean 'cruise_m_s'?" in p for p in problems)


@pytest.mark.parametrize(
    "url,expected",
    [
        ("udpin://0.0.0.0:14540", {"scheme": "udpin", "host": "0.0.0.0", "port": 14540}),
        ("udpout://192.168.1.12:14550", {"scheme": "udpout", "host": "192.168.1.12",
                                         "port": 14550}),
        ("tcpout://localhost:5760", {"scheme": "tcpout", "host": "localhost", "port": 5760}),
        ("serial:///dev/ttyACM0:57600", {"scheme": "serial", "device": "/dev/ttyACM0",
                                         "baud": 57600}),
        ("serial_flowcontrol:///dev/ttyUSB1:921600", {"scheme": "serial_flowcontrol",
                                                      "device": "/dev/ttyUSB1", "baud": 921600}),
    ],
)
def test_connection_urls_accepted(url, expected):
    assert parse_connection_url(url) == expected


@pytest.mark.parametrize(
    "url", ["udp://:14540", "udpin://0.0.0.0", "udpin://0.0.0.0:70000", "udpout://:14550",
            "udpin://:14540", "udpin://localhost:14540", "udpin://[::1]:14540",
            "serial:///dev/ttyACM0", "serial:///dev/ttyACM0:9x", "http://x:1", "14540"],
)
def test_connection_urls_refused(url):
    with pytest.raises(ValueError):
        parse_connection_url(url)


# ---------------------------------------------------------------- fence polygons (shapely)
def _fence_case(tmp_path, polygon) -> Path:
    data = _demo()
    data["geofence"] = {"max_alt_m": 30, "polygon": polygon}
    return _write(tmp_path, data)


def _box(d: float = 0.0005) -> list[list[float]]:
    b = _demo()["field"]["bounds"]
    return [[b["lat_min"] - d, b["lon_min"] - d], [b["lat_min"] - d, b["lon_max"] + d],
            [b["lat_max"] + d, b["lon_max"] + d], [b["lat_max"] + d, b["lon_min"] - d]]


def test_a_repeated_fence_vertex_is_refused_by_name(tmp_path):
    box = _box()
    polygon = [box[0], box[1], box[1], box[2], box[3]]
    with pytest.raises(MissionError, match=r"geofence\.polygon: vertices \[1\] and \[2\] are "
                                           r"the same point"):
        load_mission(_fence_case(tmp_path, polygon))


def test_a_self_intersecting_fence_is_refused(tmp_path):
    box = _box()
    bowtie = [box[0], box[2], box[1], box[3]]  # diagonals: the edges cross at the centre
    with pytest.raises(MissionError) as info:
        load_mission(_fence_case(tmp_path, bowtie))
    (line,) = info.value.problems
    assert "geofence.polygon: the fence's edges cross each other at" in line
    # the crossing is the field's centre: 104 m x 78 m field, 0.0005 deg margins alike
    mission = load_mission(_fence_case(tmp_path, _box()))
    grid = mission.grid_map()
    east, north = map(float, re.search(r"at ([\d.]+) m east, ([\d.]+) m north", line).groups())
    assert east == pytest.approx(grid.width_m / 2, abs=0.2)
    assert north == pytest.approx(grid.length_m / 2, abs=0.2)


def test_a_fence_notched_into_the_field_is_refused(tmp_path):
    b = _demo()["field"]["bounds"]
    box = _box()
    mid_lon = (b["lon_min"] + b["lon_max"]) / 2
    notch = [box[0], box[1], box[2], [box[2][0], mid_lon + 0.0001],
             [(b["lat_min"] + b["lat_max"]) / 2, mid_lon],  # reaches into the field
             [box[3][0], mid_lon - 0.0001], box[3]]
    with pytest.raises(MissionError, match=r"geofence\.polygon: does not contain the field "
                                           r"\(\d+ m\^2 of it is outside"):
        load_mission(_fence_case(tmp_path, notch))


def test_a_flat_fence_is_refused(tmp_path):
    b = _demo()["field"]["bounds"]
    line = [[b["lat_min"], b["lon_min"]], [b["lat_max"], b["lon_max"]],
            [(b["lat_min"] + b["lat_max"]) / 2, (b["lon_min"] + b["lon_max"]) / 2]]
    with pytest.raises(MissionError, match=r"geofence\.polygon: "):
        load_mission(_fence_case(tmp_path, line))


# ---------------------------------------------------------------- what the loader reads
def test_the_loader_refuses_devices_and_fifos_without_reading(tmp_path):
    import os

    with pytest.raises(MissionError, match=r"/dev/zero: not a regular file"):
        load_mission("/dev/zero")
    fifo = tmp_path / "m.yaml"
    os.mkfifo(fifo)  # opening it for reading would block until a writer came
    with pytest.raises(MissionError, match=r"m\.yaml: not a regular file"):
        load_mission(fifo)


def test_the_loader_refuses_a_file_over_the_cap(tmp_path):
    from aqr_field.mission import MAX_FILE_BYTES

    path = tmp_path / "big.yaml"
    path.write_bytes(b"#" * (MAX_FILE_BYTES + 1))
    with pytest.raises(MissionError, match=r"over the 1048576-byte limit; a mission file is a"):
        load_mission(path)

"""Valid-but-unusual fields a new user writes: near the antimeridian or a pole, tiny cells.

Each nonsensical one is refused at load with one line naming the field and the problem
(``aqr-fly check`` exits 2); each sensible neighbour of it still loads, its geometry
checked against pymap3d from the field's corner.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pymap3d
import pytest
import yaml

from aqr_field.cli import main
from aqr_field.cli.inspect_cmd import grid_axes
from aqr_field.errors import MissionError
from aqr_field.mission import load_mission
from aqr_field.policy.package import build_package, load_package
from aqr_field.readiness import fence_margin_warning
from aqr_field.vehicles.fleet import _home_positions

MISSIONS = Path(__file__).resolve().parents[1] / "missions"


def _corner_mission(tmp_path: Path, lat: float, lon: float, heading: float,
                    width: float = 105.0, length: float = 75.0, **sections) -> Path:
    data = yaml.safe_load((MISSIONS / "rotated_field.yaml").read_text())
    data["field"] = {"corner": {"lat": lat, "lon": lon}, "heading_deg": heading,
                     "width_m": width, "length_m": length, "ground_alt_amsl_m": 1800}
    data["policy"] = str(MISSIONS.parent / "policies" / "demo.aqrpkg")
    data.update(sections)
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _only_problem(path: Path) -> str:
    with pytest.raises(MissionError) as info:
        load_mission(path)
    assert len(info.value.problems) == 1
    return info.value.problems[0]


def test_a_field_across_the_antimeridian_is_refused(tmp_path, capsys):
    # Fiji: 75 m east of a corner 0.0005 deg (53 m) west of 180 deg runs 22 m past it
    path = _corner_mission(tmp_path, -16.5, 179.9995, 90.0)
    problem = _only_problem(path)
    assert problem.startswith(f"{path}: field: the field crosses the antimeridian")
    assert main(["check", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "antimeridian" in err[0]
    # the same field turned to run west, away from 180 deg, is fine, and in the right place
    mission = load_mission(_corner_mission(tmp_path, -16.5, 179.9995, 270.0))
    lat, lon = mission.grid_map().field_corners()[2]  # 75 m west, 105 m north of the corner
    e, n, _ = pymap3d.geodetic2enu(lat, lon, 1800, -16.5, 179.9995, 1800)
    assert (e, n) == pytest.approx((-75.0, 105.0), abs=1e-6)


def test_a_margin_fence_across_the_antimeridian_is_refused(tmp_path):
    # the field ends 6 m short of 180 deg; its 15 m margin would not
    data = yaml.safe_load((MISSIONS / "demo.yaml").read_text())
    data["field"]["bounds"] = {"lat_min": -16.5, "lon_min": 179.99894,
                               "lat_max": -16.4993, "lon_max": 179.99994}
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(data))
    assert "geofence.margin_m: the fence crosses the antimeridian" in _only_problem(path)
    data["geofence"]["margin_m"] = 5.0  # stops 1 m short of it
    path.write_text(yaml.safe_dump(data))
    lons = [lon for _, lon in load_mission(path).geofence_area().polygon]
    assert max(lons) < 180.0 and min(lons) > 179.998


def test_an_explicit_fence_across_the_antimeridian_is_refused(tmp_path):
    d = 0.0003
    corner_lat, corner_lon = -16.5, 179.9985  # the field ends 0.5 m west of 180 deg
    polygon = [[corner_lat - d, corner_lon - d], [corner_lat - d, -179.9998],
               [corner_lat + 0.0012, -179.9998], [corner_lat + 0.0012, corner_lon - d]]
    path = _corner_mission(tmp_path, corner_lat, corner_lon, 0.0, width=159.5, length=110.0,
                           geofence={"polygon": polygon, "max_alt_m": 40})
    problem = _only_problem(path)
    assert "geofence.polygon: the fence crosses the antimeridian" in problem


@pytest.mark.parametrize("lat,heading,pole", [(89.9995, 350.0, "North"), (89.9995, 0.0, "North"),
                                              (-89.9995, 170.0, "South")])
def test_a_field_over_a_pole_is_refused(tmp_path, lat, heading, pole):
    # 0.0005 deg is 56 m from the pole: a 75 m field running towards it goes over it
    # (heading 0: the pole on its west edge)
    problem = _only_problem(_corner_mission(tmp_path, lat, 10.0, heading))
    assert f"field: the field reaches the {pole} Pole" in problem
    # 45 m long, it stops 10 m short: its fence (15 m margin) does not; one of 5 m does
    with pytest.raises(MissionError, match="geofence.margin_m: the fence reaches the"):
        load_mission(_corner_mission(tmp_path, lat, 10.0, heading, length=45.0))
    grid = load_mission(_corner_mission(tmp_path, lat, 10.0, heading, length=45.0,
                                        geofence={"margin_m": 5, "max_alt_m": 40})).grid_map()
    assert max(abs(la) for la, _ in grid.field_corners()) < 90.0


def test_a_box_up_to_the_pole_is_refused_as_such(tmp_path):
    # it was refused as "geofence: cell (7, 0) at 15 m is outside the fence"
    data = yaml.safe_load((MISSIONS / "demo.yaml").read_text())
    data["field"]["bounds"] = {"lat_min": 89.9993, "lon_min": 0.0, "lat_max": 90.0,
                               "lon_max": 60.0}
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(data))
    assert "field: the field reaches the North Pole" in _only_problem(path)


def test_cells_smaller_than_the_plant_spacing_are_refused(tmp_path, capsys):
    # an 8 m x 6 m plot cut 10 x 10: cells of 0.8 m x 0.6 m, which flew 1,683 m of
    # wandering to a low-battery landing with nothing mapped
    path = _corner_mission(tmp_path, 7.7, 36.8, 127.0, width=8.0, length=6.0)
    problem = _only_problem(path)
    assert problem == (f"{path}: grid: cells of 0.80 m x 0.60 m are smaller than the 1.5 m "
                       "between coffee plants; this 8 m x 6 m field takes at most cols: 5, "
                       "rows: 4")
    assert main(["check", str(path)]) == 2
    assert "grid: cells of 0.80 m" in capsys.readouterr().err
    # the grid it names loads: cells of 1.6 m x 1.5 m
    data = yaml.safe_load(path.read_text())
    data["grid"] = {"cols": 5, "rows": 4}
    data["capture"]["top_k"] = 5
    path.write_text(yaml.safe_dump(data))
    grid = load_mission(path).grid_map()
    assert (grid.cell_width_m, grid.cell_length_m) == pytest.approx((1.6, 1.5))


@pytest.mark.parametrize("lat,lon,heading", [(-21.2, -45.0, 30.0), (4.6, -75.6, 127.0),
                                             (7.7, 36.8, 270.0), (12.7, 108.0, 0.0)])
def test_rotated_fields_in_both_hemispheres_load_where_pymap3d_puts_them(
        tmp_path, lat, lon, heading):
    grid = load_mission(_corner_mission(tmp_path, lat, lon, heading)).grid_map()
    h = np.radians(heading)
    for (clat, clon), (u, v) in zip(grid.field_corners(),
                                    [(0, 0), (105, 0), (105, 75), (0, 75)], strict=True):
        want = pymap3d.enu2geodetic(u * np.cos(h) + v * np.sin(h),
                                    v * np.cos(h) - u * np.sin(h), 0.0, lat, lon, 1800)
        assert (clat, clon) == pytest.approx(want[:2], abs=1e-9)


def _tight_fence_mission(tmp_path: Path, margin: float) -> Path:
    # a 60 m x 45 m block at 127 deg in Ethiopia with the fence `margin` metres out
    return _corner_mission(tmp_path, 7.7, 36.8, 127.0, width=60.0, length=45.0,
                           geofence={"margin_m": margin, "max_alt_m": 40})


def test_check_warns_of_a_fence_inside_the_gps_error_of_the_orbits(tmp_path, capsys):
    # 1.3 m out, the orbits (1.2 m) pass 0.1 m inside it: flown, a filtered fix 2.2 m
    # outside tripped the geofence failsafe and returned the capture drone early
    path = _tight_fence_mission(tmp_path, 1.3)
    assert fence_margin_warning(load_mission(path)) == (
        "geofence: the fence comes 1.3 m from the field, 0.1 m beyond the orbits (1.2 m), "
        "inside twice the position error (2 x 1.8 m, sim.gps): a stray fix trips the "
        "geofence failsafe and cuts the flight short; keep it at least 4.9 m outside the field")
    assert main(["check", str(path)]) == 0  # flyable: a warning, not a refusal
    assert "warning: geofence: the fence comes 1.3 m" in capsys.readouterr().err
    # a real vehicle's receiver errs more: 2 x 2.1 m
    assert "at least 5.5 m" in fence_margin_warning(load_mission(path), simulated=False)
    assert fence_margin_warning(load_mission(_tight_fence_mission(tmp_path, 4.9))) is None


@pytest.mark.parametrize("margin,inside_m", [(4.8, 2 * np.hypot(1.0, 1.5)), (15.0, 10.0),
                                             (2.0, 4.0)])
def test_simulated_homes_stand_twice_the_gps_error_inside_the_fence(tmp_path, margin, inside_m):
    # half the 4.8 m margin out (2.4 m from the fence) a take-off fix tripped the fence
    mission = load_mission(_tight_fence_mission(tmp_path, margin))
    fence = mission.geofence_area()
    homes = _home_positions(mission, 3)
    assert [fence.distance_inside_m(e, n) for e, n in homes] == pytest.approx([inside_m] * 3)
    assert len({(round(e, 3), round(n, 3)) for e, n in homes}) == 3


def test_a_grid_the_package_was_not_trained_for_says_how_to_get_one(tmp_path, capsys):
    # a 14 m x 300 m strip cut 2 x 20 with the demo's 10 x 10 table: it said only
    # "policy: the Q-table is 10x10, the mission grid 2x20"
    path = _corner_mission(tmp_path, -21.2, -45.0, 45.0, width=14.0, length=300.0,
                           grid={"cols": 2, "rows": 20})
    plan = tmp_path / "out.plan"
    for argv in (["check", str(path)], ["plan", str(path), "--qgc", str(plan)]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1
        assert err[0].endswith(
            "policy: the Q-table is 10x10 (demo.aqrpkg), the mission grid 2x20: train a table "
            "for this grid (aqr-fly train --mission m.yaml --out runs/NAME, then aqr-fly "
            "package --from-run runs/NAME --detector MODEL.onnx --out NAME.aqrpkg)")
    assert not plan.exists()


def test_inspect_names_a_rotated_fields_axes_by_their_bearings(tmp_path, capsys):
    # the heatmap said "column (east)", "row (north)" for a field whose rows run at 25 deg
    from test_package import make_run_folder

    run = make_run_folder(tmp_path / "runs", seed=5)
    axes = {}
    for mission in ("rotated_field", "demo"):
        out = tmp_path / f"{mission}.aqrpkg"
        build_package(run / "qtable.json", run / "capture.npz", out,
                      field_mission=MISSIONS / f"{mission}.yaml", run_dir=run)
        axes[mission] = grid_axes(load_package(out))
        assert main(["inspect", str(out), "--png", str(tmp_path / f"{mission}.png")]) == 0
        assert f"max_a Q ({axes[mission][1]} up)" in " ".join(capsys.readouterr().out.split())
    assert axes == {"rotated_field": ("across the rows, bearing 115 deg",
                                      "along the rows, bearing 25 deg"),
                    "demo": ("east", "north")}


def test_a_two_column_tables_figure_is_wide_enough_for_its_title(tmp_path):
    # 2 columns made a 2.2 in figure whose title and legend were cut off at both sides
    import matplotlib.image
    from test_package import make_run_folder

    run = make_run_folder(tmp_path / "runs", seed=2, cols=2, rows=20)
    out = tmp_path / "strip.aqrpkg"
    build_package(run / "qtable.json", run / "capture.npz", out, run_dir=run)
    assert main(["inspect", str(out), "--png", str(tmp_path / "strip.png")]) == 0
    assert matplotlib.image.imread(tmp_path / "strip.png").shape[1] >= 600  # 5 in at 120 dpi


def test_the_scout_flies_its_route_over_small_cells_not_circles_around_it(tmp_path):
    # a 12 m x 9 m plot cut 5 x 5: cells of 2.4 m x 1.8 m, under the GPS's error. The
    # scout aimed 6.2 m past each centre (its braking distance) and had to pass within
    # 0.8 m of it: it flew 269 m for a route of 84 m (home, 24 cell centres, home)
    from exec_support import fly, write_small_mission

    path = write_small_mission(tmp_path, scout_steps=25, capture_steps=2)
    path.write_text(path.read_text().replace(
        "  bounds: {lat_min: -20.54000, lon_min: -47.40100, lat_max: -20.53964, "
        "lon_max: -47.40052}",
        "  corner: {lat: -20.54, lon: -47.401}\n  heading_deg: 0\n  width_m: 12\n"
        "  length_m: 9"))
    mission = load_mission(path)
    grid = mission.grid_map()
    assert (grid.cell_width_m, grid.cell_length_m) == pytest.approx((2.4, 1.8))
    summary, fleet, _ = fly(path, tmp_path / "run")
    events = [json.loads(line) for line in (tmp_path / "run" / "journal.jsonl").open()]
    home = next(e["home"]["enu"] for e in events
                if e["ev"] == "ready" and e["vehicle"] == "scout")
    cells = [tuple(e["planned"]) for e in events if e["ev"] == "scout_step"]
    assert len(cells) >= 20
    centres = [home, *(grid.cell_center_enu(c, r) for c, r in cells), home]
    route_m = sum(math.dist(a, b) for a, b in zip(centres[:-1], centres[1:], strict=True))
    scout = summary["vehicles"]["scout"]
    assert scout["landed"] and scout["inside_fence"]
    assert scout["distance_m"] < 1.8 * route_m, (scout["distance_m"], route_m)


def test_a_package_from_a_run_trained_for_a_mission_records_that_field(tmp_path, capsys):
    # trained with --mission and packaged --from-run, it recorded no field: no warning
    # when flown on another field, and inspect labelled the rotated grid east/north
    run, pkg = tmp_path / "run", tmp_path / "rot.aqrpkg"
    rotated = MISSIONS / "rotated_field.yaml"
    assert main(["train", "--episodes", "2", "--out", str(run), "--quiet",
                 "--mission", str(rotated)]) == 0
    assert (run / "mission.yaml").read_bytes() == rotated.read_bytes()
    assert main(["package", "--from-run", str(run), "--out", str(pkg)]) == 0
    package = load_package(pkg)
    assert package.manifest["field"]["mission"] == "rotated-field"
    assert package.manifest["field"]["field"]["heading_deg"] == 25
    assert grid_axes(package)[1] == "along the rows, bearing 25 deg"
    demo = load_mission(MISSIONS / "demo.yaml")
    assert "was trained for the field of mission 'rotated-field'" in (
        package.other_field_warning(demo))
    assert package.other_field_warning(load_mission(rotated)) is None

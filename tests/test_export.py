"""`aqr-fly export`: the sick-plant list, read back by readers other than its writers.

CSV by the csv module, KML by ElementTree, GeoJSON by json, the GeoPackage by sqlite3
against the spec's required tables and by GDAL (pyogrio). A run killed after its scout
mapped the field and resumed lists the same plants under the same ids as the run
flown whole.
"""

from __future__ import annotations

import csv
import json
import shutil
import sqlite3
import struct
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from exec_support import fly, write_small_mission
from test_planner_resume import Killed, _camera_model, _frames, _killing_journal

from aqr_field.cli import main
from aqr_field.export.formats import COLUMNS
from aqr_field.field.planting import DEFAULT_PLANT_SPACING_M, DEFAULT_ROW_SPACING_M, Planting
from aqr_field.flight.journal import read_journal
from aqr_field.mission import load_mission
from sim_backend.plantation import generate_plantation

KML = "{http://www.opengis.net/kml/2.2}"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("export")
    path = write_small_mission(folder, policy="planner", scout_steps=10, capacity_min=8.0,
                               detector="model", detector_model=_camera_model())
    fly(path, folder / "whole")
    whole = read_journal(folder / "whole" / "journal.jsonl")
    orbiting = [e["plant"] for e in whole if e["ev"] == "visit_start" and e["orbit_waypoints"]]
    ids = [f["frame_id"] for f in _frames(whole)]
    at = ids.index(next(i for i in ids if i.startswith(f"orbit-m{orbiting[1]:05d}"))) + 2
    mp = pytest.MonkeyPatch()
    mp.setattr("aqr_field.flight.executor.Journal", _killing_journal(at))
    with pytest.raises(Killed):
        fly(path, folder / "run")
    mp.undo()
    fly(path, folder / "run", resume=True)
    for run in ("whole", "run"):  # as `aqr-fly rehearse` leaves it
        shutil.copy(path, folder / run / "mission.yaml")
    return folder


def _export(run, fmt, capsys) -> str:
    out = run / f"plants.{fmt}"
    assert main(["export", str(run), "--format", fmt, "--out", str(out), "--force"]) == 0
    assert "sick plants" in capsys.readouterr().out
    return str(out)


def _csv_rows(path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def test_csv_lists_each_mapped_positive_once_with_row_plant_and_frames(runs, capsys):
    run = runs / "whole"
    rows = _csv_rows(_export(run, "csv", capsys))
    refined = [e for e in read_journal(run / "journal.jsonl") if e["ev"] == "map_refined"][-1]
    positives = {f"m{p['id']:05d}": p for p in refined["plants"] if p["class"] != "healthy"}
    assert rows and list(rows[0]) == list(COLUMNS)
    assert sorted(r["id"] for r in rows) == sorted(positives)  # each positive, once
    mission = load_mission(run / "mission.yaml")
    grid = mission.grid_map()
    planting = Planting(DEFAULT_ROW_SPACING_M, DEFAULT_PLANT_SPACING_M, grid.width_m,
                        grid.length_m)
    index = {json.loads(line)["frame_id"]: json.loads(line)
             for line in (run / "dataset" / "index.jsonl").read_text().splitlines()}
    for r in rows:
        p = positives[r["id"]]
        e, n, _ = grid.geodetic_to_enu(float(r["lat"]), float(r["lon"]))
        assert np.hypot(e - p["enu"][0], n - p["enu"][1]) < 0.01  # lat/lon is the mapped point
        u, v = grid.enu_to_field(e, n)
        row, plant = planting.row_and_plant(u, v)
        assert (int(r["row"]), int(r["plant"])) == (int(row), int(plant))
        assert r["class"] == p["class"]
        frames = [f for f in r["frames"].split(";") if f]
        assert all(f in index and index[f]["source"] in ("capture", "orbit") for f in frames)
    visited = {e["plant"] for e in read_journal(run / "journal.jsonl") if e["ev"] == "visit_done"}
    for r in rows:
        if int(r["id"][1:]) in visited:  # a visited plant's own capture frame shows it
            assert f"visit-{r['id']}" in r["frames"].split(";")
            assert float(r["best_aqr"]) > 2.0


def test_ids_rows_and_positions_are_the_same_after_a_resume(runs, capsys):
    whole = {r["id"]: r for r in _csv_rows(_export(runs / "whole", "csv", capsys))}
    resumed = {r["id"]: r for r in _csv_rows(_export(runs / "run", "csv", capsys))}
    assert resumed.keys() == whole.keys()
    for key, r in whole.items():
        assert (resumed[key]["row"], resumed[key]["plant"]) == (r["row"], r["plant"])
        assert float(resumed[key]["lat"]) == pytest.approx(float(r["lat"]), abs=1e-7)


def test_kml_opens_as_kml_with_one_placemark_per_plant(runs, capsys):
    run = runs / "whole"
    rows = {r["id"]: r for r in _csv_rows(_export(run, "csv", capsys))}
    root = ET.parse(_export(run, "kml", capsys)).getroot()
    assert root.tag == f"{KML}kml"
    marks = root.findall(f"{KML}Document/{KML}Placemark")
    assert sorted(m.get("id") for m in marks) == sorted(rows)
    for m in marks:
        lon, lat, _ = (float(x) for x in m.find(f"{KML}Point/{KML}coordinates").text.split(","))
        assert (lat, lon) == (float(rows[m.get("id")]["lat"]), float(rows[m.get("id")]["lon"]))
        data = {d.get("name"): d.find(f"{KML}value").text or ""
                for d in m.findall(f"{KML}ExtendedData/{KML}Data")}
        assert data["row"] == rows[m.get("id")]["row"]
        assert m.find(f"{KML}styleUrl").text == f"#{rows[m.get('id')]['class']}"


def test_geojson_points_are_lon_lat(runs, capsys):
    run = runs / "whole"
    rows = {r["id"]: r for r in _csv_rows(_export(run, "csv", capsys))}
    doc = json.loads(open(_export(run, "geojson", capsys)).read())
    assert len(doc["features"]) == len(rows)
    for f in doc["features"]:
        lon, lat = f["geometry"]["coordinates"]
        assert (lat, lon) == (float(rows[f["properties"]["id"]]["lat"]),
                              float(rows[f["properties"]["id"]]["lon"]))


def test_geopackage_meets_the_spec_and_gdal_reads_it(runs, capsys):
    run = runs / "whole"
    rows = {r["id"]: r for r in _csv_rows(_export(run, "csv", capsys))}
    path = _export(run, "gpkg", capsys)
    con = sqlite3.connect(path)
    # OGC 12-128r18: application id "GPKG", the three required tables, the layer listed
    assert con.execute("PRAGMA application_id").fetchone()[0] == 0x47504B47
    tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert {"gpkg_spatial_ref_sys", "gpkg_contents", "gpkg_geometry_columns"} <= tables
    srs = {r[0] for r in con.execute("SELECT srs_id FROM gpkg_spatial_ref_sys")}
    assert {4326, -1, 0} <= srs
    assert con.execute("SELECT table_name, data_type, srs_id FROM gpkg_contents").fetchall() == [
        ("sick_plants", "features", 4326)]
    blob, = con.execute("SELECT geom FROM sick_plants LIMIT 1").fetchone()
    assert blob[:2] == b"GP" and struct.unpack("<i", blob[4:8])[0] == 4326
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    con.close()
    pyogrio = pytest.importorskip("pyogrio")
    from pyogrio.raw import read

    info = pyogrio.read_info(path)
    assert info["driver"] == "GPKG" and info["geometry_type"] == "Point"
    assert info["crs"] == "EPSG:4326" and info["features"] == len(rows)
    meta, _, geometry, fields = read(path)
    names = list(meta["fields"])
    shapely = pytest.importorskip("shapely")
    for k, wkb in enumerate(geometry):
        point = shapely.from_wkb(wkb)
        r = rows[fields[names.index("id")][k]]
        assert (point.y, point.x) == (float(r["lat"]), float(r["lon"]))
        assert str(fields[names.index("row")][k]) == r["row"]


def test_an_existing_output_is_kept_without_force(runs, capsys):
    out = runs / "whole" / "kept.csv"
    out.write_text("mine\n")
    assert main(["export", str(runs / "whole"), "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    assert out.read_text() == "mine\n"


def test_not_a_run_folder_is_one_line_exit_2(tmp_path, capsys):
    assert main(["export", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "journal.jsonl" in err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("width_m, length_m", [(104.3, 77.5), (40.0, 30.2), (3.4, 1.4)])
def test_row_and_plant_number_of_the_simulators_plantation(width_m, length_m):
    # the generator plants row r, plant p at its own index: the geometry must name it back
    plants = generate_plantation(5, width_m=width_m, length_m=length_m)
    planting = Planting(DEFAULT_ROW_SPACING_M, DEFAULT_PLANT_SPACING_M, width_m, length_m)
    rows, slots = planting.row_and_plant(plants.x_m, plants.y_m)
    assert np.array_equal(rows, plants.row_index + 1)
    assert np.array_equal(slots, plants.plant_index + 1)


def test_a_copy_of_a_run_exports_the_same(runs, capsys, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(runs / "whole", copy)
    a = _csv_rows(_export(runs / "whole", "csv", capsys))
    b = _csv_rows(_export(copy, "csv", capsys))
    assert a == b

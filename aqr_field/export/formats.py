"""The sick-plant list as files: CSV (spreadsheets), GeoJSON, KML (Google Earth), GeoPackage (QGIS).

Every format holds the same columns, one row or feature per positive plant: ``id``
(``m00012``, the run's name of the plant), ``row``, ``plant`` (its number along the
row), ``lat``, ``lon`` (WGS 84 degrees), ``class``, ``confidence``, ``sigma_m``,
``frames`` (the frames that show it, best AQR first, ``;``-separated) and
``best_aqr``. The GeoPackage is written with the standard library's sqlite3 to OGC
12-128r18 (GeoPackage 1.3): the required ``gpkg_spatial_ref_sys``, ``gpkg_contents``
and ``gpkg_geometry_columns`` tables and one POINT feature table whose geometries are
GeoPackage binary blobs (header + WKB from shapely).
"""

from __future__ import annotations

import csv
import io
import json
import os
import sqlite3
import struct
import tempfile
import xml.etree.ElementTree as ET
from datetime import datetime, timezone
from pathlib import Path

import shapely

from aqr_field.atomic_io import write_atomic
from aqr_field.export.plant_list import PlantList, SickPlant

__all__ = ["FORMATS", "COLUMNS", "write_export", "rows_of"]

FORMATS = {"csv": ".csv", "geojson": ".geojson", "kml": ".kml", "gpkg": ".gpkg"}
COLUMNS = ("id", "row", "plant", "lat", "lon", "class", "confidence", "sigma_m", "frames",
           "best_aqr")
TABLE = "sick_plants"
GPKG_APPLICATION_ID = 0x47504B47  # "GPKG"
GPKG_USER_VERSION = 10300  # GeoPackage 1.3.0
WGS84 = ('GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563,'
         'AUTHORITY["EPSG","7030"]],AUTHORITY["EPSG","6326"]],PRIMEM["Greenwich",0,'
         'AUTHORITY["EPSG","8901"]],UNIT["degree",0.0174532925199433,AUTHORITY["EPSG","9122"]],'
         'AXIS["Latitude",NORTH],AXIS["Longitude",EAST],AUTHORITY["EPSG","4326"]]')
_KML_NS = "http://www.opengis.net/kml/2.2"
_KML_COLOURS = {"diseased": "ff3891e6", "dead": "ff00607f"}  # aabbggrr: orange, dark brown


def rows_of(plants: list[SickPlant]) -> list[dict]:
    """One dict per plant, keys ``COLUMNS``."""
    return [{
        "id": p.label, "row": p.row, "plant": p.plant, "lat": round(p.lat, 8),
        "lon": round(p.lon, 8), "class": p.class_name, "confidence": round(p.confidence, 3),
        "sigma_m": None if p.sigma_m is None else round(p.sigma_m, 2),
        "frames": ";".join(f.frame_id for f in p.frames),
        "best_aqr": round(p.frames[0].aqr, 3) if p.frames else None,
    } for p in plants]


def _csv(rows: list[dict]) -> bytes:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows({k: "" if v is None else v for k, v in r.items()} for r in rows)
    return buf.getvalue().encode("utf-8")


def _geojson(rows: list[dict]) -> bytes:
    features = [{"type": "Feature", "geometry": {"type": "Point",
                                                 "coordinates": [r["lon"], r["lat"]]},
                 "properties": {k: v for k, v in r.items() if k not in ("lat", "lon")}}
                for r in rows]
    doc = {"type": "FeatureCollection", "name": TABLE, "features": features}
    return (json.dumps(doc, indent=1) + "\n").encode("utf-8")


def _kml(rows: list[dict], title: str) -> bytes:
    ET.register_namespace("", _KML_NS)
    q = f"{{{_KML_NS}}}"
    kml = ET.Element(q + "kml")
    doc = ET.SubElement(kml, q + "Document")
    ET.SubElement(doc, q + "name").text = title
    for cls, colour in _KML_COLOURS.items():
        style = ET.SubElement(ET.SubElement(doc, q + "Style", id=cls), q + "IconStyle")
        ET.SubElement(style, q + "color").text = colour
    for r in rows:
        mark = ET.SubElement(doc, q + "Placemark", id=r["id"])
        ET.SubElement(mark, q + "name").text = f"row {r['row']} plant {r['plant']}: {r['class']}"
        ET.SubElement(mark, q + "description").text = (
            f"{r['id']}, confidence {r['confidence']:.0%}, "
            f"frames: {r['frames'].replace(';', ', ') or 'none'}")
        ET.SubElement(mark, q + "styleUrl").text = f"#{r['class']}"
        data = ET.SubElement(mark, q + "ExtendedData")
        for key in COLUMNS:
            ET.SubElement(ET.SubElement(data, q + "Data", name=key), q + "value").text = (
                "" if r[key] is None else str(r[key]))
        point = ET.SubElement(mark, q + "Point")
        ET.SubElement(point, q + "coordinates").text = f"{r['lon']},{r['lat']},0"
    ET.indent(kml)
    return ET.tostring(kml, encoding="utf-8", xml_declaration=True) + b"\n"


def _gpkg_point(lon: float, lat: float) -> bytes:
    """GeoPackage binary geometry: 'GP', version 0, flags (little endian, envelope [x, x, y,
    y]), srs_id, envelope, then the standard WKB of the point (spec 2.1.3)."""
    flags = 0b0000_0011  # bit 0: little-endian header; bits 1-3 = 1: envelope minx maxx miny maxy
    header = struct.pack("<2sBBi4d", b"GP", 0, flags, 4326, lon, lon, lat, lat)
    return header + shapely.to_wkb(shapely.Point(lon, lat), byte_order=1)


_GPKG_SCHEMA = """
CREATE TABLE gpkg_spatial_ref_sys (srs_name TEXT NOT NULL, srs_id INTEGER PRIMARY KEY,
  organization TEXT NOT NULL, organization_coordsys_id INTEGER NOT NULL,
  definition TEXT NOT NULL, description TEXT);
CREATE TABLE gpkg_contents (table_name TEXT NOT NULL PRIMARY KEY, data_type TEXT NOT NULL,
  identifier TEXT UNIQUE, description TEXT DEFAULT '',
  last_change DATETIME NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ','now')),
  min_x DOUBLE, min_y DOUBLE, max_x DOUBLE, max_y DOUBLE, srs_id INTEGER,
  CONSTRAINT fk_gc_r_srs_id FOREIGN KEY (srs_id) REFERENCES gpkg_spatial_ref_sys(srs_id));
CREATE TABLE gpkg_geometry_columns (table_name TEXT NOT NULL, column_name TEXT NOT NULL,
  geometry_type_name TEXT NOT NULL, srs_id INTEGER NOT NULL, z TINYINT NOT NULL,
  m TINYINT NOT NULL, CONSTRAINT pk_geom_cols PRIMARY KEY (table_name, column_name),
  CONSTRAINT fk_gc_tn FOREIGN KEY (table_name) REFERENCES gpkg_contents(table_name),
  CONSTRAINT fk_gc_srs FOREIGN KEY (srs_id) REFERENCES gpkg_spatial_ref_sys (srs_id));
"""


def _gpkg(rows: list[dict], title: str) -> bytes:
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "out.gpkg")
        con = sqlite3.connect(path)
        try:
            con.execute(f"PRAGMA application_id = {GPKG_APPLICATION_ID}")
            con.execute(f"PRAGMA user_version = {GPKG_USER_VERSION}")
            con.executescript(_GPKG_SCHEMA)
            con.executemany("INSERT INTO gpkg_spatial_ref_sys VALUES (?, ?, ?, ?, ?, ?)", [
                ("WGS 84 geodetic", 4326, "EPSG", 4326, WGS84, "longitude/latitude, WGS 84"),
                ("Undefined cartesian SRS", -1, "NONE", -1, "undefined", None),
                ("Undefined geographic SRS", 0, "NONE", 0, "undefined", None),
            ])
            lons = [r["lon"] for r in rows] or [None]
            lats = [r["lat"] for r in rows] or [None]
            now = datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")[:-4] + "Z"
            con.execute("INSERT INTO gpkg_contents VALUES (?, 'features', ?, ?, ?, ?, ?, ?, ?, "
                        "4326)", (TABLE, TABLE, title, now,
                                  min(lons, default=None) if rows else None,
                                  min(lats) if rows else None,
                                  max(lons) if rows else None, max(lats) if rows else None))
            con.execute("INSERT INTO gpkg_geometry_columns VALUES (?, 'geom', 'POINT', 4326, 0, 0)",
                        (TABLE,))
            con.execute(f"CREATE TABLE {TABLE} (fid INTEGER PRIMARY KEY AUTOINCREMENT, "
                        "geom POINT, id TEXT NOT NULL UNIQUE, row INTEGER, plant INTEGER, "
                        "lat DOUBLE, lon DOUBLE, class TEXT, confidence DOUBLE, sigma_m DOUBLE, "
                        "frames TEXT, best_aqr DOUBLE)")
            con.executemany(
                f"INSERT INTO {TABLE} (geom, {', '.join(COLUMNS)}) VALUES "
                f"(?{', ?' * len(COLUMNS)})",
                [(_gpkg_point(r["lon"], r["lat"]), *(r[k] for k in COLUMNS)) for r in rows])
            con.commit()
        finally:
            con.close()
        return Path(path).read_bytes()


def write_export(plants: PlantList, fmt: str, out: str | Path) -> Path:
    """Write the list in ``fmt`` (a key of ``FORMATS``) to ``out`` atomically."""
    rows = rows_of(plants.plants)
    title = f"{plants.mission.name}: sick plants of {plants.run_dir.resolve().name}"
    data = {"csv": lambda: _csv(rows), "geojson": lambda: _geojson(rows),
            "kml": lambda: _kml(rows, title), "gpkg": lambda: _gpkg(rows, title)}[fmt]()
    write_atomic(out, data)
    return Path(out)

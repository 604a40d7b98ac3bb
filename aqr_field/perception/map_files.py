"""The run folder's plant maps as GeoJSON: ``detections.geojson`` and, in simulation, the truth.

SPEC: a FeatureCollection of Points ``[lon, lat]`` with properties ``class`` (healthy,
diseased, dead), ``confidence``, ``views`` and ``sigma_m``; the truth file
(``plants.geojson``) has the same schema plus ``stage``, so anyone can score a run from
the two files (``score_files``). Both are written atomically and open in QGIS.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from aqr_field.atomic_io import write_atomic
from aqr_field.errors import AqrError
from aqr_field.field.camera import CLASS_NAMES, PlantMap, class_of_stage
from aqr_field.field.geo import GridMap
from aqr_field.perception.detection_map import DetectionMap
from sim_backend.plantation import STAGES

__all__ = [
    "DETECTIONS_FILE",
    "TRUTH_FILE",
    "detections_geojson",
    "truth_geojson",
    "read_points",
    "write_geojson",
]

DETECTIONS_FILE = "detections.geojson"
TRUTH_FILE = "plants.geojson"


def _collection(grid: GridMap, east, north, props: list[dict[str, Any]]) -> dict[str, Any]:
    """Points at ENU ``east, north`` (arrays, converted in one pymap3d call)."""
    lat, lon, _ = grid.enu_to_geodetic(np.asarray(east, float), np.asarray(north, float))
    lat, lon = np.atleast_1d(lat), np.atleast_1d(lon)
    features = [
        {
            "type": "Feature",
            "geometry": {"type": "Point", "coordinates": [round(float(x), 8), round(float(y), 8)]},
            "properties": p,
        }
        for x, y, p in zip(lon, lat, props, strict=True)
    ]
    return {"type": "FeatureCollection", "features": features}


def detections_geojson(dmap: DetectionMap, grid: GridMap) -> dict[str, Any]:
    """The detection map, one Point per mapped plant."""
    props = [
        {
            "class": p.class_name,
            "confidence": round(float(p.confidence), 4),
            "views": int(p.views),
            "sigma_m": round(float(p.sigma_m), 3),
        }
        for p in dmap.entries()
    ]
    en = dmap.positions()
    return _collection(grid, en[:, 0], en[:, 1], props)


def truth_geojson(plants: PlantMap, grid: GridMap) -> dict[str, Any]:
    """The simulated plantation (ENU plant map), same schema plus ``stage``."""
    classes = class_of_stage(plants.stage)
    props = [
        {
            "class": CLASS_NAMES[int(c)],
            "confidence": 1.0,
            "views": 0,
            "sigma_m": 0.0,
            "stage": STAGES[int(s)],
        }
        for c, s in zip(classes, plants.stage, strict=True)
    ]
    return _collection(grid, plants.x_m, plants.y_m, props)


def write_geojson(path: str | Path, document: dict[str, Any]) -> Path:
    """Write a FeatureCollection atomically (a reader never sees half a file)."""
    path = Path(path)
    write_atomic(path, (json.dumps(document, allow_nan=False) + "\n").encode("utf-8"))
    return path


def read_points(path: str | Path, grid: GridMap) -> tuple[np.ndarray, list[str]]:
    """(n, 2) ENU positions and classes of a map file's Points; ``AqrError`` on a bad file."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
        coords = [f["geometry"]["coordinates"] for f in doc["features"]]
        classes = [str(f["properties"]["class"]) for f in doc["features"]]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise AqrError(f"{path}: not a plant map GeoJSON ({type(err).__name__}: {err})") from None
    except RecursionError:
        raise AqrError(f"{path}: not a plant map GeoJSON (nested too deeply)") from None
    if not coords:
        return np.zeros((0, 2)), []
    lonlat = np.asarray(coords, dtype=float)
    e, n, _ = grid.geodetic_to_enu(lonlat[:, 1], lonlat[:, 0])
    return np.column_stack([e, n]), classes

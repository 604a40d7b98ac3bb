"""The field's memory: disease foci for training drawn from past flights' detection maps.

A flight's run folder holds ``mission.yaml`` (the field as flown) and
``detections.geojson`` (SPEC: a FeatureCollection of Points ``[lon, lat]``, properties
``class`` in healthy / diseased / dead, ``confidence``, ``views``, ``sigma_m``). The
diseased and dead points of every run, in the training field's frame, are smoothed into a
density map (Gaussian kernel, ``bandwidth_m``); each connected area denser than
``min_ratio`` times the field's median becomes a focus ``(u, v, radius)`` at its
density-weighted centre with the radius of a disc of its area. Training plantations then
draw their disease around those foci (``generate_plantation(foci=...)``), so the scout
table learns where disease was instead of its own take-off corner.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy import ndimage

from aqr_field.errors import ConfigError
from aqr_field.field.geo import GridMap
from aqr_field.mission import load_mission

__all__ = [
    "DETECTIONS_FILE",
    "POSITIVE_CLASSES",
    "read_detections",
    "history_points",
    "foci_from_points",
    "history_foci",
    "history_grid",
]

DETECTIONS_FILE = "detections.geojson"
POSITIVE_CLASSES = ("diseased", "dead")
_CLASSES = ("healthy", *POSITIVE_CLASSES)
_MAX_BYTES = 64 * 1024 * 1024
_RASTER_M = 1.0


def read_detections(path: str | Path) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """``(lat, lon, classes)`` of a ``detections.geojson``; ``ConfigError`` naming the
    feature and field on anything that is not the SPEC's schema."""
    path = Path(path)
    try:
        if path.stat().st_size > _MAX_BYTES:
            raise ConfigError(f"{path}: larger than {_MAX_BYTES} bytes; refusing")
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no {DETECTIONS_FILE} (not a flight's run folder?)") from None
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise ConfigError(f"{path}: not readable JSON ({err})") from None
    except RecursionError:
        raise ConfigError(f"{path}: not readable JSON (nested too deeply)") from None
    if not isinstance(doc, dict) or doc.get("type") != "FeatureCollection":
        raise ConfigError(f"{path}: not a GeoJSON FeatureCollection")
    features = doc.get("features")
    if not isinstance(features, list):
        raise ConfigError(f"{path}: features: expected a list")
    lat, lon, classes = [], [], []
    for i, f in enumerate(features):
        where = f"{path}: features[{i}]"
        geom = f.get("geometry") if isinstance(f, dict) else None
        if not isinstance(geom, dict) or geom.get("type") != "Point":
            raise ConfigError(f"{where}.geometry: expected a Point")
        xy = geom.get("coordinates")
        if (not isinstance(xy, list) or len(xy) < 2
                or not all(isinstance(c, int | float) and math.isfinite(c) for c in xy[:2])):
            raise ConfigError(f"{where}.geometry.coordinates: expected [lon, lat] numbers")
        if not (-180 <= xy[0] <= 180 and -90 <= xy[1] <= 90):
            raise ConfigError(f"{where}.geometry.coordinates: {xy[:2]} is not [lon, lat]")
        props = f.get("properties")
        cls = props.get("class") if isinstance(props, dict) else None
        if cls not in _CLASSES:
            raise ConfigError(f"{where}.properties.class: {cls!r} is not one of "
                              f"{', '.join(_CLASSES)}")
        lon.append(float(xy[0]))
        lat.append(float(xy[1]))
        classes.append(cls)
    return np.array(lat), np.array(lon), classes


def history_grid(run_dirs: Sequence[str | Path]) -> GridMap:
    """The field of the past flights (their ``mission.yaml``); all must be the same field."""
    if not run_dirs:
        raise ConfigError("--history: give at least one flight run folder")
    grids = []
    for run in run_dirs:
        path = Path(run) / "mission.yaml"
        if not path.is_file():
            raise ConfigError(f"--history {run}: no mission.yaml (not a flight's run folder)")
        grids.append(load_mission(path).grid_map())
    first = grids[0]
    for run, g in zip(run_dirs, grids, strict=True):
        corner = np.hypot(*first.geodetic_to_enu(g.origin_lat, g.origin_lon)[:2])
        if (corner > 5.0 or abs(g.width_m - first.width_m) > 5.0
                or abs(g.length_m - first.length_m) > 5.0
                or abs(g.heading_deg - first.heading_deg) > 2.0):
            raise ConfigError(f"--history {run}: flew another field than {run_dirs[0]}")
    return first


def history_points(run_dirs: Sequence[str | Path], grid: GridMap) -> np.ndarray:
    """``(n, 2)`` field-frame ``(u, v)`` metres of every run's diseased and dead detections."""
    out = []
    for run in run_dirs:
        lat, lon, classes = read_detections(Path(run) / DETECTIONS_FILE)
        keep = np.array([c in POSITIVE_CLASSES for c in classes], bool)
        if keep.any():
            e, n, _ = grid.geodetic_to_enu(lat[keep], lon[keep])
            u, v = grid.enu_to_field(np.atleast_1d(e), np.atleast_1d(n))
            out.append(np.column_stack([u, v]))
    return np.concatenate(out) if out else np.zeros((0, 2))


def foci_from_points(
    uv: np.ndarray,
    width_m: float,
    length_m: float,
    *,
    bandwidth_m: float = 5.0,
    min_ratio: float = 3.0,
    max_foci: int = 6,
) -> list[tuple[float, float, float]]:
    """Dense areas of detected positives as foci ``(u, v, radius_m)``, heaviest first."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < width_m) & (uv[:, 1] >= 0) & (uv[:, 1] < length_m)
    uv = uv[inside]
    if len(uv) == 0:
        return []
    nu = max(1, math.ceil(width_m / _RASTER_M))
    nv = max(1, math.ceil(length_m / _RASTER_M))
    counts, _, _ = np.histogram2d(uv[:, 0], uv[:, 1], bins=(nu, nv),
                                  range=((0, nu * _RASTER_M), (0, nv * _RASTER_M)))
    density = ndimage.gaussian_filter(counts, bandwidth_m / _RASTER_M, mode="constant")
    floor = float(np.median(density))
    floor = floor if floor > 0 else float(density.mean())
    labels, n = ndimage.label(density > min_ratio * floor)
    foci = []
    for k in range(1, n + 1):
        mask = labels == k
        w = density * mask
        mass = float(w.sum())
        iu, iv = np.nonzero(mask)
        cu = float((w[iu, iv] * (iu + 0.5)).sum() / mass) * _RASTER_M
        cv = float((w[iu, iv] * (iv + 0.5)).sum() / mass) * _RASTER_M
        radius = math.sqrt(mask.sum() * _RASTER_M**2 / math.pi)
        foci.append((mass, (round(cu, 2), round(cv, 2), round(max(radius, bandwidth_m), 2))))
    foci.sort(key=lambda t: -t[0])
    return [f for _, f in foci[:max_foci]]


def history_foci(
    run_dirs: Sequence[str | Path], grid: GridMap | None = None
) -> list[tuple[float, float, float]]:
    """The foci past flights' detection maps point to, in ``grid``'s field frame (default:
    the flights' own field)."""
    grid = grid or history_grid(run_dirs)
    uv = history_points(run_dirs, grid)
    if len(uv) == 0:
        raise ConfigError(f"--history: no diseased or dead detection in {len(run_dirs)} run(s)")
    return foci_from_points(uv, grid.width_m, grid.length_m)

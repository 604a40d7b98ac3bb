"""Ground control points: surveyed ArUco markers that anchor the map (SPEC "Real inputs").

A map from a GPS-positioned camera sits off by the bias's flight average (about 1 m);
the photogrammetry practice is to lay surveyed targets and register the map to them.
Here a target is an ArUco marker of one dictionary (``ARUCO_DICTIONARY``, OpenCV's
``cv2.aruco``), its id and the lat/lon/alt of its centre in the mission's ``field.gcps``
or in an OpenDroneMap ``gcp_list.txt`` (``read_odm_gcp_file``).

- ``find_markers``: the markers in a frame (ids and centre pixels);
- ``fit_registration``: the transform that takes the map's positions of the markers onto
  their surveyed ones: a translation from one or two, a 2-D similarity (rotation,
  scale, translation; linear least squares) from three or more.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from aqr_field.errors import ConfigError
from aqr_field.mission import Mission

__all__ = [
    "ARUCO_DICTIONARY",
    "Registration",
    "fit_registration",
    "find_markers",
    "ground_control_points",
    "read_odm_gcp_file",
]

ARUCO_DICTIONARY = cv2.aruco.DICT_4X4_50  # ids 0-49; 4 x 4 cells read from 15 m up


@dataclass(frozen=True)
class SurveyedPoint:
    """One ground control point: marker id and its centre, WGS84 degrees and metres AMSL."""

    id: int
    lat: float
    lon: float
    alt: float


@dataclass(frozen=True)
class Registration:
    """``x -> scale * Rot(angle) x + shift``, ENU metres; identity when nothing was seen."""

    matrix: np.ndarray  # (2, 2): scale * rotation
    shift: np.ndarray  # (2,)
    points: int

    def apply(self, en: np.ndarray) -> np.ndarray:
        en = np.asarray(en, float).reshape(-1, 2)
        return en @ self.matrix.T + self.shift

    @classmethod
    def identity(cls) -> Registration:
        return cls(np.eye(2), np.zeros(2), 0)


def fit_registration(mapped_en: np.ndarray, surveyed_en: np.ndarray) -> Registration:
    """The least-squares transform from the markers' mapped positions to their surveyed
    ones: a translation (the mean difference) from fewer than three, else the 2-D
    similarity ``[a -b; b a] x + t`` solved linearly (``numpy.linalg.lstsq``)."""
    src = np.asarray(mapped_en, float).reshape(-1, 2)
    dst = np.asarray(surveyed_en, float).reshape(-1, 2)
    if len(src) == 0:
        return Registration.identity()
    if len(src) < 3:
        return Registration(np.eye(2), (dst - src).mean(axis=0), len(src))
    x, y = src[:, 0], src[:, 1]
    one, zero = np.ones(len(src)), np.zeros(len(src))
    design = np.vstack([np.column_stack([x, -y, one, zero]),
                        np.column_stack([y, x, zero, one])])
    (a, b, tx, ty), *_ = np.linalg.lstsq(design, np.concatenate([dst[:, 0], dst[:, 1]]),
                                         rcond=None)
    return Registration(np.array([[a, -b], [b, a]]), np.array([tx, ty]), len(src))


def _detector() -> cv2.aruco.ArucoDetector:
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(ARUCO_DICTIONARY), params)


def find_markers(image_bgr: np.ndarray, ids: set[int] | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The markers in a frame: ``ids`` (n,) and their centre pixels (n, 2) (the mean of the
    four refined corners); only the ids asked for, each once (the largest if repeated)."""
    corners, found, _ = _detector().detectMarkers(image_bgr)
    if found is None or len(found) == 0:
        return np.zeros(0, int), np.zeros((0, 2))
    out: dict[int, tuple[float, np.ndarray]] = {}
    for c, i in zip(corners, found.reshape(-1), strict=True):
        i = int(i)
        if ids is not None and i not in ids:
            continue
        quad = c.reshape(4, 2)
        area = float(cv2.contourArea(quad.astype(np.float32)))
        if i not in out or area > out[i][0]:
            out[i] = (area, quad.mean(axis=0))
    keys = sorted(out)
    return np.array(keys, int), np.array([out[k][1] for k in keys]).reshape(-1, 2)


_UTM = re.compile(r"^WGS84 UTM (\d{1,2})([NS])$", re.IGNORECASE)
_MARKER_ID = re.compile(r"(\d+)\D*$")


def _transformer(header: str):
    """A pyproj transformer from the file's projection to WGS84 lon/lat (always_xy)."""
    from pyproj import CRS, Transformer
    from pyproj.exceptions import CRSError

    m = _UTM.match(header.strip())
    try:
        crs = (CRS.from_epsg((32600 if m.group(2).upper() == "N" else 32700) + int(m.group(1)))
               if m else CRS.from_user_input(header.strip()))
    except CRSError as err:
        raise ConfigError(f"gcp file: projection {header.strip()!r} is not one PROJ knows "
                          f"({err})") from None
    return Transformer.from_crs(crs, CRS.from_epsg(4326), always_xy=True)


def read_odm_gcp_file(path: str | Path) -> list[SurveyedPoint]:
    """An OpenDroneMap ``gcp_list.txt``: a projection line (a PROJ string, ``EPSG:code`` or
    ``WGS84 UTM 23S``), then ``geo_x geo_y geo_z im_x im_y image [gcp_name ...]`` per
    sighting. Each named point becomes one marker, its id the name's last number
    (``gcp07`` -> 7), its position the mean of its lines (they repeat per image)."""
    p = Path(path)
    try:
        lines = [ln.split("#")[0].strip() for ln in p.read_text().splitlines()]
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"gcp file {p}: cannot read it ({err})") from None
    lines = [ln for ln in lines if ln]
    if not lines:
        raise ConfigError(f"gcp file {p}: empty (the first line must name the projection)")
    to_wgs84 = _transformer(lines[0])
    points: dict[int, list[tuple[float, float, float]]] = {}
    for n, line in enumerate(lines[1:], start=2):
        parts = line.split()
        if len(parts) < 7:
            raise ConfigError(f"gcp file {p}: line {n}: needs geo_x geo_y geo_z im_x im_y "
                              "image gcp_name (the name gives the marker's id)")
        m = _MARKER_ID.search(parts[6])
        try:
            x, y, z = (float(v) for v in parts[:3])
        except ValueError:
            raise ConfigError(f"gcp file {p}: line {n}: geo_x geo_y geo_z must be numbers"
                              ) from None
        if m is None:
            raise ConfigError(f"gcp file {p}: line {n}: gcp name {parts[6]!r} holds no marker "
                              "id (name it after its ArUco id, e.g. gcp7)")
        points.setdefault(int(m.group(1)), []).append((x, y, z))
    out = []
    for marker, xyz in sorted(points.items()):
        x, y, z = np.mean(np.asarray(xyz), axis=0)
        lon, lat = to_wgs84.transform(x, y)
        out.append(SurveyedPoint(marker, float(lat), float(lon), float(z)))
    return out


def ground_control_points(mission: Mission) -> list[tuple[int, float, float, float]]:
    """The field's markers as (id, east, north, up) in the field's ENU frame (up above its
    ground): ``field.gcps`` and those of ``field.gcp_file`` (``ConfigError``, one line, if
    the file is unreadable or repeats an id)."""
    f = mission.field
    points: list = list(f.gcps)
    if f.gcp_file is not None:
        given = {g.id for g in points}
        for p in read_odm_gcp_file(mission.resolve(f.gcp_file)):
            if p.id in given:
                raise ConfigError(f"field.gcp_file: marker {p.id} is also in field.gcps")
            points.append(p)
    grid = mission.grid_map()
    out = []
    for g in points:
        e, n, u = grid.geodetic_to_enu(g.lat, g.lon, g.alt - f.ground_alt_amsl_m)
        out.append((int(g.id), float(e), float(n), float(u)))
    return out

"""GPS <-> grid mapping: the paper's Eq. 7, the ENU world frame and rotated fields.

Two kinds of field:

- a north-aligned lat/lon box (``GridMap.from_bounds``): cells are found with Eq. 7 in
  its dimensionally correct form, ``col = floor((lon - lon_min) / (lon_max - lon_min)
  * cols)`` and the same for latitude and rows, straight on the geodetic coordinates;
- a corner + heading + size (``GridMap.from_corner``) for rows that do not run
  north-south: positions go through pymap3d's ENU frame and are rotated into the field
  frame (``u`` across the rows, ``v`` along them), then cut into cells.

The ENU origin is the field's origin corner (col 0, row 0) on the ground
(``origin_alt`` metres above the ellipsoid). Cells are half-open: the west/south edge
belongs to a cell, the far east/north edge of the field does not. A position outside
the field is *outside*: ``None`` from the scalar methods, ``-1`` in arrays, never
clamped onto an edge cell. Every method accepts scalars or numpy arrays; angles are in
degrees, distances in metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymap3d
import shapely
from shapely.geometry import Polygon
from shapely.validation import explain_validity

__all__ = [
    "Geofence",
    "GridMap",
    "MIN_VERTEX_SPACING_M",
    "fence_polygon_problem",
    "lat_lon_wrap_problem",
]

MIN_VERTEX_SPACING_M = 0.01  # fence vertices closer than this are the same point
# a vertex this far (degrees) past longitude 180 is rounding, not a crossing
ANTIMERIDIAN_TOLERANCE_DEG = 1e-9

ArrayLike = float | np.ndarray


def _as_float_arrays(*values: ArrayLike) -> tuple[np.ndarray, ...]:
    arrays = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in values))
    return tuple(arrays)


def _cells_from_fractions(
    fx: np.ndarray, fy: np.ndarray, cols: int, rows: int
) -> tuple[np.ndarray, np.ndarray]:
    """Cells from positions in cell units; -1 for both indices when outside (or NaN)."""
    cx = np.floor(fx)
    cy = np.floor(fy)
    inside = (cx >= 0) & (cx < cols) & (cy >= 0) & (cy < rows)
    return (
        np.where(inside, cx, -1).astype(np.intp),
        np.where(inside, cy, -1).astype(np.intp),
    )


def _plain(*values):
    """Python floats when every value is a scalar (numpy's 0-d results), else the arrays."""
    if all(np.ndim(v) == 0 for v in values):
        return tuple(float(v) for v in values)
    return values


@dataclass(frozen=True)
class GridMap:
    """A field cut into ``cols`` x ``rows`` cells, with its geodetic and ENU frames.

    Build it with :meth:`from_bounds` or :meth:`from_corner`, not directly.

    Attributes
    ----------
    origin_lat, origin_lon : float
        Origin corner (col 0, row 0), degrees; the south-west corner of a box field.
    origin_alt : float
        Ground height at the origin, metres above the WGS84 ellipsoid (the ENU ``u = 0``).
    heading_deg : float
        Compass bearing of the row axis ``v`` (degrees clockwise from north); 0 for a box.
    width_m, length_m : float
        Field size across the rows (``u``, columns) and along them (``v``, rows), metres.
    cols, rows : int
        Grid size: ``cols`` along ``u`` (east for a box), ``rows`` along ``v`` (north).
    cell_width_m, cell_length_m : float
        One cell's size along ``u`` and ``v``, metres.
    bounds : tuple of float or None
        ``(lat_min, lon_min, lat_max, lon_max)`` degrees for a box field, else None.
    """

    origin_lat: float
    origin_lon: float
    origin_alt: float
    heading_deg: float
    width_m: float
    length_m: float
    cols: int
    rows: int
    bounds: tuple[float, float, float, float] | None = None

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_bounds(
        cls,
        lat_min: float,
        lon_min: float,
        lat_max: float,
        lon_max: float,
        cols: int = 10,
        rows: int = 10,
        origin_alt: float = 0.0,
    ) -> GridMap:
        """A north-aligned field from its lat/lon box (the paper's Eq. 7).

        Parameters
        ----------
        lat_min, lon_min, lat_max, lon_max : float
            Field box, degrees; ``lat_min < lat_max`` and ``lon_min < lon_max`` (a box
            across the antimeridian is not supported).
        cols, rows : int
            Grid size: columns west to east, rows south to north.
        origin_alt : float
            Ground height at the south-west corner, metres above the WGS84 ellipsoid.
        """
        values = (lat_min, lon_min, lat_max, lon_max)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"field bounds must be finite numbers, got {values}")
        if not (-90.0 <= lat_min < lat_max <= 90.0):
            raise ValueError(f"need -90 <= lat_min < lat_max <= 90, got {lat_min}, {lat_max}")
        if not (-180.0 <= lon_min < lon_max <= 180.0):
            raise ValueError(f"need -180 <= lon_min < lon_max <= 180, got {lon_min}, {lon_max}")
        _check_grid(cols, rows)
        lat_mid = 0.5 * (lat_min + lat_max)
        # sizes measured in the ENU frame at the origin: east extent at mid-latitude,
        # north extent along the west edge
        e_w, _, _ = pymap3d.geodetic2enu(lat_mid, lon_min, origin_alt, lat_min, lon_min, origin_alt)
        e_e, _, _ = pymap3d.geodetic2enu(lat_mid, lon_max, origin_alt, lat_min, lon_min, origin_alt)
        _, n_n, _ = pymap3d.geodetic2enu(lat_max, lon_min, origin_alt, lat_min, lon_min, origin_alt)
        return cls(
            origin_lat=float(lat_min),
            origin_lon=float(lon_min),
            origin_alt=float(origin_alt),
            heading_deg=0.0,
            width_m=float(e_e - e_w),
            length_m=float(n_n),
            cols=int(cols),
            rows=int(rows),
            bounds=(float(lat_min), float(lon_min), float(lat_max), float(lon_max)),
        )

    @classmethod
    def from_corner(
        cls,
        lat: float,
        lon: float,
        heading_deg: float,
        width_m: float,
        length_m: float,
        cols: int = 10,
        rows: int = 10,
        origin_alt: float = 0.0,
    ) -> GridMap:
        """A field of any orientation from its origin corner, heading and size.

        Parameters
        ----------
        lat, lon : float
            Origin corner (col 0, row 0), degrees. Looking along the rows (``heading_deg``),
            the field extends forward by ``length_m`` and to the right by ``width_m``.
        heading_deg : float
            Compass bearing of the rows (the ``v`` axis), degrees clockwise from north.
        width_m, length_m : float
            Size across the rows (columns) and along the rows (rows), metres.
        cols, rows : int
            Grid size.
        origin_alt : float
            Ground height at the corner, metres above the WGS84 ellipsoid.
        """
        values = (lat, lon, heading_deg, width_m, length_m)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"corner, heading and size must be finite numbers, got {values}")
        if not (-90.0 < lat < 90.0) or not (-180.0 <= lon <= 180.0):
            raise ValueError(f"corner out of range: lat {lat}, lon {lon}")
        if width_m <= 0 or length_m <= 0:
            raise ValueError(f"field size must be positive, got {width_m} x {length_m} m")
        _check_grid(cols, rows)
        return cls(
            origin_lat=float(lat),
            origin_lon=float(lon),
            origin_alt=float(origin_alt),
            heading_deg=float(heading_deg) % 360.0,
            width_m=float(width_m),
            length_m=float(length_m),
            cols=int(cols),
            rows=int(rows),
        )

    # ------------------------------------------------------------------ sizes
    @property
    def cell_width_m(self) -> float:
        """One cell's size across the rows (along ``u``), metres."""
        return self.width_m / self.cols

    @property
    def cell_length_m(self) -> float:
        """One cell's size along the rows (along ``v``), metres."""
        return self.length_m / self.rows

    @property
    def area_m2(self) -> float:
        """Field area, square metres."""
        return self.width_m * self.length_m

    # ------------------------------------------------------------------ frames
    def geodetic_to_enu(
        self, lat: ArrayLike, lon: ArrayLike, alt: ArrayLike = 0.0
    ) -> tuple[ArrayLike, ArrayLike, ArrayLike]:
        """Geodetic position to the field's ENU frame (pymap3d).

        Parameters
        ----------
        lat, lon : float or ndarray
            Degrees.
        alt : float or ndarray
            Metres above the field's ground (``origin_alt``), i.e. relative altitude.

        Returns
        -------
        e, n, u : float or ndarray
            East, north, up from the origin corner, metres.
        """
        return _plain(*pymap3d.geodetic2enu(
            lat, lon, np.add(alt, self.origin_alt), self.origin_lat, self.origin_lon,
            self.origin_alt,
        ))

    def enu_to_geodetic(
        self, e: ArrayLike, n: ArrayLike, u: ArrayLike = 0.0
    ) -> tuple[ArrayLike, ArrayLike, ArrayLike]:
        """ENU position (metres from the origin corner) to geodetic (pymap3d).

        Returns
        -------
        lat, lon : float or ndarray
            Degrees.
        alt : float or ndarray
            Metres above the field's ground (relative altitude).
        """
        lat, lon, h = pymap3d.enu2geodetic(
            e, n, u, self.origin_lat, self.origin_lon, self.origin_alt
        )
        return _plain(lat, lon, h - self.origin_alt)

    def enu_to_field(self, e: ArrayLike, n: ArrayLike) -> tuple[ArrayLike, ArrayLike]:
        """ENU east/north (metres) to field ``u`` (across rows), ``v`` (along rows), metres."""
        h = math.radians(self.heading_deg)
        c, s = math.cos(h), math.sin(h)
        # inverse of  east = u*cos(h) + v*sin(h),  north = -u*sin(h) + v*cos(h)
        return _plain(np.multiply(e, c) - np.multiply(n, s), np.multiply(e, s) + np.multiply(n, c))

    def field_to_enu(self, u: ArrayLike, v: ArrayLike) -> tuple[ArrayLike, ArrayLike]:
        """Field ``u``, ``v`` (metres) to ENU east, north (metres)."""
        h = math.radians(self.heading_deg)
        c, s = math.cos(h), math.sin(h)
        # east = u*cos(h) + v*sin(h),  north = -u*sin(h) + v*cos(h)
        return _plain(np.multiply(u, c) + np.multiply(v, s), np.multiply(v, c) - np.multiply(u, s))

    # ------------------------------------------------------------------ position -> cell
    def cells_of(self, lats: ArrayLike, lons: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Cells of many GPS positions at once.

        Parameters
        ----------
        lats, lons : array_like
            Degrees, any (broadcastable) shape.

        Returns
        -------
        cols, rows : ndarray of intp
            Same shape as the input; both ``-1`` where the position is outside the field
            or not a number.
        """
        lats, lons = _as_float_arrays(lats, lons)
        if self.bounds is not None:
            lat_min, lon_min, lat_max, lon_max = self.bounds
            # Eq. 7, dimensionally correct: col = floor((lon - lon_min) / (lon_max - lon_min) * N_x)
            fx = (lons - lon_min) * (self.cols / (lon_max - lon_min))
            fy = (lats - lat_min) * (self.rows / (lat_max - lat_min))
            return _cells_from_fractions(fx, fy, self.cols, self.rows)
        e, n, _ = pymap3d.geodetic2enu(
            lats, lons, self.origin_alt, self.origin_lat, self.origin_lon, self.origin_alt
        )
        return self._cells_of_field_enu(e, n)

    def cell_of(self, lat: float, lon: float) -> tuple[int, int] | None:
        """Cell ``(col, row)`` of one GPS position (degrees), or ``None`` when outside."""
        cols, rows = self.cells_of(np.array([lat], dtype=float), np.array([lon], dtype=float))
        if cols[0] < 0:
            return None
        return int(cols[0]), int(rows[0])

    def field_cell_of_enu(self, e: ArrayLike, n: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Cells of ENU positions (metres from the origin), ``-1`` outside.

        For a box field the position goes back to lat/lon and through Eq. 7, so this
        agrees exactly with :meth:`cells_of`.
        """
        e, n = _as_float_arrays(e, n)
        if self.bounds is not None:
            lat, lon, _ = self.enu_to_geodetic(e, n)
            return self.cells_of(lat, lon)
        return self._cells_of_field_enu(e, n)

    def _cells_of_field_enu(self, e: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u, v = self.enu_to_field(e, n)
        return _cells_from_fractions(
            u / self.cell_width_m, v / self.cell_length_m, self.cols, self.rows
        )

    def contains(self, lat: ArrayLike, lon: ArrayLike) -> bool | np.ndarray:
        """Whether GPS positions (degrees) lie inside the field."""
        scalar = np.ndim(lat) == 0 and np.ndim(lon) == 0
        cols, _ = self.cells_of(lat, lon)
        inside = cols >= 0
        return bool(inside) if scalar else inside

    # ------------------------------------------------------------------ cell -> position
    def _check_cells(self, col: ArrayLike, row: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        col_a, row_a = np.broadcast_arrays(np.asarray(col), np.asarray(row))
        if not (np.issubdtype(col_a.dtype, np.integer) and np.issubdtype(row_a.dtype, np.integer)):
            raise TypeError(f"cell indices must be integers, got {col_a.dtype}, {row_a.dtype}")
        bad = (col_a < 0) | (col_a >= self.cols) | (row_a < 0) | (row_a >= self.rows)
        if np.any(bad):
            raise ValueError(
                f"cell out of the {self.cols}x{self.rows} grid: "
                f"col {col_a[bad].ravel()[0]}, row {row_a[bad].ravel()[0]}"
            )
        return col_a, row_a

    def cell_center(self, col: ArrayLike, row: ArrayLike) -> tuple[ArrayLike, ArrayLike]:
        """Centre ``(lat, lon)`` in degrees of cell(s) ``(col, row)``.

        Raises ``ValueError`` for a cell outside the grid.
        """
        col_a, row_a = self._check_cells(col, row)
        if self.bounds is not None:
            lat_min, lon_min, lat_max, lon_max = self.bounds
            lat = lat_min + (row_a + 0.5) * ((lat_max - lat_min) / self.rows)
            lon = lon_min + (col_a + 0.5) * ((lon_max - lon_min) / self.cols)
        else:
            lat, lon = self._field_to_geodetic(
                (col_a + 0.5) * self.cell_width_m, (row_a + 0.5) * self.cell_length_m
            )
        return _plain(lat, lon)

    def cell_center_enu(self, col: ArrayLike, row: ArrayLike) -> tuple[ArrayLike, ArrayLike]:
        """Centre ``(east, north)`` in metres of cell(s) ``(col, row)`` in the ENU frame."""
        col_a, row_a = self._check_cells(col, row)
        if self.bounds is not None:
            lat, lon = self.cell_center(col_a, row_a)
            e, n, _ = self.geodetic_to_enu(lat, lon)
        else:
            e, n = self.field_to_enu(
                (col_a + 0.5) * self.cell_width_m, (row_a + 0.5) * self.cell_length_m
            )
        return _plain(e, n)

    def cell_corners(self, col: int, row: int) -> list[tuple[float, float]]:
        """The four corners ``(lat, lon)`` of one cell, counter-clockwise from its origin."""
        self._check_cells(col, row)
        return self._rectangle(col / self.cols, row / self.rows, (col + 1) / self.cols,
                               (row + 1) / self.rows)

    def field_corners(self) -> list[tuple[float, float]]:
        """The field's four corners ``(lat, lon)``, counter-clockwise from the origin."""
        return self._rectangle(0.0, 0.0, 1.0, 1.0)

    def field_shape(self) -> Polygon:
        """The field as a shapely polygon in ENU metres (its four corners)."""
        corners = [self.geodetic_to_enu(lat, lon)[:2] for lat, lon in self.field_corners()]
        return Polygon([(float(e), float(n)) for e, n in corners])

    def _rectangle(self, a0: float, b0: float, a1: float, b1: float) -> list[tuple[float, float]]:
        """Corners of the part of the field between normalised field coordinates."""
        a = np.array([a0, a1, a1, a0])
        b = np.array([b0, b0, b1, b1])
        if self.bounds is not None:
            lat_min, lon_min, lat_max, lon_max = self.bounds
            lats = lat_min + b * (lat_max - lat_min)
            lons = lon_min + a * (lon_max - lon_min)
        else:
            lats, lons = self._field_to_geodetic(a * self.width_m, b * self.length_m)
        # the field frame is a rotation of ENU, so this order is counter-clockwise seen
        # from above for every heading
        return [(float(la), float(lo)) for la, lo in zip(lats, lons, strict=True)]

    def _field_to_geodetic(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        e, n = self.field_to_enu(u, v)
        lat, lon, _ = pymap3d.enu2geodetic(
            e, n, 0.0, self.origin_lat, self.origin_lon, self.origin_alt
        )
        return np.asarray(lat), np.asarray(lon)


@dataclass(frozen=True)
class Geofence:
    """An inclusion fence: a polygon on the ground and a ceiling above the field's ground.

    Attributes
    ----------
    polygon : list of (lat, lon)
        Vertices, degrees, in order (either winding); not closed (first != last).
    polygon_enu : ndarray, shape (k, 2)
        The same vertices as ENU east, north in the field's frame, metres.
    max_alt_m : float
        Ceiling, metres above the field's ground.
    """

    polygon: list[tuple[float, float]]
    polygon_enu: np.ndarray
    max_alt_m: float

    @classmethod
    def from_polygon(
        cls, grid: GridMap, polygon: list[tuple[float, float]], max_alt_m: float
    ) -> Geofence:
        """A fence from lat/lon vertices (degrees), placed in ``grid``'s ENU frame."""
        lats = np.array([p[0] for p in polygon], dtype=float)
        lons = np.array([p[1] for p in polygon], dtype=float)
        e, n, _ = grid.geodetic_to_enu(lats, lons)
        return cls([(float(a), float(b)) for a, b in polygon], np.column_stack([e, n]),
                   float(max_alt_m))

    @classmethod
    def around_field(cls, grid: GridMap, margin_m: float, max_alt_m: float) -> Geofence:
        """The field's rectangle grown by ``margin_m`` metres on every side."""
        u = np.array([-margin_m, grid.width_m + margin_m, grid.width_m + margin_m, -margin_m])
        v = np.array([-margin_m, -margin_m, grid.length_m + margin_m, grid.length_m + margin_m])
        e, n = grid.field_to_enu(u, v)
        lat, lon, _ = grid.enu_to_geodetic(e, n)
        return cls([(float(a), float(b)) for a, b in zip(lat, lon, strict=True)],
                   np.column_stack([e, n]), float(max_alt_m))

    @property
    def shape(self) -> Polygon:
        """The fence as a shapely polygon in ENU metres (for containment of routes, areas)."""
        return Polygon(self.polygon_enu)

    def outside_part(self, geometry: shapely.Geometry) -> shapely.Geometry | None:
        """The part of an ENU ``geometry`` (metres) outside the fence, or None when it is
        all inside (boundary included, with a millimetre's tolerance for rounding)."""
        rest = geometry.difference(self.shape.buffer(1e-3))
        return None if rest.is_empty else rest

    def contains_enu(
        self, e: ArrayLike, n: ArrayLike, up: ArrayLike | None = None
    ) -> bool | np.ndarray:
        """Whether ENU positions (metres) are inside the polygon and, if ``up`` (metres
        above the field's ground) is given, not above the ceiling."""
        from matplotlib.path import Path  # lazy: only the fence check needs it

        scalar = np.ndim(e) == 0 and np.ndim(n) == 0 and np.ndim(up) == 0
        e_a, n_a = _as_float_arrays(e, n)
        inside = Path(self.polygon_enu).contains_points(
            np.column_stack([e_a.ravel(), n_a.ravel()])
        ).reshape(e_a.shape)
        if up is not None:
            up_a = np.broadcast_to(np.asarray(up, dtype=float), e_a.shape)
            inside &= up_a <= self.max_alt_m
        return bool(inside) if scalar else inside

    def distance_inside_m(self, e: float, n: float) -> float:
        """Horizontal distance (metres) from an ENU point to the nearest fence edge;
        negative when the point is outside."""
        p = np.array([e, n], dtype=float)
        a = self.polygon_enu
        b = np.roll(a, -1, axis=0)
        ab = b - a
        t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
        nearest = a + t[:, None] * ab
        d = float(np.min(np.hypot(*(nearest - p).T)))
        return d if self.contains_enu(e, n) else -d


def fence_polygon_problem(polygon_enu: np.ndarray) -> str | None:
    """What is wrong with a fence polygon (ENU metres, not closed), or None.

    A repeated vertex makes a zero-length edge (its distance is 0/0), a self-intersecting
    ring has no inside, and a sliver has no area: each is refused with the vertex or
    the point where it goes wrong. Validity is GEOS's (shapely), not hand-written.
    """
    xy = np.asarray(polygon_enu, dtype=float)
    if not np.isfinite(xy).all():
        return "vertices are not finite numbers"
    for i in range(len(xy)):
        for j in range(i + 1, len(xy)):
            if math.dist(xy[i], xy[j]) < MIN_VERTEX_SPACING_M:
                return f"vertices [{i}] and [{j}] are the same point; list each corner once"
    ring = Polygon(xy)
    if not ring.is_valid:
        reason = explain_validity(ring)
        where = ""
        if "[" in reason:
            name, _, rest = reason.partition("[")
            x, y = (float(v) for v in rest.rstrip("]").split()[:2])
            reason, where = name, f" at {x:.1f} m east, {y:.1f} m north of the field's origin"
        if reason.lower().startswith(("self-intersection", "ring self-intersection")):
            return f"the fence's edges cross each other{where}; list the corners in order " \
                   "around the fence"
        return f"not a simple polygon ({reason}{where})"
    if ring.area < 1.0:
        return f"encloses {ring.area:.2g} m^2; the vertices are (nearly) on one line"
    return None


def lat_lon_wrap_problem(grid: GridMap, shape: Polygon) -> str | None:
    """Why an ENU ``shape`` (metres, in ``grid``'s frame) cannot be written as lat/lon, or None.

    The flight itself works in the local ENU frame, where neither the antimeridian nor a
    pole is special; but the fence PX4 is given, the QGroundControl plan and every
    GeoJSON are lat/lon polygons, and one whose longitudes wrap from +180 to -180, or
    that holds a pole (every longitude), is drawn and enforced as a different area.
    """
    for name, pole_lat in (("North", 90.0), ("South", -90.0)):
        e, n, _ = pymap3d.geodetic2enu(pole_lat, grid.origin_lon, grid.origin_alt,
                                       grid.origin_lat, grid.origin_lon, grid.origin_alt)
        if shape.distance(shapely.Point(float(e), float(n))) < MIN_VERTEX_SPACING_M:
            return f"reaches the {name} Pole (lat {pole_lat:+g}), where longitudes meet"
    e, n = np.asarray(shape.exterior.coords, dtype=float).T
    _, lon, _ = pymap3d.enu2geodetic(e, n, 0.0, grid.origin_lat, grid.origin_lon, grid.origin_alt)
    # each vertex's longitude continued from the origin's, without wrapping at +-180
    lon = grid.origin_lon + (np.asarray(lon) - grid.origin_lon + 180.0) % 360.0 - 180.0
    past = np.abs(lon) - 180.0
    if np.max(past) > ANTIMERIDIAN_TOLERANCE_DEG:
        i = int(np.argmax(past))
        return (f"crosses the antimeridian (longitude 180), e.g. at {e[i]:.1f} m east, "
                f"{n[i]:.1f} m north of the field's origin")
    return None


def _check_grid(cols: int, rows: int) -> None:
    if int(cols) != cols or int(rows) != rows or cols < 1 or rows < 1:
        raise ValueError(f"grid size must be positive integers, got {cols} x {rows}")

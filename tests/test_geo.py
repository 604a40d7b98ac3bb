"""GridMap checked against independent geodesy (Vincenty distances and direct problems)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymap3d.vincenty import vdist, vreckon

from aqr_field.field.geo import GridMap

# the demo field near Franca, SP: about 104 m x 77 m
BOX = (-20.5400, -47.4010, -20.5393, -47.4000)
CORNER = (-20.5400, -47.4010)


# Vincenty measures on the ellipsoid, so the oracle comparisons use ground at height 0
# (a field 1000 m up is genuinely 1.6 cm wider per 100 m in ENU metres)
def box_map(cols: int = 10, rows: int = 10, origin_alt: float = 0.0) -> GridMap:
    return GridMap.from_bounds(*BOX, cols=cols, rows=rows, origin_alt=origin_alt)


def rotated_map(heading: float = 25.0) -> GridMap:
    return GridMap.from_corner(*CORNER, heading, 105.0, 75.0, cols=10, rows=10)


def reckon(lat: float, lon: float, dist_m: float, bearing_deg: float) -> tuple[float, float]:
    if dist_m < 0:
        dist_m, bearing_deg = -dist_m, bearing_deg + 180.0
    lat2, lon2 = vreckon(lat, lon, dist_m, bearing_deg % 360.0)
    return float(lat2), float(lon2)


def field_point(heading: float, u: float, v: float) -> tuple[float, float]:
    """Geodesic walk from the corner: ``v`` metres along the rows then ``u`` across."""
    lat, lon = reckon(*CORNER, v, heading) if v else CORNER
    return reckon(lat, lon, u, heading + 90.0) if u else (lat, lon)


def dist_m(a: tuple[float, float], b: tuple[float, float]) -> float:
    return float(vdist(a[0], a[1], b[0], b[1])[0])


# ---------------------------------------------------------------- box field (Eq. 7)
def test_box_size_matches_geodesic_distances():
    g = box_map()
    lat_mid = 0.5 * (BOX[0] + BOX[2])
    assert g.width_m == pytest.approx(dist_m((lat_mid, BOX[1]), (lat_mid, BOX[3])), abs=0.01)
    assert g.length_m == pytest.approx(dist_m((BOX[0], BOX[1]), (BOX[2], BOX[1])), abs=0.01)
    assert g.cell_width_m == pytest.approx(g.width_m / 10)
    assert 100 < g.width_m < 110 and 75 < g.length_m < 80


@pytest.mark.parametrize("col,row", [(0, 0), (9, 0), (0, 9), (9, 9), (4, 7)])
def test_box_cell_centre_round_trip_and_eq7(col, row):
    g = box_map()
    lat, lon = g.cell_center(col, row)
    assert g.cell_of(lat, lon) == (col, row)
    # Eq. 7 by hand: the centre sits half a cell in from the cell's south-west corner
    assert lon == pytest.approx(BOX[1] + (col + 0.5) * (BOX[3] - BOX[1]) / 10, abs=1e-12)
    assert lat == pytest.approx(BOX[0] + (row + 0.5) * (BOX[2] - BOX[0]) / 10, abs=1e-12)


def test_box_neighbouring_centres_are_one_cell_apart():
    g = box_map()
    c = g.cell_center(4, 4)
    east = g.cell_center(5, 4)
    north = g.cell_center(4, 5)
    assert dist_m(c, east) == pytest.approx(g.width_m / 10, abs=0.01)
    assert dist_m(c, north) == pytest.approx(g.length_m / 10, abs=0.01)
    # bearing east and north
    assert float(vdist(*c, *east)[1]) == pytest.approx(90.0, abs=0.01)
    assert float(vdist(*c, *north)[1]) % 360.0 == pytest.approx(0.0, abs=0.01)


def test_box_enu_matches_vincenty_polar_form():
    g = box_map()
    lat, lon = g.cell_center(7, 2)
    e, n, u = g.geodetic_to_enu(lat, lon)
    d, az = (float(x) for x in vdist(BOX[0], BOX[1], lat, lon))
    assert e == pytest.approx(d * math.sin(math.radians(az)), abs=0.01)
    assert n == pytest.approx(d * math.cos(math.radians(az)), abs=0.01)
    assert abs(u) < 0.01


def test_altitudes_are_relative_to_the_field_ground():
    g = box_map(origin_alt=1000.0)
    lat, lon = g.cell_center(7, 2)
    e, n, u = g.geodetic_to_enu(lat, lon, 15.0)
    assert u == pytest.approx(15.0, abs=0.01)
    back = g.enu_to_geodetic(e, n, u)
    assert back[0] == pytest.approx(lat, abs=1e-10) and back[1] == pytest.approx(lon, abs=1e-10)
    assert back[2] == pytest.approx(15.0, abs=1e-6)


def test_box_edges_are_half_open_and_outside_is_not_clamped():
    g = box_map()
    eps = 1e-9
    lat_min, lon_min, lat_max, lon_max = BOX
    mid_lat = lat_min + 0.45 * (lat_max - lat_min)  # inside row 4, clear of cell edges
    mid_lon = lon_min + 0.45 * (lon_max - lon_min)  # inside col 4
    assert g.cell_of(mid_lat, lon_min) == (0, 4)
    assert g.cell_of(mid_lat, lon_min - eps) is None
    assert g.cell_of(mid_lat, lon_max - eps) == (9, 4)
    assert g.cell_of(mid_lat, lon_max) is None
    assert g.cell_of(lat_max - eps, mid_lon) == (4, 9)
    assert g.cell_of(lat_max + 1.0, mid_lon) is None
    assert g.cell_of(lat_min - eps, mid_lon) is None
    assert g.cell_of(float("nan"), mid_lon) is None


def test_cells_of_array_matches_scalar_and_marks_outside():
    g = box_map()
    rng = np.random.default_rng(3)
    lats = rng.uniform(BOX[0] - 0.0002, BOX[2] + 0.0002, size=(40, 25))
    lons = rng.uniform(BOX[1] - 0.0002, BOX[3] + 0.0002, size=(40, 25))
    lats[0, 0] = np.nan
    cols, rows = g.cells_of(lats, lons)
    assert cols.shape == rows.shape == (40, 25)
    assert cols.dtype.kind == "i"
    for i, j in [(0, 0), (1, 2), (39, 24), (17, 8)] + [(k, k % 25) for k in range(40)]:
        cell = g.cell_of(lats[i, j], lons[i, j])
        assert (int(cols[i, j]), int(rows[i, j])) == ((-1, -1) if cell is None else cell)
    outside = (lats < BOX[0]) | (lats >= BOX[2]) | (lons < BOX[1]) | (lons >= BOX[3])
    outside |= np.isnan(lats)
    assert np.array_equal(cols == -1, outside) and np.array_equal(rows == -1, outside)
    assert 0 < outside.sum() < outside.size
    assert cols[~outside].min() == 0 and cols[~outside].max() == 9


def test_enu_cells_agree_with_gps_cells_on_a_box():
    g = box_map()
    rng = np.random.default_rng(5)
    e = rng.uniform(-10, g.width_m + 10, 2000)
    n = rng.uniform(-10, g.length_m + 10, 2000)
    lat, lon, _ = g.enu_to_geodetic(e, n)
    assert np.array_equal(np.stack(g.field_cell_of_enu(e, n)), np.stack(g.cells_of(lat, lon)))


def test_cell_center_array_input_and_bad_cells():
    g = box_map(cols=4, rows=3)
    cols, rows = np.meshgrid(np.arange(4), np.arange(3))
    lats, lons = g.cell_center(cols, rows)
    assert lats.shape == (3, 4)
    back_c, back_r = g.cells_of(lats, lons)
    assert np.array_equal(back_c, cols) and np.array_equal(back_r, rows)
    with pytest.raises(ValueError, match="out of the 4x3 grid"):
        g.cell_center(4, 0)
    with pytest.raises(ValueError):
        g.cell_center_enu(np.array([0, 1]), np.array([0, -1]))


@pytest.mark.parametrize(
    "args",
    [
        (-20.5, -47.4, -20.6, -47.3),  # inverted latitude
        (-20.6, -47.3, -20.5, -47.4),  # inverted longitude
        (-95.0, -47.4, -20.5, -47.3),
        (float("nan"), -47.4, -20.5, -47.3),
    ],
)
def test_from_bounds_rejects_bad_boxes(args):
    with pytest.raises(ValueError):
        GridMap.from_bounds(*args)


def test_from_corner_rejects_bad_size():
    with pytest.raises(ValueError):
        GridMap.from_corner(*CORNER, 10.0, -5.0, 20.0)
    with pytest.raises(ValueError):
        GridMap.from_corner(*CORNER, 10.0, 5.0, 20.0, cols=0)


# ---------------------------------------------------------------- rotated field
@pytest.mark.parametrize("heading", [0.0, 25.0, 90.0, 200.0, 333.0])
def test_rotated_field_corners_match_geodesic_walk(heading):
    g = rotated_map(heading)
    expected = [
        field_point(heading, 0, 0),
        field_point(heading, 105.0, 0),
        field_point(heading, 105.0, 75.0),
        field_point(heading, 0, 75.0),
    ]
    for got, want in zip(g.field_corners(), expected, strict=True):
        assert dist_m(got, want) < 0.02


@pytest.mark.parametrize("heading", [25.0, 140.0])
def test_rotated_field_points_inside_each_corner(heading):
    g = rotated_map(heading)
    inset, outset = 0.5, -0.5
    for (u, v), cell in {
        (0.0, 0.0): (0, 0),
        (105.0, 0.0): (9, 0),
        (105.0, 75.0): (9, 9),
        (0.0, 75.0): (0, 9),
    }.items():
        du = inset if u == 0 else -inset
        dv = inset if v == 0 else -inset
        assert g.cell_of(*field_point(heading, u + du, v + dv)) == cell
        assert g.cell_of(*field_point(heading, u + (outset if u == 0 else -outset), v + dv)) is None
        assert g.cell_of(*field_point(heading, u + du, v + (outset if v == 0 else -outset))) is None


def test_rotated_cell_centres_round_trip_and_spacing():
    g = rotated_map(25.0)
    cols, rows = np.meshgrid(np.arange(10), np.arange(10))
    lats, lons = g.cell_center(cols, rows)
    back_c, back_r = g.cells_of(lats, lons)
    assert np.array_equal(back_c, cols) and np.array_equal(back_r, rows)
    # centre (3, 4) from an independent geodesic walk
    assert dist_m((lats[4, 3], lons[4, 3]), field_point(25.0, 3.5 * 10.5, 4.5 * 7.5)) < 0.02
    # next column is 10.5 m away across the rows (bearing 115), next row 7.5 m along them
    d_col, az_col = (float(x) for x in vdist(lats[4, 3], lons[4, 3], lats[4, 4], lons[4, 4]))
    d_row, az_row = (float(x) for x in vdist(lats[4, 3], lons[4, 3], lats[5, 3], lons[5, 3]))
    assert d_col == pytest.approx(10.5, abs=0.01) and az_col == pytest.approx(115.0, abs=0.05)
    assert d_row == pytest.approx(7.5, abs=0.01) and az_row == pytest.approx(25.0, abs=0.05)


def test_rotated_enu_field_frames_are_inverse_and_follow_the_contract():
    g = rotated_map(25.0)
    h = math.radians(25.0)
    e, n = g.field_to_enu(10.0, 20.0)
    assert e == pytest.approx(10 * math.cos(h) + 20 * math.sin(h))
    assert n == pytest.approx(-10 * math.sin(h) + 20 * math.cos(h))
    u, v = g.enu_to_field(e, n)
    assert (u, v) == (pytest.approx(10.0), pytest.approx(20.0))
    ce, cn = g.cell_center_enu(0, 0)
    assert g.enu_to_field(ce, cn) == (pytest.approx(5.25), pytest.approx(3.75))
    cols, rows = g.field_cell_of_enu(np.array([ce, -1.0]), np.array([cn, 0.0]))
    assert cols.tolist() == [0, -1] and rows.tolist() == [0, -1]


def test_contains_scalar_and_array():
    g = rotated_map(25.0)
    inside = g.cell_center(5, 5)
    outside = field_point(25.0, -3.0, 30.0)
    assert g.contains(*inside) is True and g.contains(*outside) is False
    got = g.contains(np.array([inside[0], outside[0]]), np.array([inside[1], outside[1]]))
    assert got.tolist() == [True, False]

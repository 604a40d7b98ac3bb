"""Ground control points: the map registered to surveyed ArUco markers (SPEC "Real inputs")."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares

from aqr_field.errors import ConfigError
from aqr_field.perception.detection_map import DetectionMap
from aqr_field.perception.gcp import find_markers, fit_registration, read_odm_gcp_file


def _similarity(params, x):
    log_s, theta, tx, ty = params
    c, s = np.cos(theta), np.sin(theta)
    return np.exp(log_s) * x @ np.array([[c, -s], [s, c]]).T + [tx, ty]


def test_three_gcp_registration_matches_an_independent_least_squares_solution():
    rng = np.random.default_rng(4)
    surveyed = np.array([[5.0, 3.0], [95.0, 10.0], [40.0, 70.0]])
    # the map: rotated 0.4 deg, scaled 1.002, shifted (1.1, -0.7) m, 3 cm of noise each
    truth = (np.log(1.002), np.radians(0.4), 1.1, -0.7)
    mapped = _similarity(truth, surveyed) + rng.normal(0, 0.03, surveyed.shape)
    reg = fit_registration(mapped, surveyed)
    # independent: the non-linear parameters (scale, angle, shift) by scipy's solver
    sol = least_squares(lambda p: (_similarity(p, mapped) - surveyed).ravel(), np.zeros(4))
    np.testing.assert_allclose(reg.apply(mapped), _similarity(sol.x, mapped), atol=1e-8)
    scale = np.sqrt(np.linalg.det(reg.matrix))
    assert scale == pytest.approx(np.exp(sol.x[0]), abs=1e-9)
    assert np.degrees(np.arctan2(reg.matrix[1, 0], reg.matrix[0, 0])) == pytest.approx(
        np.degrees(sol.x[1]), abs=1e-7)
    # and it undoes the map's error at a point away from the markers
    far = np.array([[60.0, 40.0]])
    assert np.linalg.norm(reg.apply(_similarity(truth, far)) - far) < 0.1


def test_one_or_two_markers_shift_the_map():
    reg = fit_registration([[1.0, 1.0], [3.0, 1.0]], [[0.0, 0.5], [2.0, 0.7]])
    np.testing.assert_allclose(reg.shift, [-1.0, -0.4])
    np.testing.assert_allclose(reg.matrix, np.eye(2))


def _lattice(seed=0):
    rng = np.random.default_rng(seed)
    e, n = np.meshgrid(np.arange(6) * 3.5, np.arange(30) * 1.5, indexing="ij")
    return np.column_stack([e.ravel(), n.ravel()]) + rng.normal(0, 0.1, (180, 2))


def _gm_bias(n, seed=2, sigma=1.5):
    a = np.exp(-1.5 / 30)
    rng = np.random.default_rng(seed)
    b = [rng.normal(0, sigma, 2)]
    for _ in range(n - 1):
        b.append(a * b[-1] + sigma * np.sqrt(1 - a * a) * rng.normal(0, 1, 2))
    return np.array(b)


@pytest.mark.parametrize("with_gcps", [False, True])
def test_the_map_registered_to_three_markers_sits_on_them(with_gcps):
    """A map flown through a wandering GPS bias sits off by the bias's flight average;
    registered to three markers it sits within centimetres."""
    xy = _lattice()
    gcps = [(1, 1.75, 5.0, 0.0), (2, 15.75, 20.0, 0.0), (3, 8.75, 40.0, 0.0)]
    starts = list(np.arange(0.0, 38.0, 3.0)) * 2
    bias = _gm_bias(len(starts))
    dmap = DetectionMap()
    if with_gcps:
        dmap.set_gcps(gcps)
    rng = np.random.default_rng(5)
    for k, start in enumerate(starts):
        seen = (xy[:, 1] >= start) & (xy[:, 1] < start + 9.0)
        pts = xy[seen] + bias[k] + rng.normal(0, 0.05, (int(seen.sum()), 2))
        n = len(pts)
        dmap.add_frame(pts[:, 0], pts[:, 1], np.zeros(n, int), np.full(n, 0.8),
                       np.full(n, 0.1), 1.5 * k)
        if with_gcps:
            vis = [g for g in gcps if start <= g[2] < start + 9.0]
            if vis:
                at = np.array([g[1:3] for g in vis]) + bias[k] + rng.normal(0, 0.03, (len(vis), 2))
                dmap.add_markers(np.array([g[0] for g in vis]), at[:, 0], at[:, 1])
    dmap.refine()
    got = dmap.positions()
    nearest = np.argmin(np.linalg.norm(got[:, None] - xy[None], axis=2), axis=1)
    offset = np.linalg.norm((got - xy[nearest]).mean(axis=0))
    if with_gcps:
        assert dmap.registration is not None and dmap.registration.points == 3
        assert offset < 0.05
    else:
        assert offset > 0.3  # the bias's flight average: what the markers remove


def test_markers_are_found_in_a_rendered_frame_and_georeferenced_to_the_survey():
    from aqr_field.field.camera import Camera
    from aqr_field.perception.georef import camera_extrinsics, georeference
    from aqr_field.vehicles.base import CameraPoseStamp
    from sim_backend.markers import GroundMarker
    from sim_backend.plantation import generate_plantation
    from sim_backend.renderer import render

    cam = Camera(640, 360, 60.0)
    pose = CameraPoseStamp(20.0, 30.0, 15.0, 25.0, -90.0)
    R, t = camera_extrinsics(pose)
    marker = GroundMarker(3, 21.0, 31.0, 0.0, 1.0)
    img = render(cam.intrinsics(), R, t, 640, 360, generate_plantation(0), 0, markers=[marker])
    ids, centres = find_markers(img, {3, 7})
    assert ids.tolist() == [3]
    g = georeference(cam, pose, centres, plane_up_m=np.zeros(1))
    assert np.hypot(g.east[0] - 21.0, g.north[0] - 31.0) < 0.05
    none, _ = find_markers(render(cam.intrinsics(), R, t, 640, 360, generate_plantation(0), 0))
    assert none.size == 0


def test_an_odm_gcp_file_in_utm_or_lon_lat_imports(tmp_path):
    from pyproj import Transformer

    lat, lon = -20.5395, -47.4005
    x, y = Transformer.from_crs(4326, 32723, always_xy=True).transform(lon, lat)
    for header in ("WGS84 UTM 23S", "+proj=utm +zone=23 +south +datum=WGS84 +units=m +no_defs",
                   "EPSG:32723"):
        f = tmp_path / "gcp_list.txt"
        f.write_text(f"{header}\n{x} {y} 1001.5 320 180 IMG_0001.JPG gcp7\n"
                     f"{x + 0.02} {y - 0.02} 1001.5 100 90 IMG_0002.JPG gcp7\n")
        (p,) = read_odm_gcp_file(f)
        assert p.id == 7 and p.alt == 1001.5
        assert (p.lat, p.lon) == (pytest.approx(lat, abs=2e-7), pytest.approx(lon, abs=2e-7))
    f.write_text(f"EPSG:4326\n{lon} {lat} 1000 1 1 a.jpg 12\n")
    (p,) = read_odm_gcp_file(f)
    assert (p.id, p.lat, p.lon) == (12, pytest.approx(lat), pytest.approx(lon))


@pytest.mark.parametrize("text, words", [
    ("", "empty"),
    ("EPSG:999999\n1 2 3 4 5 a.jpg g1\n", "projection"),
    ("EPSG:4326\n1 2 3 4 5 a.jpg\n", "line 2"),
    ("EPSG:4326\n-47 -20 3 4 5 a.jpg marker\n", "no marker id"),
])
def test_a_bad_gcp_file_is_one_line(tmp_path, text, words):
    f = tmp_path / "gcp_list.txt"
    f.write_text(text)
    with pytest.raises(ConfigError, match=words) as err:
        read_odm_gcp_file(f)
    assert "\n" not in str(err.value)

"""Georeferencing against an independent ray-plane computation, and the detection map."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from aqr_field.field.camera import Camera, project_points
from aqr_field.perception.detection_map import DetectionMap
from aqr_field.perception.georef import georeference
from aqr_field.vehicles.base import CameraPoseStamp


def _independent_ground_point(cam: Camera, pose: CameraPoseStamp, u: float, v: float):
    """The ray through pixel (u, v) meets z = 0: built from angles, solved as a linear system.

    The camera starts looking north, level (x right = east, y down, z forward = north);
    it is pitched about its right axis, then yawed clockwise about up.
    """
    f = (cam.width_px / 2) / math.tan(math.radians(cam.hfov_deg) / 2)
    d_cam = np.array([(u - cam.width_px / 2) / f, (v - cam.height_px / 2) / f, 1.0])
    level = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], float)  # columns: cam x, y, z in ENU
    pitch = Rotation.from_rotvec(np.radians(pose.pitch_deg) * np.array([1.0, 0, 0]))
    yaw = Rotation.from_rotvec(-np.radians(pose.yaw_deg) * np.array([0, 0, 1.0]))
    d = yaw.apply(pitch.apply(level @ d_cam))
    c = np.array([pose.east_m, pose.north_m, pose.up_m])
    # c + s d = (x, y, 0): three equations in s, x, y
    A = np.array([[d[0], -1, 0], [d[1], 0, -1], [d[2], 0, 0]])
    s, x, y = np.linalg.solve(A, -c)
    assert s > 0
    return x, y


def test_georeference_matches_an_independent_ray_plane_solution_oblique_and_yawed():
    cam = Camera(640, 360, 60.0)
    pose = CameraPoseStamp(12.0, -5.0, 15.0, 37.0, -55.0)
    pixels = np.array([[320, 180], [10, 350], [630, 20], [100, 200], [500, 300.5]])
    got = georeference(cam, pose, pixels, position_sigma_m=1.0)
    assert got.valid.all()
    for (u, v), e, n in zip(pixels, got.east, got.north, strict=True):
        x, y = _independent_ground_point(cam, pose, u, v)
        assert math.hypot(e - x, n - y) < 1e-6
    # and it inverts the forward camera model
    back, depth = project_points(cam, pose, np.column_stack([got.east, got.north, 0 * got.east]))
    assert (depth > 0).all()
    np.testing.assert_allclose(back, pixels, atol=1e-6)
    # the image centre at -55 deg pitch lands 15 / tan(55 deg) ahead along the yaw
    ahead = 15.0 / math.tan(math.radians(55.0))
    assert math.hypot(got.east[0] - 12.0, got.north[0] + 5.0) == pytest.approx(ahead, abs=1e-6)


def test_sky_rays_are_invalid_and_sigma_grows_with_distance_and_gps():
    cam = Camera(640, 360, 60.0)
    pose = CameraPoseStamp(0.0, 0.0, 15.0, 0.0, -10.0)  # nearly level: the top rows see sky
    got = georeference(cam, pose, np.array([[320, 0], [320, 359]]))
    assert not got.valid[0] and got.valid[1] and np.isnan(got.east[0])
    nadir = CameraPoseStamp(0.0, 0.0, 15.0, 0.0, -90.0)
    near = georeference(cam, nadir, np.array([[320, 180]]), position_sigma_m=0.0)
    edge = georeference(cam, nadir, np.array([[639, 359]]), position_sigma_m=0.0)
    assert 0 < near.sigma_m[0] < edge.sigma_m[0]
    noisy = georeference(cam, nadir, np.array([[320, 180]]), position_sigma_m=1.5)
    assert noisy.sigma_m[0] >= 1.5


def test_detection_map_merges_views_of_one_plant_and_keeps_neighbours_apart():
    dmap = DetectionMap()
    rng = np.random.default_rng(0)
    plants = [(0.0, 0.0), (0.0, 1.5), (3.5, 0.0)]
    for k in range(5):
        for i, (e, n) in enumerate(plants):
            cls = 1 if i == 0 else 0
            dmap.add(e + rng.normal(0, 0.1), n + rng.normal(0, 0.1), cls, 0.8, 0.2, float(k))
    assert len(dmap) == 3
    assert [p.views for p in dmap.plants] == [5, 5, 5]
    assert [p.class_id for p in dmap.positives()] == [1]
    first = dmap.plants[0]
    assert math.hypot(first.east, first.north) < 0.15
    assert first.sigma_m == pytest.approx(0.2 / math.sqrt(5))
    assert (first.first_seen_s, first.last_seen_s) == (0.0, 4.0)


def test_map_scoring_counts_recall_precision_and_duplicates_by_hand():
    from aqr_field.perception.scoring import score_positions

    truth = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    # plant 0 found twice (a revisit), plant 1 found 1.2 m off, plant 2 missed, one false
    mapped = np.array([[0.3, 0.0], [-0.5, 0.4], [10.0, 1.2], [30.0, 0.0]])
    s = score_positions(mapped, truth, match_m=2.0)
    # one to one: the revisit is a false positive (counted as a duplicate too)
    assert (s.matched, s.truth, s.detected, s.duplicates) == (2, 3, 4, 1)
    assert s.recall == pytest.approx(2 / 3) and s.precision == pytest.approx(2 / 4)
    np.testing.assert_allclose(sorted(s.errors_m), [0.3, 1.2])
    tight = score_positions(mapped, truth, match_m=1.0)
    assert (tight.matched, tight.duplicates) == (1, 1)

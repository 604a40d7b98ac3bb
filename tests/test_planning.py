"""Orbit planner: geometry against independent calculations, clearance against brute force."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pymap3d
import pytest
from pymap3d.vincenty import vdist

from aqr_field.errors import ConfigError
from aqr_field.field.camera import Camera, project_points
from aqr_field.field.geo import GridMap
from aqr_field.planning.orbit import plan_orbit
from aqr_field.vehicles.base import CameraPoseStamp
from sim_backend.plantation import DISEASED, generate_plantation


def plants(*specs):
    """Plant map from (east, north, height, canopy radius) tuples."""
    if not specs:
        return SimpleNamespace(
            x_m=np.zeros(0), y_m=np.zeros(0), height_m=np.zeros(0), canopy_radius_m=np.zeros(0)
        )
    x, y, h, r = (np.array(c, dtype=float) for c in zip(*specs, strict=True))
    return SimpleNamespace(x_m=x, y_m=y, height_m=h, canopy_radius_m=r)


def clearance(wp, field, min_clearance):
    """Smallest horizontal gap from the waypoint to a canopy it is not safely above."""
    gaps = [
        math.hypot(wp.east - x, wp.north - y) - r
        for x, y, h, r in zip(
            field.x_m, field.y_m, field.height_m, field.canopy_radius_m, strict=True
        )
        if wp.up < h + min_clearance
    ]
    return min(gaps, default=math.inf)


def test_paper_orbit_in_the_open_is_12_waypoints_1_2_m_out():
    plan = plan_orbit((20.0, 30.0), 1.8, plants())
    assert len(plan.waypoints) == 12 and plan.dropped == []
    for wp in plan.waypoints:
        assert math.hypot(wp.east - 20.0, wp.north - 30.0) == pytest.approx(1.2, abs=1e-12)
        assert wp.moved_m == 0.0 and wp.lat is None
    assert sorted(w.up for w in plan.waypoints) == [0.5] * 6 + [2.0] * 6
    low = [w for w in plan.waypoints if w.up == 0.5]
    bearings = [math.degrees(math.atan2(w.east - 20.0, w.north - 30.0)) % 360 for w in low]
    assert bearings == pytest.approx([0, 60, 120, 180, 240, 300], abs=1e-9)
    assert [w.azimuth_deg for w in low] == pytest.approx(bearings)
    # high pass flown back the other way: the change of pass is a climb in place
    assert plan.waypoints[6].azimuth_deg == plan.waypoints[5].azimuth_deg


def test_yaw_and_pitch_point_the_camera_at_the_centroid():
    h = 1.8
    plan = plan_orbit((5.0, -3.0), h, plants(), start_azimuth_deg=17.0)
    centroid = np.array([5.0, -3.0, h / 2])
    for wp in plan.waypoints:
        yaw, pitch = math.radians(wp.yaw_deg), math.radians(wp.pitch_deg)
        look = np.array(
            [math.sin(yaw) * math.cos(pitch), math.cos(yaw) * math.cos(pitch), math.sin(pitch)]
        )
        to_centroid = centroid - [wp.east, wp.north, wp.up]
        assert look @ to_centroid / np.linalg.norm(to_centroid) == pytest.approx(1.0, abs=1e-12)
        # and through the camera model: the centroid lands on the image centre
        pose = CameraPoseStamp(wp.east, wp.north, wp.up, wp.yaw_deg, wp.pitch_deg)
        uv, z = project_points(Camera(), pose, centroid[None])
        assert uv[0] == pytest.approx([960, 540], abs=1e-6) and z[0] > 0
    low, high = plan.waypoints[0], plan.waypoints[-1]
    assert low.pitch_deg == pytest.approx(math.degrees(math.atan(0.4 / 1.2)))  # looks up
    assert high.pitch_deg == pytest.approx(-math.degrees(math.atan(1.1 / 1.2)))  # looks down


def test_lat_lon_agree_with_pymap3d_and_geodesic_distance():
    grid = GridMap.from_bounds(-21.2300, -47.8100, -21.2293, -47.8090)
    plan = plan_orbit((40.0, 35.0), 1.8, plants(), grid=grid)
    plant_lat, plant_lon, _ = pymap3d.enu2geodetic(40.0, 35.0, 0.0, -21.2300, -47.8100, 0.0)
    for wp in plan.waypoints:
        lat, lon, alt = pymap3d.enu2geodetic(wp.east, wp.north, wp.up, -21.2300, -47.8100, 0.0)
        assert (wp.lat, wp.lon) == pytest.approx((lat, lon), abs=1e-10)
        assert wp.alt_rel == pytest.approx(wp.up, abs=1e-3)
        dist_m, bearing = vdist(plant_lat, plant_lon, wp.lat, wp.lon)
        assert float(dist_m) == pytest.approx(1.2, abs=1e-3)
        assert (float(bearing) - wp.azimuth_deg + 180) % 360 - 180 == pytest.approx(0, abs=0.1)


def test_neighbour_1_5_m_away_forces_moves_or_drops():
    # the paper's case: a row neighbour 1.5 m north with a 0.6 m canopy, taller than both passes
    field = plants((0.0, 1.5, 1.8, 0.6))
    plan = plan_orbit((0.0, 0.0), 1.8, field, min_clearance_m=0.5)
    north = [d for d in plan.dropped if d.azimuth_deg == 0.0]
    assert len(north) == 2  # straight at the neighbour: no clear spot within 1 m further out
    assert all("inside the canopy of plant 0" in d.reason for d in north)
    for wp in plan.waypoints:
        assert clearance(wp, field, 0.5) >= 0.5 - 1e-6
    # azimuths 60 and 300: |(1.2 sin 60, 1.2 cos 60) - (0, 1.5)| - 0.6 = 0.775 m: clear
    gap = math.hypot(1.2 * math.sin(math.radians(60)), 1.5 - 1.2 * math.cos(math.radians(60)))
    assert gap - 0.6 > 0.5
    assert plan.moved == [] and len(plan.waypoints) == 10
    assert len(plan.summary()) == 2


def test_push_is_the_smallest_that_clears():
    field = plants((0.0, 1.5, 1.8, 0.9))  # a wide mature canopy: azimuth 60 is 0.475 m off
    plan = plan_orbit(
        (0.0, 0.0), 1.8, field, start_azimuth_deg=60.0, n_azimuths=1, pass_alts_m=(0.5,)
    )
    (wp,) = plan.waypoints
    assert wp.moved_m > 0
    assert clearance(wp, field, 0.5) == pytest.approx(0.5, abs=1e-6)
    # independently: solve |(s sin60, s cos60) - (0, 1.5)| = 0.9 + 0.5 for the larger root
    b = 1.5 * math.cos(math.radians(60))
    s = b + math.sqrt(b * b - 1.5**2 + 1.4**2)
    assert wp.moved_m == pytest.approx(s - 1.2, abs=1e-6)


def test_low_neighbour_only_blocks_the_low_pass():
    field = plants((0.0, 1.5, 0.3, 0.4))  # a seedling: 0.3 m tall
    plan = plan_orbit((0.0, 0.0), 1.8, field, start_azimuth_deg=0.0)
    assert {(d.azimuth_deg, d.pass_alt_m) for d in plan.dropped} | {
        (w.azimuth_deg, w.pass_alt_m) for w in plan.moved
    } <= {(a, 0.5) for a in (0.0, 60.0, 300.0)}
    assert all(w.moved_m == 0 for w in plan.waypoints if w.pass_alt_m == 2.0)
    assert len([w for w in plan.waypoints if w.pass_alt_m == 2.0]) == 6


def test_target_in_the_map_is_not_its_own_neighbour_but_can_be_checked():
    field = plants((3.0, 3.0, 1.8, 0.9))
    assert len(plan_orbit((3.0, 3.0), 1.8, field).waypoints) == 12
    plan = plan_orbit((3.0, 3.0), 1.8, field, plant_radius_m=0.9)
    assert [w.moved_m for w in plan.waypoints] == pytest.approx([0.2] * 12)
    assert all(math.hypot(w.east - 3, w.north - 3) == pytest.approx(1.4) for w in plan.waypoints)


@pytest.mark.parametrize("seed", range(3))
def test_real_plantation_every_kept_waypoint_is_clear(seed):
    field = generate_plantation(seed)
    sick = np.flatnonzero(field.stage == DISEASED)
    i = sick[len(sick) // 2]
    plan = plan_orbit(
        (field.x_m[i], field.y_m[i]),
        field.height_m[i],
        field,
        plant_radius_m=field.canopy_radius_m[i],
    )
    assert len(plan.waypoints) + len(plan.dropped) == 12
    assert plan.moved or plan.dropped  # the paper's 1.2 m orbit is never clear in a row
    me = plants((field.x_m[i], field.y_m[i], field.height_m[i], field.canopy_radius_m[i]))
    for wp in plan.waypoints:
        assert clearance(wp, field, 0.5) >= 0.5 - 1e-6
        assert clearance(wp, me, 0.5) >= 0.5 - 1e-6
        assert 0.0 <= wp.moved_m <= 1.0


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"radius_m": 0.0}, "orbit.radius_m"),
        ({"n_azimuths": 0}, "orbit.azimuths"),
        ({"pass_alts_m": (0.5, -1.0)}, "altitudes.orbit_passes_m"),
        ({"min_clearance_m": -0.1}, "safety.min_clearance_m"),
        ({"plant_height_m": 0.0}, "plant height"),
    ],
)
def test_bad_parameters_are_config_errors(kwargs, field):
    args = {"center_enu": (0, 0), "plant_height_m": 1.8, "neighbours": None, **kwargs}
    with pytest.raises(ConfigError, match=field):
        plan_orbit(**args)

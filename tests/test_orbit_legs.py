"""Orbit legs keep their clearance, not only the waypoints: geometry, and the true track."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
import yaml
from exec_support import fly

from aqr_field.planning.orbit import leg_clearance_m, plan_orbit
from sim_backend.plantation import generate_plantation

MISSIONS = Path(__file__).resolve().parents[1] / "missions"


class _Plants:
    def __init__(self, x, y, height, radius):
        self.x_m, self.y_m = np.asarray(x, float), np.asarray(y, float)
        self.height_m, self.canopy_radius_m = np.asarray(height, float), np.asarray(radius, float)


def _sampled_clearance(a, b, plants, n=8001) -> float:
    """Brute force: the leg sampled every ~1 mm, each sample's nearest canopy edge."""
    t = np.linspace(0.0, 1.0, n)[:, None]
    pts = np.asarray(a, float)[:2] + t * (np.asarray(b, float)[:2] - np.asarray(a, float)[:2])
    low = min(a[2], b[2])
    keep = low < plants.height_m
    if not keep.any():
        return np.inf
    d = np.hypot(pts[:, :1] - plants.x_m[keep], pts[:, 1:] - plants.y_m[keep])
    return float((d - plants.canopy_radius_m[keep]).min())


def test_leg_clearance_matches_brute_force_sampling():
    rng = np.random.default_rng(12)
    for _ in range(120):
        plants = _Plants(rng.uniform(-3, 3, 5), rng.uniform(-3, 3, 5),
                         rng.uniform(0.3, 2.5, 5), rng.uniform(0.2, 0.9, 5))
        a = (*rng.uniform(-3, 3, 2), rng.uniform(0.2, 2.5))
        b = (*rng.uniform(-3, 3, 2), rng.uniform(0.2, 2.5))
        assert leg_clearance_m(a, b, plants) == pytest.approx(
            _sampled_clearance(a, b, plants), abs=2e-3
        )


def test_a_dropped_waypoint_leaves_no_chord_through_a_canopy():
    # a neighbour 1.9 m east drops the 60-120 deg waypoints; the straight 0 -> 180 deg...
    # leg it leaves (at 0.5 m) would cut its canopy: the plan crosses above it instead
    nbr = _Plants([1.9], [0.0], [1.8], [0.8])
    plan = plan_orbit((0.0, 0.0), 1.6, nbr, min_clearance_m=0.5, plant_radius_m=0.6)
    assert plan.dropped
    assert plan.transit_up == pytest.approx(2.0 + 0.5)  # above the high pass and every top
    both = _Plants([1.9, 0.0], [0.0, 0.0], [1.8, 1.6], [0.8, 0.6])
    prev = None
    for wp, via in zip(plan.waypoints, plan.approach, strict=True):
        path = ([prev] if prev else []) + via + [(wp.east, wp.north, wp.up)]
        for a, b in itertools.pairwise(path):
            assert leg_clearance_m(a, b, both) >= 0.5 - 1e-9, (a, b)
        prev = (wp.east, wp.north, wp.up)
    assert plan.approach[0] == [(plan.waypoints[0].east, plan.waypoints[0].north,
                                 plan.transit_up)]  # in from above


def test_every_orbit_leg_of_a_real_plantation_is_clear():
    plants = generate_plantation(4, width_m=40, length_m=30)
    for i in np.flatnonzero(plants.positive)[:15]:
        c = (float(plants.x_m[i]), float(plants.y_m[i]))
        plan = plan_orbit(c, float(plants.height_m[i]), plants, min_clearance_m=0.5,
                          plant_radius_m=float(plants.canopy_radius_m[i]))
        path = []
        for wp, via in zip(plan.waypoints, plan.approach, strict=True):
            path += via + [(wp.east, wp.north, wp.up)]
        for a, b in itertools.pairwise(path):
            assert leg_clearance_m(a, b, plants) >= 0.5 - 1e-9


def test_the_demo_capture_drones_true_track_keeps_clear_of_every_canopy(tmp_path):
    doc = yaml.safe_load((MISSIONS / "demo.yaml").read_text())
    doc["scout"]["steps"], doc["capture"]["steps"] = 30, 24
    doc["policy"], doc["output"] = str(MISSIONS / doc["policy"]), str(tmp_path / "runs")
    path = tmp_path / "demo_like.yaml"
    path.write_text(yaml.safe_dump(doc))
    track = []

    def sample_truth(fleet, mission):
        world, drone = fleet.world, fleet.world.vehicles["capture"]

        def sample():
            track.append(drone.true_enu())
            world.schedule(world.clock.now() + 0.1, sample)

        world.schedule(0.1, sample)

    summary, fleet, ex = fly(path, tmp_path / "run", setup=sample_truth)
    assert summary["orbits"] >= 1
    p = fleet.plants
    x, y = np.asarray(p.x_m), np.asarray(p.y_m)
    c = ex.mission.safety.min_clearance_m
    arr = np.array(track)
    below = arr[:, 2] < 3.5  # above every canopy plus the clearance nothing can be hit
    for e, n, u in arr[below]:
        near = np.flatnonzero((np.abs(x - e) < 2.5) & (np.abs(y - n) < 2.5) & (u < p.height_m + c))
        if near.size:
            gap = np.hypot(x[near] - e, y[near] - n) - p.canopy_radius_m[near]
            assert gap.min() >= c, (e, n, u, int(near[np.argmin(gap)]))

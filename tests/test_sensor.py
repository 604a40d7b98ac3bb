"""Scout sensor against a brute-force count of positives within the horizontal radius."""

from __future__ import annotations

import numpy as np

from sim_backend.plantation import generate_plantation
from sim_backend.sensor import ScoutSensor, coverage_matrix


def _brute(p, x, y, r):
    return set(np.flatnonzero(p.positive & (np.hypot(p.x_m - x, p.y_m - y) <= r)))


def test_sensor_counts_exactly_the_positives_within_radius_once():
    p = generate_plantation(11)
    sensor = ScoutSensor(p)
    rng = np.random.default_rng(1)
    seen: set[int] = set()
    for step in range(300):
        x, y, inspect = rng.uniform(0, 105), rng.uniform(0, 75), step % 3 == 0
        new = set(sensor.sense(x, y, inspect).tolist())
        within = _brute(p, x, y, 14.0 if inspect else 8.0)
        assert new == within - seen
        seen |= within
    assert sensor.n_detected == len(seen) and sensor.detected.sum() == len(seen)
    sensor.reset()
    assert sensor.n_detected == 0
    assert set(sensor.sense(50, 40).tolist()) == _brute(p, 50, 40, 8.0)


def test_horizontal_not_slant_distance():
    # a drone 15 m up with an 8 m sphere would see nothing; the ground radius sees plants
    p = generate_plantation(2)
    sensor = ScoutSensor(p)
    x, y = p.x_m[p.positive][0], p.y_m[p.positive][0]
    assert len(sensor.sense(x, y)) >= 1


def test_coverage_matrix_matches_brute_force():
    p = generate_plantation(5)
    xy = np.random.default_rng(0).uniform([0, 0], [105, 75], size=(40, 2))
    cover = coverage_matrix(p, xy, 8.0)
    pos_idx = np.flatnonzero(p.positive)
    for i, (x, y) in enumerate(xy):
        assert set(pos_idx[cover[i]].tolist()) == _brute(p, x, y, 8.0)

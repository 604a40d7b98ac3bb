"""The Kalman filter, its gate, the wind estimate and the cell hysteresis, on simulated truth."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from aqr_field.field.geo import GridMap
from aqr_field.flight.estimation import CellTracker, DragWindEstimator, PositionFilter
from sim_backend.wind import Wind
from sim_backend.world import World


def sim_run(sigma, bias, seed=0, wind=3.0, duration_s=600.0):
    """Fly a multirotor around a 40 m square in wind; feed its GPS and velocity to a filter.

    Returns raw and filtered RMS horizontal error (m) and the NEES series.
    """
    world = World(-20.54, -47.40, 1000.0, wind=Wind(wind, 250.0, 1.0, 5.0, rng=seed), seed=seed)
    v = world.add_vehicle("a", gps_sigma_m=sigma, gps_bias_sigma_m=bias)
    v.arm()
    v.takeoff(10.0)
    world.run_until(10.0)
    f = PositionFilter(sigma, bias, 30.0)
    rng = np.random.default_rng(seed + 20)
    corners = [(0, 0), (40, 0), (40, 40), (0, 40)]
    raw, est, nees = [], [], []
    k, seq, next_vel = 0, -1, 0.0
    v.goto(*corners[1], 10.0, speed_m_s=5.0)
    while world.clock.now() < duration_s:
        t = world.step()
        if math.hypot(v.pos[0] - v.target[0], v.pos[1] - v.target[1]) < 0.3:
            k += 1
            v.goto(*corners[k % 4], 10.0, speed_m_s=5.0)
        if t >= next_vel:  # the autopilot's velocity at 10 Hz
            next_vel = t + 0.1
            f.update_velocity(t, *(np.array(v.velocity_estimate()[:2]) + rng.normal(0, 0.03, 2)))
        g = v.last_gps
        if g.seq != seq:
            seq = g.seq
            f.update_gps(t, g.east_m, g.north_m)
            e = np.array(f.position()) - np.array(v.pos[:2])
            if t > 30.0:
                raw.append(math.hypot(g.east_m - v.pos[0], g.north_m - v.pos[1]))
                est.append(math.hypot(*e))
                nees.append(float(e @ np.linalg.solve(f.position_cov, e)))
    rms = lambda x: float(np.sqrt(np.mean(np.square(x))))  # noqa: E731
    return rms(raw), rms(est), np.asarray(nees), f


def test_filter_beats_white_noise_by_far():
    raw, est, _, f = sim_run(1.0, 0.0)
    assert raw == pytest.approx(math.sqrt(2.0), rel=0.1)  # 1 m per axis
    assert est <= 0.6 * raw  # the target, met on the white part of the error
    assert f.rejected <= 0.001 * f.accepted  # a 5-sigma gate rejects (almost) no honest fix


def test_with_bias_the_filter_stays_honest_nees_inside_chi2_bounds():
    raw, est, nees, _ = sim_run(1.0, 1.5, duration_s=1200.0)
    assert est < raw  # better than raw GPS, but a bias GPS alone cannot see remains
    assert est > 1.0  # no claim of beating the 1.5 m bias floor
    # NEES of a consistent 2-d estimate averages 2; the samples are correlated (the bias
    # lives 30 s), so bound the mean by the chi-square interval of the ~effective count
    k = len(nees) // 150
    lo, hi = chi2.ppf([0.025, 0.975], 2 * k) / k
    assert lo < float(np.mean(nees)) < hi


def test_gate_rejects_a_50_m_jump_and_resets_after_too_many():
    """A hovering drone (the autopilot reports zero velocity) sees its GPS jump 50 m east."""
    f = PositionFilter(1.0, 1.5, 30.0, reset_after=25)
    rng = np.random.default_rng(0)
    t = 0.0

    def fix(e: float):
        nonlocal t
        t += 0.2
        f.update_velocity(t - 0.1, *rng.normal(0, 0.05, 2))
        f.update_velocity(t, *rng.normal(0, 0.05, 2))
        return f.update_gps(t, e + rng.normal(0, 1), rng.normal(0, 1))

    for _ in range(100):
        fix(0.0)
    jump = [fix(50.0) for _ in range(24)]
    assert [r.accepted for r in jump] == [False] * 24
    assert all(r.mahalanobis > 5.0 for r in jump)  # EKF2_GPS_P_GATE
    assert abs(f.position()[0]) < 3.0  # the estimate ignored the jump
    reset = fix(50.0)  # the 25th rejection in a row: reset to GPS (EKF2 style)
    assert reset.reset and reset.accepted and f.resets == 1
    assert f.position()[0] == pytest.approx(50.0, abs=4.0)
    assert all(fix(50.0).accepted for _ in range(10))  # the new position is tracked
    assert f.rejected == 24


def estimate_wind(world, v, until_s: float):
    """Feed the drone's velocity and tilt to a fresh estimator until ``until_s``."""
    est = DragWindEstimator(drag_per_s=v.limits.drag_per_s)
    w = None
    while world.clock.now() < until_s:
        world.step()
        roll, pitch = v.attitude_deg()
        w = est.update(world.clock.now(), v.vel[0], v.vel[1], roll, pitch, v.yaw_deg)
    return w


def test_drag_wind_estimate_matches_the_sim_wind():
    wind = Wind(4.0, 270.0, gust_sigma_m_s=0.3, gust_tau_s=5.0, rng=1)
    world = World(-20.54, -47.40, 1000.0, wind=wind, seed=1)
    v = world.add_vehicle("a")
    v.arm()
    v.takeoff(10.0)
    world.run_until(15.0)
    w = estimate_wind(world, v, 60.0)
    assert w is not None
    assert w[0] == pytest.approx(4.0, abs=0.7) and w[1] == pytest.approx(0.0, abs=0.7)
    # the same with the drone yawed 90 deg: the body-to-ENU rotation is right
    v.goto(0.0, 0.0, 10.0, yaw_deg=90.0)
    world.run_until(90.0)
    w = estimate_wind(world, v, 130.0)
    assert w[0] == pytest.approx(4.0, abs=0.7) and w[1] == pytest.approx(0.0, abs=0.7)


@pytest.fixture
def grid():
    return GridMap.from_corner(-20.54, -47.40, 30.0, 100.0, 80.0, cols=10, rows=10)


def test_cell_tracker_hysteresis_at_a_border(grid):
    tracker = CellTracker(grid, margin_m=1.0)
    # walk along u across the col 2 / col 3 border (u = 30 m) at v = 12 m, jittering
    rng = np.random.default_rng(0)
    cells = []
    for u in np.concatenate([np.linspace(25, 29.8, 20), 30 + rng.uniform(-0.9, 0.9, 40)]):
        e, n = grid.field_to_enu(u, 12.0)
        cells.append(tracker.update(float(e), float(n)))
    assert set(cells) == {(2, 1)}  # jitter within the margin never flips the cell
    e, n = grid.field_to_enu(31.5, 12.0)
    assert tracker.update(float(e), float(n)) == (3, 1)  # 1.5 m inside: it changes
    # without hysteresis the same jitter flips many times
    raw = [
        grid.field_cell_of_enu(*grid.field_to_enu(30 + d, 12.0)) for d in rng.uniform(-0.9, 0.9, 40)
    ]
    assert len({int(c[0]) for c in raw}) == 2


def test_cell_tracker_outside_the_field(grid):
    tracker = CellTracker(grid, margin_m=1.0)
    e, n = grid.field_to_enu(5.0, 5.0)
    assert tracker.update(float(e), float(n)) == (0, 0)
    e, n = grid.field_to_enu(-0.5, 5.0)
    assert tracker.update(float(e), float(n)) == (0, 0)  # within the margin: still (0, 0)
    e, n = grid.field_to_enu(-3.0, 5.0)
    assert tracker.update(float(e), float(n)) is None  # clearly outside: no cell

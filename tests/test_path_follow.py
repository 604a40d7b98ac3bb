"""Velocity guidance along the scout's path (``planning.path_follow``), flown by the sim's
multirotor in simulated time: it keeps its speed through the cells, brakes for corners
and reversals, stops at the end, and passes every vertex in order."""

from __future__ import annotations

import math

import pytest

from aqr_field.planning.path_follow import (
    ARRIVED_M,
    BRAKE_M_S2,
    LOOKAHEAD_M,
    TURN_M_S2,
    PathFollower,
)
from sim_backend.multirotor import Multirotor, OffboardSetpoint

DT = 0.01  # physics step, s
PERIOD = 0.1  # guidance period, s (ten setpoints a second, as the flight agent sends)


def fly(points, speed=5.0, alt=15.0, limit_s=600.0):
    """Fly ``points`` with the guidance on a simulated multirotor; (track, passed, time)."""
    drone = Multirotor("scout")
    drone.armed, drone.on_ground, drone.mode = True, False, "HOLD"
    drone.pos = [points[0][0], points[0][1], alt]
    drone.target = list(drone.pos)
    follower = PathFollower(points, speed, alt)
    t, track, passed = 0.0, [], []
    while t < limit_s:
        c = follower.command(*drone.pos)
        passed += [k for k in range(len(passed), c.passed)]
        if c.done:
            return track, passed, t, follower
        drone.offboard(OffboardSetpoint((c.east_m_s, c.north_m_s, c.up_m_s)))
        for _ in range(round(PERIOD / DT)):
            drone.step(t, DT, (0.0, 0.0))
            t += DT
            track.append((t, *drone.pos, math.hypot(*drone.vel[:2])))
    raise AssertionError(f"not done in {limit_s} s; at {drone.pos}, s = {follower.s}")


def test_a_straight_path_is_flown_at_cruise_and_ends_stopped_at_its_end():
    pts = [(0.0, 0.0), (10.0, 0.0), (20.0, 0.0), (30.0, 0.0), (40.0, 0.0), (50.0, 0.0)]
    track, passed, t, _ = fly(pts)
    assert passed == list(range(len(pts)))
    end = track[-1]
    assert math.hypot(end[1] - 50.0, end[2]) < ARRIVED_M
    # through the middle vertices at cruise speed (no slowing at pass-through points)
    middle = [v for _, x, _, _, v in track if 10.0 <= x <= 35.0]
    assert min(middle) > 4.8
    assert max(abs(y) for _, _, y, _, _ in track) < 0.2
    # no faster than accelerating and braking at the limits allow: 50 m at 5 m/s plus ramps
    assert t > 50.0 / 5.0


def test_before_a_right_angle_the_speed_is_down_to_the_turn_limit():
    pts = [(0.0, 0.0), (40.0, 0.0), (40.0, 40.0)]
    track, passed, _, follower = fly(pts, speed=8.0)  # above the right angle's limit
    assert passed == [0, 1, 2]
    limit = math.sqrt(TURN_M_S2 * LOOKAHEAD_M / (2.0 * math.sin(math.radians(45.0))))
    assert follower.corner_m_s[1] == pytest.approx(limit)
    # through the turn (within 3 m of the corner) it slows to about that speed, not to a stop
    in_turn = [v for _, x, y, _, v in track if math.hypot(x - 40.0, y) < 3.0]
    assert limit - 1.0 < min(in_turn) < limit + 0.5
    # the corner is rounded within the cell: never nearer than 0.5 m, never further than 3 m
    corner_gap = min(math.hypot(x - 40.0, y) for _, x, y, _, _ in track)
    assert 0.5 < corner_gap < 3.0


def test_a_path_that_doubles_back_reaches_the_turn_and_passes_every_vertex_in_order():
    pts = [(0.0, 0.0), (10.0, 0.0), (20.0, 0.0), (10.0, 0.0), (10.0, 8.0), (0.0, 8.0)]
    track, passed, _, _ = fly(pts)
    assert passed == list(range(len(pts)))
    assert min(math.hypot(x - 20.0, y) for _, x, y, _, _ in track) < ARRIVED_M
    assert math.hypot(track[-1][1], track[-1][2] - 8.0) < ARRIVED_M


def test_the_commanded_speed_brakes_for_the_end_within_the_braking_limit():
    follower = PathFollower([(0.0, 0.0), (60.0, 0.0)], 5.0, 15.0)
    for x in [0.0, 20.0, 50.0, 55.0, 57.0, 58.5, 59.0]:
        c = follower.command(x, 0.0, 15.0)
        assert c.north_m_s == pytest.approx(0.0, abs=1e-9) and c.east_m_s > 0
        assert c.east_m_s <= min(5.0, math.sqrt(2.0 * BRAKE_M_S2 * (60.0 - x))) + 1e-9
        assert not c.done
    assert follower.command(59.5, 0.0, 15.0).done
    # flown: stopped at the end, overshooting it by less than a metre and a half
    track, _, _, _ = fly([(0.0, 0.0), (60.0, 0.0)])
    assert max(x for _, x, _, _, _ in track) < 61.5

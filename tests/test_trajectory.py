"""The scout's timed path (``planning.trajectory``): its plan against independent
kinematics, and flown by the sim's multirotor as position + velocity + acceleration
setpoints in simulated time: on the plan, through every vertex in order, stopped at the
end; the reference waits for a vehicle that does not follow."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aqr_field.planning.trajectory import (
    ACCEL_M_S2,
    ARRIVED_M,
    BRAKE_M_S2,
    LAG_STOP_M,
    SETTLED_S,
    TURN_M_S2,
    PathTrajectory,
    planned_time_s,
)
from sim_backend.multirotor import Multirotor, OffboardSetpoint

DT = 0.01  # physics step, s
PERIOD = 0.1  # setpoint period, s (ten a second, as the flight agent sends)


def fly(points, speed=5.0, alt=15.0, limit_s=600.0, dwell=None):
    """Fly the trajectory on a simulated multirotor; (track, passed, time, trajectory, err)
    with ``err`` the largest distance between the vehicle and the planned path."""
    drone = Multirotor("scout")
    drone.armed, drone.on_ground, drone.mode = True, False, "HOLD"
    drone.pos = [points[0][0], points[0][1], alt]
    drone.target = list(drone.pos)
    path = PathTrajectory(points, speed, alt, dwell_s=dwell)
    t, track, passed, err = 0.0, [], [], 0.0
    while t < limit_s:
        c = path.command(drone.pos[0], drone.pos[1], PERIOD)
        passed += list(range(len(passed), c.passed))
        if c.done:
            return track, passed, t, path, err
        drone.offboard(OffboardSetpoint((c.east_m_s, c.north_m_s, c.up_m_s), None,
                                        (c.east_m, c.north_m, c.up_m),
                                        (c.east_m_s2, c.north_m_s2, 0.0)))
        off = np.hypot(path.xy[:, 0] - drone.pos[0], path.xy[:, 1] - drone.pos[1]).min()
        err = max(err, float(off))
        for _ in range(round(PERIOD / DT)):
            drone.step(t, DT, (0.0, 0.0))
            t += DT
            track.append((t, *drone.pos, math.hypot(*drone.vel[:2])))
    raise AssertionError(f"not done in {limit_s} s; at {drone.pos}")


def test_a_straight_path_takes_the_trapezoid_time_and_is_flown_on_the_plan():
    pts = [(0.0, 0.0), (10.0, 0.0), (20.0, 0.0), (30.0, 0.0), (40.0, 0.0), (50.0, 0.0)]
    # from a hover to a hover: ramps at ACCEL / BRAKE and 5 m/s between
    ramps = 5.0 / ACCEL_M_S2 / 2 * 5.0 + 5.0 / BRAKE_M_S2 / 2 * 5.0
    expected = 5.0 / ACCEL_M_S2 + 5.0 / BRAKE_M_S2 + (50.0 - ramps) / 5.0
    assert planned_time_s(pts, 5.0) == pytest.approx(expected, abs=0.02)
    track, passed, t, path, err = fly(pts)
    assert passed == list(range(len(pts)))
    assert math.hypot(track[-1][1] - 50.0, track[-1][2]) < ARRIVED_M
    middle = [v for _, x, _, _, v in track if 10.0 <= x <= 35.0]
    assert min(middle) > 4.8  # no slowing at pass-through points
    assert err < 0.3  # the feed-forward keeps the vehicle on the path
    assert path.duration_s - PERIOD <= t < path.duration_s + 3.0  # on time


def test_a_right_angle_is_an_arc_flown_at_its_turn_speed():
    pts = [(0.0, 0.0), (40.0, 0.0), (40.0, 40.0)]
    path = PathTrajectory(pts, 8.0, 15.0)  # 8 m/s: above what the arc allows
    radius = 8.0 * 8.0 / TURN_M_S2  # the desired radius fits in the 20 m half-segments
    on_arc = path.curv != 0
    assert 1.0 / path.curv[on_arc] == pytest.approx(radius)  # a left turn: positive
    assert path.v[on_arc] == pytest.approx(math.sqrt(TURN_M_S2 * radius))
    # the arc's midpoint, the corner's vertex s, lies r (sqrt 2 - 1) inside the corner
    mid = path.xy[np.searchsorted(path.s, path.vertex_s[1])]
    corner_gap = math.hypot(mid[0] - 40.0, mid[1])
    assert corner_gap == pytest.approx(radius * (math.sqrt(2) - 1), abs=0.1)
    # the setpoint's acceleration on the arc is v^2 / r towards its centre
    t_mid = float(np.interp(path.vertex_s[1], path.s, path.t))
    sp = path.setpoint(t_mid)
    centre = np.array([40.0 - radius, radius])
    to_centre = (centre - mid) / np.linalg.norm(centre - mid)
    acc = np.array([sp.east_m_s2, sp.north_m_s2])
    assert float(acc @ to_centre) == pytest.approx(TURN_M_S2, rel=0.02)
    track, passed, _, _, err = fly(pts, speed=8.0)
    assert passed == [0, 1, 2]
    assert err < 1.0  # 8 m/s through the arc, against the drag
    in_turn = [v for _, x, y, _, v in track if math.hypot(x - mid[0], y - mid[1]) < 2.0]
    assert math.sqrt(TURN_M_S2 * radius) - 0.5 < min(in_turn) < max(in_turn) < 8.0 + 0.3


def test_a_path_that_doubles_back_stops_at_the_turn_and_passes_every_vertex_in_order():
    pts = [(0.0, 0.0), (10.0, 0.0), (20.0, 0.0), (10.0, 0.0), (10.0, 8.0), (0.0, 8.0)]
    path = PathTrajectory(pts, 5.0, 15.0)
    turn = int(np.searchsorted(path.s, path.vertex_s[2]))
    assert path.v[turn] == 0.0 and np.allclose(path.xy[turn], (20.0, 0.0))
    track, passed, _, _, _ = fly(pts)
    assert passed == list(range(len(pts)))
    assert min(math.hypot(x - 20.0, y) for _, x, y, _, _ in track) < ARRIVED_M
    assert math.hypot(track[-1][1], track[-1][2] - 8.0) < ARRIVED_M


def test_the_reference_waits_for_a_vehicle_that_does_not_follow():
    path = PathTrajectory([(0.0, 0.0), (30.0, 0.0), (60.0, 0.0)], 5.0, 15.0)
    for _ in range(200):  # 20 s of setpoints, the vehicle stuck at the start
        c = path.command(0.0, 0.0, PERIOD)
        assert c.passed == 1 and not c.done
    assert c.east_m <= LAG_STOP_M + 1e-9  # never further ahead than the lag allows
    # then it follows: the reference runs on and the path ends at its end
    for _ in range(600):
        c = path.command(c.east_m, c.north_m, PERIOD)
        if c.done:
            break
    assert c.done and c.passed == 3


def test_points_closer_than_a_centimetre_merge_and_keep_their_indices():
    path = PathTrajectory([(0.0, 0.0), (0.0, 0.001), (10.0, 0.0), (20.0, 0.0)], 5.0, 15.0)
    assert path.vertex_s[0] == path.vertex_s[1] == 0.0
    assert path.vertex_s[2] == pytest.approx(10.0, abs=0.01)
    assert path.vertex_s[3] == pytest.approx(path.total_m)
    here = PathTrajectory([(3.0, 4.0), (3.0, 4.0)], 5.0, 15.0)  # already there: done at once
    assert here.duration_s == 0.0 and here.command(3.0, 4.0, PERIOD).done


def test_a_vehicle_holding_the_end_a_little_off_it_is_done_once_settled():
    # the autopilot holds the end in its own frame, here 2 m from where it is reported
    path = PathTrajectory([(0.0, 0.0), (20.0, 0.0)], 5.0, 15.0)
    c = path.command(0.0, 0.0, path.duration_s + 1.0)  # the reference at its end
    while path.tau < path.duration_s:
        c = path.command(c.east_m, c.north_m, PERIOD)
    assert not path.command(18.0, 0.0, PERIOD, speed_m_s=1.0).done  # still moving
    ticks = 0
    while not path.command(18.0, 0.0, PERIOD, speed_m_s=0.1).done:
        ticks += 1
        assert ticks < 50
    assert ticks * PERIOD == pytest.approx(SETTLED_S, abs=2 * PERIOD)
    far = PathTrajectory([(0.0, 0.0), (20.0, 0.0)], 5.0, 15.0)
    far.tau = far.duration_s
    for _ in range(50):  # stopped 10 m short: not the end, whatever the speed
        assert not far.command(10.0, 0.0, PERIOD, speed_m_s=0.0).done


def test_the_autopilots_own_fix_at_the_end_ends_the_path_at_once():
    path = PathTrajectory([(0.0, 0.0), (20.0, 0.0)], 5.0, 15.0)
    path.tau = path.duration_s
    path._i = len(path.s) - 1  # the vehicle's progress at the end
    # the filtered position 1.5 m short, still moving; the autopilot's fix at the end
    assert not path.command(18.5, 0.0, PERIOD, speed_m_s=1.0).done
    assert path.command(18.5, 0.0, PERIOD, speed_m_s=1.0, fix=(19.6, 0.1)).done


def hover_to_hover_s(length_m, speed=5.0):
    """A straight leg from a hover to a hover: accelerating at ACCEL, braking at BRAKE, the
    cruise between (the trapezoid; long enough to reach it)."""
    ramps_m = speed * speed / (2 * ACCEL_M_S2) + speed * speed / (2 * BRAKE_M_S2)
    assert length_m >= ramps_m
    return speed / ACCEL_M_S2 + speed / BRAKE_M_S2 + (length_m - ramps_m) / speed


def test_a_dwell_stops_at_its_vertex_for_its_time_and_passes_it_once_held():
    # a right angle that would be an arc, made a stop by a 2-s dwell; 3 s held at the end
    pts = [(0.0, 0.0), (20.0, 0.0), (20.0, 15.0)]
    dwell = [0.0, 2.0, 3.0]
    expected = hover_to_hover_s(20.0) + 2.0 + hover_to_hover_s(15.0) + 3.0
    assert planned_time_s(pts, 5.0, dwell_s=dwell) == pytest.approx(expected, abs=0.02)
    path = PathTrajectory(pts, 5.0, 15.0, dwell_s=dwell)
    assert not (path.curv != 0).any()  # no arc: a stop
    arrive = hover_to_hover_s(20.0)
    for t in (arrive + 0.05, arrive + 1.0, arrive + 1.95):  # standing still at the vertex
        sp = path.setpoint(t)
        assert (sp.east_m, sp.north_m) == pytest.approx((20.0, 0.0), abs=0.01)
        assert math.hypot(sp.east_m_s, sp.north_m_s) < 0.1 and sp.east_m_s2 == sp.north_m_s2 == 0
    # a vehicle on its setpoint: the vertex counts as passed only once its dwell is held
    passed_at, c = {}, path.command(0.0, 0.0, 0.0)
    while not c.done:
        c = path.command(c.east_m, c.north_m, PERIOD)
        for k in range(len(passed_at), c.passed):
            passed_at[k] = path.tau
    assert passed_at[1] == pytest.approx(arrive + 2.0, abs=PERIOD + 0.01)
    assert path.tau == pytest.approx(expected, abs=0.02)  # the end's dwell held too
    # flown: through both vertices in order, stopped at the corner for the dwell
    track, passed, t, _, _ = fly(pts, dwell=dwell)
    assert passed == [0, 1, 2]
    # stopped at the corner, there for most of the dwell: it comes a little after its
    # reference and leaves with it
    there = [(tt, v) for tt, x, y, _, v in track if math.hypot(x - 20.0, y) < ARRIVED_M]
    assert there[-1][0] - there[0][0] >= 1.5 and min(v for _, v in there) < 0.1
    assert t >= expected - PERIOD


def test_a_dwell_at_the_start_or_on_merged_points_adds_up():
    straight = hover_to_hover_s(20.0)
    # held where the vehicle is, then flown; two points 1 mm apart hold both their dwells
    assert planned_time_s([(0.0, 0.0), (20.0, 0.0)], 5.0, dwell_s=[1.5, 0.0]) == pytest.approx(
        straight + 1.5, abs=0.02)
    merged = PathTrajectory([(0.0, 0.0), (10.0, 0.0), (10.0, 0.001), (20.0, 0.0)], 5.0, 15.0,
                            dwell_s=[0.0, 1.0, 2.0, 0.0])
    assert merged.duration_s == pytest.approx(2 * hover_to_hover_s(10.0) + 3.0, abs=0.02)
    with pytest.raises(ValueError, match="dwell_s"):
        PathTrajectory([(0.0, 0.0), (20.0, 0.0)], 5.0, 15.0, dwell_s=[1.0])


def test_the_dwell_runs_on_the_references_time_and_waits_only_as_for_a_lagging_vehicle():
    path = PathTrajectory([(0.0, 0.0), (20.0, 0.0), (40.0, 0.0)], 5.0, 15.0,
                          dwell_s=[0.0, 2.0, 0.0])
    arrive = path.vertex_release_t[1] - 2.0  # the plan's arrival there
    assert arrive == pytest.approx(hover_to_hover_s(20.0), abs=0.01)
    path.tau, path._i = arrive, int(np.searchsorted(path.s, path.vertex_s[1]))
    ticks = 0  # the vehicle at the vertex: the dwell's 2 s run, then the vertex is passed
    while path.command(20.0, 0.0, PERIOD, speed_m_s=0.0).passed < 2:
        ticks += 1
        assert ticks < 100
    assert ticks * PERIOD == pytest.approx(2.0, abs=1.5 * PERIOD)
    # a vehicle stuck far short of it: the reference waits (the lag rule), dwell unspent
    stuck = PathTrajectory([(0.0, 0.0), (20.0, 0.0), (40.0, 0.0)], 5.0, 15.0,
                           dwell_s=[0.0, 2.0, 0.0])
    stuck.tau, stuck._i = arrive, int(np.searchsorted(stuck.s, 20.0 - LAG_STOP_M - 1.0))
    for _ in range(50):
        assert stuck.command(20.0 - LAG_STOP_M - 1.0, 0.0, PERIOD).passed == 1
    assert stuck.tau == arrive

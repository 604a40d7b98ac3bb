"""The time model's PX4 profile: chosen for missions flown through MAVSDK, PX4 SITL's fitted
costs on top of the sim's form (take-off, a cell passed, a frame), the rest unchanged, and
PX4 SITL's battery: linear in armed time, whatever the vehicle does."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from aqr_field.mission import load_mission
from aqr_field.planning import energy
from aqr_field.planning.energy import FlightModel, Px4FlightModel
from aqr_field.planning.trajectory import ACCEL_M_S2, BRAKE_M_S2, planned_time_s

MISSIONS = Path(__file__).resolve().parents[1] / "missions"


def _px4_mission(tmp_path: Path, **scout) -> Path:
    doc = yaml.safe_load((MISSIONS / "px4_sitl.yaml").read_text())
    doc["scout"].update(scout)
    doc["policy"] = str(MISSIONS / doc["policy"])
    path = tmp_path / "px4.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def test_a_mavsdk_mission_gets_px4_costs_and_a_sim_mission_the_sims(tmp_path):
    px4 = FlightModel.for_mission(load_mission(_px4_mission(tmp_path)))
    sim = FlightModel.for_mission(load_mission(MISSIONS / "demo.yaml"))
    assert type(px4) is Px4FlightModel and type(sim) is FlightModel
    assert px4.pass_s == energy.PX4_TRAJECTORY_PASS_S  # scout.flight: trajectory, the default
    base = FlightModel(capacity_s=px4.capacity_s, climb_m_s=px4.climb_m_s,
                       cruise_m_s=px4.cruise_m_s, wind_m_s=px4.wind_m_s, gust_m_s=px4.gust_m_s)
    # a cell passed: the leg at cruise plus PX4's pass cost instead of the sim's
    extra = px4.leg(10.0, 5.0, stop=False).time_s - base.leg(10.0, 5.0, stop=False).time_s
    assert extra == pytest.approx(energy.PX4_TRAJECTORY_PASS_S - energy.PASS_S)
    assert px4.leg(10.0, 5.0, stop=False).time_s == pytest.approx(
        2.0 + energy.PX4_TRAJECTORY_PASS_S)
    assert px4.frame().time_s == pytest.approx(energy.PX4_FRAME_S)
    assert px4.takeoff(15.0).time_s == pytest.approx(15.0 / px4.climb_m_s + energy.PX4_TAKEOFF_S)
    # stopped legs, climbs and the return keep the sim's costs
    assert px4.leg(10.0, 2.0).time_s == pytest.approx(base.leg(10.0, 2.0).time_s)
    back, base_back = px4.return_home(50.0, 4.0, 15.0), base.return_home(50.0, 4.0, 15.0)
    assert back.time_s == pytest.approx(base_back.time_s)
    # PX4 SITL's battery: the same drain a second flying, climbing, hovering or armed on
    # the ground (the sim's grows with air speed and climb)
    per_s = energy.PX4_DRAIN / px4.capacity_s
    for cost in (back, px4.leg(100.0, 5.0), px4.vertical(10.0), px4.frame(), px4.ground(30.0)):
        assert cost.frac == pytest.approx(cost.time_s * per_s)
    assert base.leg(100.0, 5.0).frac > base.hover(base.leg(100.0, 5.0).time_s).frac
    assert base.ground(30.0).frac < base.hover(30.0).frac


def test_a_route_flown_as_repositions_is_charged_px4s_reposition_pass_cost(tmp_path):
    model = FlightModel.for_mission(load_mission(_px4_mission(tmp_path, flight="reposition")))
    assert type(model) is Px4FlightModel
    assert model.pass_s == energy.PX4_REPOSITION_PASS_S > energy.PX4_PASS_S
    velocity = FlightModel.for_mission(load_mission(_px4_mission(tmp_path, flight="velocity")))
    assert velocity.pass_s == energy.PX4_PASS_S


def test_the_trajectory_scouts_inspect_stop_costs_its_planned_braking_not_a_mode_switch(tmp_path):
    traj = FlightModel.for_mission(load_mission(_px4_mission(tmp_path)))
    # 20 m at 5 m/s, then stopped in OFFBOARD (the dwell's hover is charged apart)
    assert traj.scout_leg(20.0, 5.0, stop=True).time_s == pytest.approx(
        4.0 + energy.PX4_TRAJECTORY_PASS_S + energy.PX4_DWELL_STOP_S)
    assert traj.scout_leg(20.0, 5.0, stop=False) == traj.leg(20.0, 5.0, stop=False)
    # what the trajectory plans for a stop: braking into it and accelerating out
    # of it, against passing through (a zero-length dwell makes the vertex a stop)
    line = [(0.0, 0.0), (20.0, 0.0), (40.0, 0.0)]
    stop_s = planned_time_s(line, 5.0, dwell_s=[0.0, 1e-9, 0.0]) - planned_time_s(line, 5.0)
    assert stop_s == pytest.approx(5.0 / (2 * ACCEL_M_S2) + 5.0 / (2 * BRAKE_M_S2), abs=0.02)
    assert energy.PX4_DWELL_STOP_S == pytest.approx(stop_s, abs=0.02)
    # a velocity scout still leaves OFFBOARD at each stop: a stopped leg, as before
    velocity = FlightModel.for_mission(load_mission(_px4_mission(tmp_path, flight="velocity")))
    assert velocity.scout_leg(20.0, 5.0, stop=True) == velocity.leg(20.0, 5.0, stop=True)
    assert velocity.leg(20.0, 5.0, stop=True).time_s == pytest.approx(4.0 + energy.STOP_S)

"""Battery used counts from take-off and never goes negative (PX4 SITL refills on disarm)."""

from __future__ import annotations

from exec_support import SINGLE, fly
from exec_support import write_small_mission as small

from aqr_field.flight.autopilot_params import sitl_battery_params
from aqr_field.flight.flight_agent import FlightAgent
from aqr_field.flight.journal import Journal
from aqr_field.mission import load_mission
from aqr_field.vehicles.base import BatteryState, VehicleState
from aqr_field.vehicles.factory import build_fleet


def test_a_battery_refilled_on_disarm_leaves_the_flight_s_use(tmp_path):
    mission = load_mission(small(tmp_path, vehicles=SINGLE))
    fleet = build_fleet(mission, "sim", images=False)
    agent = FlightAgent(fleet.vehicles["solo"], "both", mission, mission.grid_map(),
                        mission.geofence_area(), Journal(tmp_path / "journal.jsonl"))
    agent._on_state(VehicleState(0.0, False, False, "HOLD"))
    agent._on_battery(BatteryState(0.0, 1.0))
    agent._start_battery_count()  # take-off
    agent._on_state(VehicleState(1.0, True, True, "HOLD"))
    for t, frac in ((10.0, 0.9), (60.0, 0.55), (61.0, 0.5)):
        agent._on_battery(BatteryState(t, frac))
    agent._on_state(VehicleState(70.0, False, False, "HOLD"))
    agent._on_battery(BatteryState(71.0, 1.0))  # PX4 SITL: full again once disarmed
    assert agent.battery_used_frac == 0.5


def test_a_flight_reports_the_battery_it_used(tmp_path):
    summary, fleet, _ = fly(small(tmp_path, vehicles=SINGLE, scout_steps=10, capture_steps=2),
                            tmp_path / "run")
    used = summary["vehicles"]["solo"]["battery_used_frac"]
    drone = fleet.world.vehicles["solo"]
    # the last battery sample the agent heard, against the battery's truth at the end:
    # the idle drain after that sample is at most a few 1e-4
    assert abs(used - (1.0 - drone.battery.remaining_frac)) < 1e-3 and used > 0.02


def test_sitl_battery_drains_over_the_mission_capacity_to_empty(tmp_path):
    mission = load_mission(small(tmp_path, capacity_min=12.0))
    params = {p.name: p.value for p in sitl_battery_params(mission)}
    assert params == {"SIM_BAT_DRAIN": 720.0, "SIM_BAT_MIN_PCT": 0.0}

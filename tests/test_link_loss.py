"""Link loss as PX4 SITL showed it: failsafe parameters set at preflight, the return
re-commanded once the link is back, and never an exit with a vehicle left in the air."""

from __future__ import annotations

import asyncio
import dataclasses

from exec_support import SINGLE, fly, inside_fence_and_landed, plant_disease_under_region
from exec_support import write_small_mission as small
from test_mavsdk_mission import SPEED, fly_mavlink

from aqr_field.cli.fly import apply_faults, parse_faults
from aqr_field.errors import VehicleError
from aqr_field.flight.executor import MissionExecutor
from aqr_field.flight.journal import read_journal
from aqr_field.mission import load_mission
from aqr_field.policy.package import load_package
from aqr_field.vehicles.mavlink_fleet import build_mavlink_sim_fleet


def events_of(run_dir, ev):
    return [e for e in read_journal(run_dir / "journal.jsonl") if e["ev"] == ev]


def test_preflight_sets_px4_failsafes_from_px4_defaults_and_journals_them(tmp_path):
    summary, fleet, _, run_dir = fly_mavlink(
        tmp_path, lambda fleet, mission: None, scout_steps=3, capture_steps=1
    )
    assert isinstance(summary, dict), summary
    records = {e["vehicle"]: e for e in events_of(run_dir, "autopilot_params")}
    assert set(records) == {"scout", "capture"}
    params = {p["name"]: p for p in records["scout"]["params"]}
    # the sim starts from PX4's defaults: no link-loss action
    assert (params["NAV_DLL_ACT"]["was"], params["NAV_DLL_ACT"]["now"]) == (0, 2)
    assert params["NAV_DLL_ACT"]["set"] is True
    # the mission's 10 s timeout at 12x sim speed, never under three heartbeats
    assert params["COM_DL_LOSS_T"]["now"] == 3
    assert params["RTL_RETURN_ALT"]["now"] == 12.0  # the mission's scout altitude
    # offboard setpoints lost: hold (safety.offboard_loss), not PX4's sinking Position mode
    assert (params["COM_OBL_RC_ACT"]["was"], params["COM_OBL_RC_ACT"]["now"]) == (0, 5)
    for endpoint in fleet.server.endpoints:
        assert endpoint.params["NAV_DLL_ACT"] == 2 and endpoint.params["GF_ACTION"] == 3
        assert endpoint.params["COM_OBL_RC_ACT"] == 5
    # journalled before anything armed
    order = [e["ev"] for e in read_journal(run_dir / "journal.jsonl")]
    assert order.index("autopilot_params") < order.index("armed")


def test_check_mode_refuses_px4_defaults_and_nothing_arms(tmp_path):
    path = small(tmp_path, scout_steps=3, capture_steps=1)
    path.write_text(path.read_text().replace("command_retries: 2", "command_retries: 2, "
                                             "autopilot_failsafes: check"))
    mission = load_mission(path)
    fleet = build_mavlink_sim_fleet(mission, images=False, speed=SPEED)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    executor = MissionExecutor(mission, load_package(mission.policy_path), fleet.vehicles, run_dir)

    async def main():
        try:
            return await executor.run()
        except VehicleError as err:
            return err
        finally:
            await fleet.close()

    err = asyncio.run(main())
    assert isinstance(err, VehicleError)
    assert "autopilot parameters differ (safety.autopilot_failsafes: check)" in str(err)
    assert "NAV_DLL_ACT = 0, needs 2" in str(err)
    assert all(e.params["NAV_DLL_ACT"] == 0 for e in fleet.server.endpoints)  # untouched
    assert not any(d.armed or d.distance_m for d in fleet.world.vehicles.values())


def _autopilot_does_nothing_on_link_loss(fault: str):
    """PX4 frozen (SIGSTOP) or left at NAV_DLL_ACT = 0: no link-loss action on board."""

    def setup(fleet, mission):
        plant_disease_under_region(fleet, mission)
        for drone in fleet.world.vehicles.values():
            drone.limits = dataclasses.replace(drone.limits, datalink_loss_s=None)
        apply_faults(fleet, parse_faults([fault], mission), mission)

    return setup


def test_after_the_link_returns_the_return_is_recommanded_and_flown_to_the_ground(tmp_path):
    path = small(tmp_path, vehicles=SINGLE, scout_steps=30, capture_steps=2)
    run = tmp_path / "run"
    summary, fleet, ex = fly(path, run, setup=_autopilot_does_nothing_on_link_loss(
        "link-loss@40+25:solo"))
    assert inside_fence_and_landed(fleet, ex.mission) == {"solo": True}
    # whichever failsafe the outage raised first (link loss, or a command lost in it),
    # the return is commanded again once the link is back, and it lands without a last try
    assert len(events_of(run, "failsafe")) == 1
    again = events_of(run, "failsafe_recommand")
    assert len(again) == 1 and again[0]["action"] == "rtl"
    assert again[0]["time_s"] >= events_of(run, "link_restored")[0]["time_s"]
    assert not events_of(run, "last_landing_attempt")
    assert summary["vehicles"]["solo"]["landed"]


def test_a_vehicle_that_cannot_be_landed_gets_a_last_attempt_and_a_loud_message(tmp_path):
    path = small(tmp_path, vehicles=SINGLE, scout_steps=30, capture_steps=2)
    run = tmp_path / "run"
    told: list[str] = []
    summary, fleet, ex = fly(
        path,
        run,
        setup=_autopilot_does_nothing_on_link_loss("link-loss@40+3000:solo"),
        notify=told.append,
    )
    assert fleet.world.vehicles["solo"].in_air  # the link never came back
    assert len(events_of(run, "last_landing_attempt")) == 1
    left = events_of(run, "left_airborne")
    assert len(left) == 1 and "IN THE AIR" in left[0]["detail"]
    assert any(line.startswith("!!! solo is STILL IN THE AIR") for line in told)
    assert not summary["vehicles"]["solo"]["landed"]

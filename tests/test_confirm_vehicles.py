"""Real vehicles are shown and confirmed before arming; a vehicle that is not the mission's
is refused; a vehicle another ground station takes over is left to it. Flown through the
real MAVSDK client against the sim autopilots (loopback)."""

from __future__ import annotations

import asyncio
import csv
import socket
import threading
import time

import pytest
from exec_support import fly, write_small_mission
from exec_support import write_small_mission as small
from pymavlink.dialects.v20 import common as M
from rich.console import Console

from aqr_field.cli.fly import apply_faults, confirm_vehicles, parse_faults
from aqr_field.errors import ConfigError, VehicleError
from aqr_field.flight.executor import MissionExecutor
from aqr_field.flight.journal import read_journal
from aqr_field.mission import load_mission
from aqr_field.policy.package import load_package
from aqr_field.vehicles.mavlink_fleet import build_mavlink_sim_fleet
from sim_backend.mavlink_autopilot import PX4_MODES


def _through_mavsdk(folder, setup=None, confirm=None, scout_steps=2):
    mission = load_mission(write_small_mission(folder, scout_steps=scout_steps, capture_steps=1))
    fleet = build_mavlink_sim_fleet(mission, images=False, speed=8.0)
    if setup is not None:
        setup(fleet)
    run = folder / "run"
    run.mkdir()
    executor = MissionExecutor(
        mission, load_package(mission.policy_path), fleet.vehicles, run, confirm=confirm
    )

    async def main():
        try:
            return await executor.run()
        finally:
            await fleet.close()

    return executor, fleet, main


def test_what_will_fly_is_shown_and_a_no_arms_nothing(tmp_path):
    shown = []

    def answer_no(rows):
        shown.extend(rows)
        return False

    executor, fleet, main = _through_mavsdk(tmp_path, confirm=answer_no)
    with pytest.raises(ConfigError, match="not confirmed: nothing was armed"):
        asyncio.run(main())
    assert [(r["vehicle"], r["sysid"]) for r in shown] == [("scout", 1), ("capture", 2)]
    assert all(r["autopilot"] == "PX4" and r["vehicle_type"] == "MULTICOPTER" for r in shown)
    assert all(r["distance_from_field_m"] < 50 and r["battery"] > 0.9 for r in shown)
    assert all(not d.armed and d.distance_m == 0.0 for d in fleet.world.vehicles.values())


def test_a_vehicle_far_from_the_field_is_refused(tmp_path):
    def far_away(fleet):
        drone = fleet.world.vehicles["capture"]
        drone.home = (3000.0, 0.0, 0.0)
        drone.pos = list(drone.home)

    executor, fleet, main = _through_mavsdk(tmp_path, setup=far_away, confirm=lambda r: True)
    with pytest.raises(VehicleError, match=r"capture: the vehicle on udpin://127.0.0.1:\d+ is "
                       r"29\d\d m from the field \(safety.max_vehicle_distance_m is 500 m\)"):
        asyncio.run(main())
    assert all(not d.armed for d in fleet.world.vehicles.values())


def test_a_vehicle_of_another_type_is_refused(tmp_path):
    def fixed_wing(fleet):
        fleet.server.endpoints[0].mav_type = M.MAV_TYPE_FIXED_WING

    executor, fleet, main = _through_mavsdk(tmp_path, setup=fixed_wing, confirm=lambda r: True)
    with pytest.raises(VehicleError, match="scout: .* reports vehicle type FIXED_WING"):
        asyncio.run(main())
    assert all(not d.armed for d in fleet.world.vehicles.values())


@pytest.mark.parametrize("autopilot,shown", [(M.MAV_AUTOPILOT_ARDUPILOTMEGA, "ARDUPILOT"),
                                             (M.MAV_AUTOPILOT_GENERIC, "GENERIC")])
def test_an_autopilot_other_than_px4_is_refused_before_arming(tmp_path, autopilot, shown):
    # ArduPilot was refused only by chance (PX4's NAV_DLL_ACT went unanswered, 5 s later,
    # under a misleading message), and a GENERIC autopilot was flown as if it were PX4
    def other_autopilot(fleet):
        fleet.server.endpoints[1].autopilot = autopilot

    executor, fleet, main = _through_mavsdk(tmp_path, setup=other_autopilot,
                                            confirm=lambda r: True)
    with pytest.raises(VehicleError, match=f"capture: .* reports autopilot {shown}, aqr-fly "
                       "flies PX4"):
        asyncio.run(main())
    assert all(not d.armed and d.distance_m == 0.0 for d in fleet.world.vehicles.values())
    assert not any(e["ev"] == "autopilot_params" for e in read_journal(executor.run_dir /
                                                                       "journal.jsonl"))


def test_two_mission_vehicles_answering_as_one_system_are_refused(tmp_path):
    # a MAVLink router forwarding one drone to both ports, or two drones left at MAV_SYS_ID 1:
    # both were flown, each agent commanding whichever drone answered
    def same_sysid(fleet):
        endpoint = fleet.server.endpoints[1]
        endpoint.sysid = endpoint.mav.srcSystem = 1

    executor, fleet, main = _through_mavsdk(tmp_path, setup=same_sysid, confirm=lambda r: True)
    with pytest.raises(VehicleError, match="capture: .* answers as system 1, as scout does"):
        asyncio.run(main())
    assert all(not d.armed and d.distance_m == 0.0 for d in fleet.world.vehicles.values())


class _SecondGcs:
    """Another ground station (QGC's system id 255) on the autopilot's own port."""

    def __init__(self, endpoint):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.address = endpoint.sock.getsockname()
        self.mav = M.MAVLink(self, srcSystem=255, srcComponent=190)
        self.sysid = endpoint.sysid

    def write(self, data: bytes) -> None:
        self.sock.sendto(data, self.address)

    def set_mode(self, main: int, sub: int = 0) -> None:
        self.mav.command_long_send(self.sysid, 1, M.MAV_CMD_DO_SET_MODE, 0,
                                   M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub, 0, 0, 0, 0)


def test_a_pilot_taking_over_from_another_ground_station_is_not_fought(tmp_path):
    # POSCTL from a second GCS mid-scout: aqr-fly's next reposition took the drone back
    # (PX4 leaves POSCTL for Hold on DO_REPOSITION) and its route went on, unjournalled
    events = {}

    def pilot(fleet):
        endpoint = fleet.server.endpoints[0]
        drone, gcs = endpoint.vehicle, _SecondGcs(endpoint)

        def fly():
            deadline = time.monotonic() + 60
            # mid-scout: in the air under aqr-fly's OFFBOARD (the sim, as PX4, takes OFFBOARD
            # on the ground too while setpoints stream)
            while ((drone.mode != "OFFBOARD" or not drone.in_air)
                   and time.monotonic() < deadline):
                time.sleep(0.02)
            gcs.set_mode(*PX4_MODES["POSCTL"])  # the pilot has it
            clock = fleet.world.clock
            events["takeover_sim_s"] = clock.now()
            while clock.now() < events["takeover_sim_s"] + 12 and time.monotonic() < deadline:
                time.sleep(0.02)
            modes = [m for _, m in endpoint.mode_log]
            events["modes_before_landing"] = modes[modes.index("POSCTL"):]
            gcs.set_mode(*PX4_MODES["LAND"])  # and lands it

        threading.Thread(target=fly, daemon=True).start()

    executor, fleet, main = _through_mavsdk(tmp_path, setup=pilot, confirm=lambda r: True,
                                            scout_steps=20)
    asyncio.run(main())
    journal = read_journal(executor.run_dir / "journal.jsonl")
    takeover = next(e for e in journal if e["ev"] == "failsafe" and e["vehicle"] == "scout")
    assert takeover["failsafe"] == "pilot_takeover" and "POSCTL" in takeover["detail"]
    assert events["modes_before_landing"] == ["POSCTL"]  # nothing commanded from here
    steps = [e for e in journal if e["ev"] == "scout_step"]
    assert len(steps) < 20 and all(e["time_s"] <= takeover["time_s"] for e in steps)
    landed = next(e for e in journal if e["ev"] == "landed" and e["vehicle"] == "scout")
    assert landed["after_failsafe"] == "pilot_takeover"
    assert all(not d.armed for d in fleet.world.vehicles.values())


def test_without_yes_and_without_a_terminal_nothing_is_armed(monkeypatch):
    monkeypatch.setattr("sys.stdin.isatty", lambda: False)
    row = {"vehicle": "px4", "role": "both", "connection": "udpin://0.0.0.0:14540", "sysid": 1,
           "autopilot": "PX4", "vehicle_type": "MULTICOPTER", "distance_from_field_m": 3.0,
           "battery": 0.98}
    console = Console(record=True, width=200)
    with pytest.raises(ConfigError, match="pass --yes"):
        confirm_vehicles([row], yes=False, console=console)
    assert confirm_vehicles([row], yes=True, console=console)
    text = console.export_text()
    assert "udpin://0.0.0.0:14540" in text and "MULTICOPTER" in text and "98%" in text


def test_the_phase_says_return_while_a_failsafe_returns(tmp_path):
    def low_battery(fleet, mission):
        apply_faults(fleet, parse_faults(["low-battery@20:scout"], mission), mission)

    run = tmp_path / "run"
    summary, _, _ = fly(small(tmp_path, capture_steps=2), run, setup=low_battery)
    with open(run / "telemetry.csv", newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["vehicle"] == "scout"]
    rtl = [r["phase"] for r in rows if r["mode"] == "RTL"]
    assert rtl and set(rtl) <= {"return", "landed"}
    assert any(e["ev"] == "vehicles_identified" for e in read_journal(run / "journal.jsonl"))


def test_a_battery_reading_that_rises_is_no_negative_use(tmp_path):
    # e.g. a pack's voltage recovering after the take-off load, or a first reading low
    def first_reading_low(fleet, mission):
        battery = fleet.world.vehicles["scout"].battery
        battery.remaining_frac = 0.6
        fleet.world.schedule(5.0, lambda: setattr(battery, "remaining_frac", 0.99))

    summary, _, _ = fly(small(tmp_path, capture_steps=2), tmp_path / "run",
                        setup=first_reading_low)
    # counted from the take-off reading (0.99, after the rise), never the low first one
    assert 0.0 <= summary["vehicles"]["scout"]["battery_used_frac"] < 0.05
    assert summary["vehicles"]["capture"]["battery_used_frac"] > 0.0

"""Orbit passes above the ground, not above home: PX4 SITL's home sat below the resting
vehicle, and the built-in MAVLink sim now reports it that way too (0.4 m)."""

from __future__ import annotations

import math

from exec_support import plant_disease_under_region, write_small_mission
from test_mavsdk_mission import fly_mavlink

from aqr_field.cli import main
from aqr_field.flight.journal import read_journal
from aqr_field.vehicles.mavlink_fleet import PX4_HOME_BELOW_M

SAMPLE_S = 0.2


def test_orbit_passes_keep_the_minimum_height_above_the_ground(tmp_path):
    low: list[float] = []  # true heights of the capture drone low over the field

    def setup(fleet, mission):
        plant_disease_under_region(fleet, mission, radius_m=9.0)
        drone, world = fleet.world.vehicles["capture"], fleet.world

        def sample():
            e, n, up = drone.true_enu()
            away = math.hypot(e - drone.home[0], n - drone.home[1]) > 3.0
            if drone.in_air and away and up < 3.0:
                low.append(up)
            world.schedule(world.clock.now() + SAMPLE_S, sample)

        fleet.server.at_sim_time(0.0, sample)

    summary, fleet, executor, run_dir = fly_mavlink(tmp_path, setup, scout_steps=14,
                                                    capture_steps=1)
    assert isinstance(summary, dict), summary
    events = read_journal(run_dir / "journal.jsonl")
    offsets = {e["vehicle"]: e["ground_rel_m"] for e in events if e["ev"] == "ground_offset"}
    assert abs(offsets["capture"] - PX4_HOME_BELOW_M) < 0.05  # measured at rest
    assert [e for e in events if e["ev"] == "orbit_start"], "no orbit was flown"
    assert low, "the capture drone never flew a low pass"
    # the 0.5 m pass, flown 0.5 m above the ground (relative to home it would be 0.1 m)
    assert min(low) > executor.mission.safety.min_agl_m - 0.05
    assert min(low) < executor.mission.safety.min_agl_m + 0.3


def _with_min_agl(tmp_path, value: float):
    path = write_small_mission(tmp_path)
    path.write_text(path.read_text().replace("command_retries: 2",
                                             f"command_retries: 2, min_agl_m: {value}"))
    return path


def test_check_says_which_passes_are_raised_to_the_minimum_height(tmp_path, capsys):
    assert main(["check", str(_with_min_agl(tmp_path, 1.0))]) == 0
    err = capsys.readouterr().err
    assert ("warning: orbit: pass(es) at 0.5 m are flown at 1 m above the ground "
            "(safety.min_agl_m 1 m)") in err


def test_a_minimum_height_above_the_capture_altitude_is_refused(tmp_path, capsys):
    path = _with_min_agl(tmp_path, 4.0)
    assert main(["check", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"error: {path}: safety.min_agl_m: 4 m must be below the capture altitude "
                   "altitudes.capture_m (4 m)")

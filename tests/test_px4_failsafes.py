"""What real PX4 SITL showed, reproduced in the MAVLink sim (issue 22): a failsafe landing
that PX4 then reports as OFFBOARD, a second client on a vehicle's port, the loss of
offboard setpoints, and the exit status of a run that did not complete."""

from __future__ import annotations

import json
import os
import subprocess
import time

import pytest
from exec_support import AQR_FLY, SINGLE, plant_disease_under_region, write_small_mission
from test_mavsdk_mission import fly_mavlink

from aqr_field.cli import main
from aqr_field.exit_status import ExitStatus, exit_status_of
from aqr_field.flight.journal import read_journal
from aqr_field.vehicles.connection_lock import lock_connection
from sim_backend.mavlink_autopilot import MavlinkSimServer, free_udp_port
from sim_backend.world import World

ORIGIN = (-20.54000, -47.40100, 1000.0)  # the small mission's field corner


def events_of(run_dir, ev):
    return [e for e in read_journal(run_dir / "journal.jsonl") if e["ev"] == ev]


def _freeze_mid_scout(after_setpoints: int):
    """The ground software frozen (SIGSTOP) mid-scout until PX4 has landed and disarmed
    the vehicle on its link-loss return: the event loop blocks (nothing of aqr-fly
    runs) and the link is silent both ways; it comes back just before the loop goes on,
    so the first state aqr-fly sees is the one PX4 shows after its landing."""

    def setup(fleet, mission):
        plant_disease_under_region(fleet, mission, radius_m=9.0)
        vehicle = fleet.vehicles["solo"]
        (endpoint,) = fleet.server.endpoints
        # holding on the offboard loss, as aqr-fly's preflight sets it (PX4's default sinks
        # to the ground first in the sim's faster time: the test of that is its own)
        endpoint.set_param("COM_OBL_RC_ACT", 5)
        send, calls = vehicle.set_trajectory, []

        async def freezing(*args):
            calls.append(args)
            if len(calls) == after_setpoints:
                endpoint.lose_link(600.0)
                deadline = time.monotonic() + 120.0
                while endpoint.vehicle.armed and time.monotonic() < deadline:
                    time.sleep(0.05)  # the whole process stopped: no await, no telemetry
                endpoint.lose_link(0.0)
                time.sleep(2.0)  # MAVSDK's own thread hears PX4 again before the loop runs
            await send(*args)

        vehicle.set_trajectory = freezing
        fleet.endpoint = endpoint

    return setup


def test_a_failsafe_landing_during_a_freeze_ends_the_flight_and_nothing_arms_again(tmp_path):
    summary, fleet, executor, run_dir = fly_mavlink(
        tmp_path, _freeze_mid_scout(after_setpoints=30), vehicles=SINGLE, scout_steps=12,
        capture_steps=3, policy="planner",
    )
    assert isinstance(summary, dict), summary
    endpoint = fleet.endpoint
    modes = [mode for _, mode in endpoint.mode_log]
    # PX4's own return landed it, and it showed OFFBOARD again on the ground
    assert "RTL" in modes and modes[modes.index("RTL") + 1:].count("OFFBOARD") >= 1
    # one take-off in the run: never armed again after the autopilot's landing
    assert modes.count("TAKEOFF") == 1
    assert [e["ev"] for e in read_journal(run_dir / "journal.jsonl")].count("armed") == 1
    (landed_by_px4,) = events_of(run_dir, "autopilot_landed")
    assert landed_by_px4["phase"] == "scout"
    # what aqr-fly heard: disarmed on the ground, in OFFBOARD (as PX4 SITL reported it)
    heard = [(e["armed"], e["in_air"], e["mode"]) for e in events_of(run_dir, "vehicle_state")
             if e["time_s"] >= landed_by_px4["time_s"]]
    assert (False, False, "OFFBOARD") in heard
    assert not endpoint.vehicle.armed and endpoint.vehicle.on_ground
    solo = summary["vehicles"]["solo"]
    assert solo["landed"] and solo["failsafe"] is not None
    assert exit_status_of(summary) == ExitStatus.ABORTED_LANDED


def test_a_short_freeze_holds_altitude_not_the_sinking_position_mode(tmp_path):
    """aqr-fly frozen 2 wall s (24 sim s) mid-scout, shorter than the link-loss timeout
    (3 wall s here): PX4's offboard loss alone (MAVSDK's thread, which resends the last
    setpoint, is frozen too). Preflight set COM_OBL_RC_ACT to hold: the vehicle holds
    its height, where PX4's default, Position mode with no RC, sank at 0.6 m/s."""
    heights = []

    def setup(fleet, mission):
        vehicle = fleet.vehicles["solo"]
        (endpoint,) = fleet.server.endpoints
        send, calls = vehicle.set_trajectory, []

        async def freezing(*args):
            calls.append(args)
            if len(calls) == 30:
                clock = fleet.world.clock
                t0, z0 = clock.now(), endpoint.vehicle.pos[2]
                endpoint.lose_link(2.0)
                time.sleep(2.0)  # the process stopped: no setpoint, no heartbeat
                heights.append((z0, endpoint.vehicle.pos[2], clock.now() - t0))
            await send(*args)

        vehicle.set_trajectory = freezing

    summary, fleet, _, run_dir = fly_mavlink(tmp_path, setup, vehicles=SINGLE, scout_steps=8,
                                             capture_steps=1)
    assert isinstance(summary, dict), summary
    ((z0, z1, frozen_s),) = heights
    assert frozen_s > 10.0 and z0 > 10.0
    assert abs(z1 - z0) < 1.0  # held (sinking: 0.6 m/s over the freeze)
    assert "Offboard loss: holding" in fleet.server.endpoints[0].status_texts
    assert all(v["landed"] for v in summary["vehicles"].values())


@pytest.fixture
def flying_vehicle():
    """A sim PX4 on a free port, already flying (armed and hovering at 8 m), with the
    default link-loss action (none) and no fence: another program's vehicle."""
    world = World(*ORIGIN, seed=3)
    server = MavlinkSimServer(world, speed=4.0)
    port = free_udp_port()
    drone = world.add_vehicle("solo")
    endpoint = server.add_vehicle(drone, sysid=1, port=port)
    with server:
        deadline = time.monotonic() + 10.0
        while drone.last_gps is None and time.monotonic() < deadline:
            time.sleep(0.05)

        def up():
            drone.arm()
            drone.takeoff(8.0)

        server.call_soon(up)
        deadline = time.monotonic() + 20.0
        while drone.mode != "HOLD" or drone.pos[2] < 7.5:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        yield endpoint, port


def _second_client(tmp_path, port):
    vehicles = f'  - {{name: solo, role: both, backend: mavsdk, connection: "udpin://127.0.0.1:{port}"}}'
    path = write_small_mission(tmp_path / "m", vehicles=vehicles, scout_steps=4, capture_steps=1)
    env = {**os.environ, "TMPDIR": str(tmp_path)}  # another user's, or a container's
    return subprocess.run(
        [*AQR_FLY, "fly", str(path), "--yes", "--plain", "--no-report",
         "--out", str(tmp_path / "run")],
        capture_output=True, text=True, env=env, timeout=120, check=False,
    )


def _untouched(endpoint):
    """Nothing of the second client's reached the vehicle: parameters at PX4's defaults,
    no fence, still flying in the mode it was left in."""
    assert endpoint.params["NAV_DLL_ACT"] == 0 and endpoint.params["GF_MAX_HOR_DIST"] == 0
    assert endpoint.fence_polygons == [] and endpoint.mission.items[1] == []
    assert [mode for _, mode in endpoint.mode_log][-1] == "HOLD"
    assert endpoint.vehicle.armed and endpoint.vehicle.in_air


def test_a_second_aqr_fly_on_a_held_port_is_refused_and_sends_nothing(tmp_path, flying_vehicle):
    endpoint, port = flying_vehicle
    held = lock_connection(f"udpin://0.0.0.0:{port}", "first")  # the first aqr-fly's
    try:
        done = _second_client(tmp_path, port)
        time.sleep(0.5)  # anything it sent has reached the sim's socket
    finally:
        held.release()
    assert done.returncode == ExitStatus.BAD_INPUT, done.stderr[-2000:]
    assert f"already in use by pid {os.getpid()}" in done.stderr
    assert "Traceback" not in done.stderr
    _untouched(endpoint)


def test_a_vehicle_flown_by_another_program_is_refused_before_any_command(
    tmp_path, flying_vehicle
):
    endpoint, port = flying_vehicle
    done = _second_client(tmp_path, port)
    time.sleep(0.5)
    assert done.returncode == ExitStatus.BAD_INPUT, done.stderr[-2000:]
    assert "the vehicle is already flying" in done.stderr
    _untouched(endpoint)
    assert not (tmp_path / "run").exists()  # refused before arming: no run folder is left


def test_exit_status_of_a_run_ended_by_a_failsafe_is_aborted_landed(tmp_path, capsys):
    path = write_small_mission(tmp_path / "m", scout_steps=30, capture_steps=6)
    out = tmp_path / "run"
    code = main(["rehearse", str(path), "--out", str(out), "--no-images", "--plain",
                 "--no-report", "--fault", "link-loss@45+40:capture"])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["vehicles"]["capture"]["failsafe"] == "link_loss"
    assert all(v["landed"] for v in summary["vehicles"].values())
    assert code == ExitStatus.ABORTED_LANDED == 3


def _summary(**vehicle):
    base = {"landed": True, "inside_fence": True, "failsafe": None, "phase": "landed"}
    return {"interrupted": False, "vehicles": {"a": base, "b": {**base, **vehicle}}}


@pytest.mark.parametrize(
    ("change", "status"),
    [
        ({}, ExitStatus.COMPLETED),
        ({"phase": "done"}, ExitStatus.COMPLETED),
        ({"failsafe": "autopilot_landed"}, ExitStatus.ABORTED_LANDED),
        ({"phase": "aborted on the ground"}, ExitStatus.ABORTED_LANDED),
        ({"inside_fence": False}, ExitStatus.ABORTED_LANDED),
        ({"landed": False, "failsafe": "link_loss"}, ExitStatus.NOT_LANDED),
    ],
)
def test_exit_status_tells_completed_aborted_and_not_landed_apart(change, status):
    assert exit_status_of(_summary(**change)) == status


def test_interrupted_is_130_unless_a_drone_is_still_up():
    s = _summary(failsafe="interrupt")
    s["interrupted"] = True
    assert exit_status_of(s) == ExitStatus.INTERRUPTED == 130
    s["vehicles"]["b"]["landed"] = False
    assert exit_status_of(s) == ExitStatus.NOT_LANDED


def test_the_planners_orbit_passes_are_lifted_to_min_agl_as_the_dqns_are(tmp_path):
    """One derivation of the pass heights (``Mission.orbit_pass_heights``) for both capture
    policies: a 0.2 m pass is flown at safety.min_agl_m (0.5 m), never below it."""
    from exec_support import fly

    def diseased_patch(fleet, mission):
        fleet.world.plants.stage[:] = 2  # mature, healthy: only the patch below is visited
        plant_disease_under_region(fleet, mission, radius_m=3.0)

    path = write_small_mission(tmp_path / "m", scout_steps=25, policy="planner")
    path.write_text(path.read_text().replace("orbit_passes_m: [0.5, 2.0]",
                                             "orbit_passes_m: [0.2, 2.0]"))
    run = tmp_path / "run"
    summary, fleet, ex = fly(path, run, setup=diseased_patch)
    orbit = [e for e in events_of(run, "frame") if e["frame_id"].startswith("orbit-")]
    assert orbit, "no orbit was flown"
    heights = sorted({round(e["planned"][2], 3) for e in orbit})
    assert heights[0] == pytest.approx(0.5) and max(heights) == pytest.approx(2.0)
    assert ex.mission.orbit_pass_heights() == [0.5, 2.0]
    assert ex.mission.orbit_pass_heights(0.5) == [1.0, 2.0]  # with PX4's drift margin

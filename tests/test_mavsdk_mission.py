"""A whole two-drone mission through the real MAVSDK client against two sim autopilots.

The same small mission as the in-process executor tests (``exec_support``), flown by
``MavsdkVehicle`` over loopback MAVLink: the outcomes must be the in-process ones
(landed at home inside the fence, a route journalled, frames and labels written, an
orbit around a diseased plant), with labels projected from the plant map because
the MAVLink camera delivers no pixels.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import math

import pytest
import shapely
from exec_support import (
    horizontal,
    inside_fence_and_landed,
    orbits_flown,
    plant_disease_under_region,
    write_small_mission,
)
from pymavlink.dialects.v20 import common as M

from aqr_field.cli import main
from aqr_field.cli.fly import parse_faults
from aqr_field.dataset.layout import read_index
from aqr_field.errors import CommandTimeout, ConfigError
from aqr_field.flight.executor import MissionExecutor
from aqr_field.flight.journal import read_journal
from aqr_field.flight.scout_phase import INSPECT_HOVER_S, INSPECT_RADIUS_M
from aqr_field.mission import load_mission
from aqr_field.policy.package import load_package
from aqr_field.vehicles.factory import build_fleet
from aqr_field.vehicles.mavlink_fleet import apply_mavlink_faults, build_mavlink_sim_fleet
from aqr_field.vehicles.mavsdk_backend import MavsdkVehicle

SPEED = 12.0  # sim seconds per wall second: the pair mission takes ~25 s of wall time


@pytest.fixture(scope="module")
def mavlink_run(tmp_path_factory):
    diseased = []

    def setup(fleet, mission):
        # a diseased patch wide enough that the region the coordinator picks around it
        # (wall-clock handover timing varies) has positives under its centre
        diseased.extend(plant_disease_under_region(fleet, mission, radius_m=9.0))
        # the scout's 10th trajectory setpoint times out once (MAVSDK streams setpoints
        # unacknowledged, so the MAVLink sim cannot refuse one): retried, and journalled
        scout, calls = fleet.vehicles["scout"], []
        send = scout.set_trajectory

        async def once_timing_out(*args):
            calls.append(args)
            if len(calls) == 10:
                raise CommandTimeout("scout: trajectory setpoint: no answer (test)")
            await send(*args)

        scout.set_trajectory = once_timing_out

    folder = tmp_path_factory.mktemp("mavlink-pair")
    summary, fleet, executor, run_dir = fly_mavlink(folder, setup, scout_steps=14, capture_steps=1)
    assert isinstance(summary, dict), summary
    return summary, fleet, executor, run_dir, diseased


def test_both_drones_flew_through_mavsdk_and_landed_at_home_inside_the_fence(mavlink_run):
    summary, fleet, executor, _, _ = mavlink_run
    assert all(isinstance(v, MavsdkVehicle) for v in fleet.vehicles.values())
    assert sorted(v.sysid for v in fleet.vehicles.values()) == [1, 2]
    assert inside_fence_and_landed(fleet, executor.mission) == {"scout": True, "capture": True}
    assert all(v["landed"] and v["inside_fence"] for v in summary["vehicles"].values())
    for name, drone in fleet.world.vehicles.items():
        assert horizontal(drone.true_enu(), drone.home) < 1.0, name
    # every command went over MAVLink and was acknowledged; the scout flew its route as
    # OFFBOARD trajectory setpoints (scout.flight: trajectory), the capture drone repositions
    for endpoint in fleet.server.endpoints:
        assert endpoint.sent_counts["COMMAND_ACK"] > 5
        assert "TAKEOFF" in [mode for _, mode in endpoint.mode_log]
    modes = {e.sysid: [mode for _, mode in e.mode_log] for e in fleet.server.endpoints}
    scout_id = fleet.vehicles["scout"].sysid
    assert "OFFBOARD" in modes[scout_id]
    scout_endpoint = next(e for e in fleet.server.endpoints if e.sysid == scout_id)
    assert scout_endpoint.offboard_counts["trajectory"] > 20  # position + feed-forward
    assert all("OFFBOARD" not in m for sysid, m in modes.items() if sysid != scout_id)


def test_route_detections_frames_and_labels_as_in_process(mavlink_run):
    summary, fleet, _, run_dir, diseased = mavlink_run
    events = read_journal(run_dir / "journal.jsonl")
    assert events[0]["ev"] == "run_start" and events[-1]["ev"] == "run_end"
    steps = [e for e in events if e["ev"] == "scout_step"]
    assert [e["index"] for e in steps] == list(range(14))
    assert summary["detections"] > 0
    index = read_index(run_dir / "dataset")
    journal_frames = {e["frame_id"]: e for e in events if e["ev"] == "frame"}
    assert len(index) == summary["frames"] > 0
    assert {r["frame_id"] for r in index} == set(journal_frames)
    assert summary["frames_by_source"]["capture"] == summary["capture_actions"] == 1
    for r in index:
        assert r["projected"] is True  # no pixels over MAVLink: labels from the plant map
        assert journal_frames[r["frame_id"]]["aqr"] == pytest.approx(r["aqr"], abs=1e-4)
    assert any(r["boxes"] for r in index)


def test_a_trajectory_setpoint_that_failed_is_journalled_as_a_trajectory_command(mavlink_run):
    _, _, _, run_dir, _ = mavlink_run
    events = read_journal(run_dir / "journal.jsonl")
    failed = [(e["vehicle"], e["command"], e["kind"]) for e in events
              if e["ev"] == "command_failed"]
    assert failed == [("scout", "trajectory", "timeout")]
    (ok,) = [e for e in events if e["ev"] == "command_ok"]
    assert (ok["vehicle"], ok["command"], ok["attempt"]) == ("scout", "trajectory", 2)


def test_orbit_flown_around_a_diseased_plant(mavlink_run):
    _, fleet, _, run_dir, diseased = mavlink_run
    orbits_flown(read_journal(run_dir / "journal.jsonl"), fleet.world.plants)


def test_factory_builds_mavsdk_vehicles_for_mavlink_sim_and_sitl(tmp_path):
    mission = load_mission(write_small_mission(tmp_path))
    fleet = build_fleet(mission, "mavlink-sim", images=False)
    try:
        assert fleet.backend == "mavlink-sim"
        urls = [v.connection_url for v in fleet.vehicles.values()]
        assert len(set(urls)) == 2 and all(u.startswith("udpin://127.0.0.1:") for u in urls)
        assert [e.sysid for e in fleet.server.endpoints] == [1, 2]
    finally:
        asyncio.run(fleet.close())
    sitl = build_fleet(mission, "sitl")
    assert [v.connection_url for v in sitl.vehicles.values()] == [
        "udpin://0.0.0.0:14540",
        "udpin://0.0.0.0:14541",
    ]
    assert sitl.plants is not None and all(
        hasattr(v, "detect_positives") for v in sitl.vehicles.values()
    )


def fly_mavlink(folder, setup, **mission_kw):
    """The small mission through MAVSDK after ``setup(fleet, mission)``: (summary | error, ...)."""
    mission = load_mission(write_small_mission(folder, **mission_kw))
    package = load_package(mission.policy_path)
    fleet = build_mavlink_sim_fleet(mission, images=False, speed=SPEED)
    setup(fleet, mission)
    run_dir = folder / "run"
    run_dir.mkdir()
    executor = MissionExecutor(
        mission, package, fleet.vehicles, run_dir, plants=fleet.plants, camera=fleet.camera
    )

    async def main():
        try:
            return await executor.run()
        except Exception as err:  # the test looks at what the user would be told
            return err
        finally:
            await fleet.close()

    return asyncio.run(main()), fleet, executor, run_dir


def test_denied_arm_through_mavlink_is_a_clear_error_and_nothing_flies(tmp_path):
    def deny(fleet, mission):
        for endpoint in fleet.server.endpoints:
            endpoint.deny_command("arm")

    summary, fleet, _, run_dir = fly_mavlink(tmp_path, deny, scout_steps=4, capture_steps=1)
    aborts = {
        e["vehicle"]: e for e in read_journal(run_dir / "journal.jsonl") if e["ev"] == "abort"
    }
    assert set(aborts) == {"scout", "capture"}
    for name, event in aborts.items():
        # MAVSDK's result and PX4-style status text reach the journal, naming the vehicle
        assert event["error"].startswith(
            f"{name}: arm failed after 3 tries: {name}: arm refused "
            "by the autopilot (COMMAND_DENIED)"
        )
        assert "denied (fault injection)" in event["error"]
        assert summary["vehicles"][name]["phase"] == "aborted on the ground"
    for drone in fleet.world.vehicles.values():
        assert not drone.armed and drone.on_ground and drone.distance_m == 0.0
    assert summary["frames"] == 0


def test_link_loss_mid_route_through_mavlink_holds_then_returns(tmp_path):
    def cut_capture_link(fleet, mission):
        plant_disease_under_region(fleet, mission)
        endpoint, world = fleet.server.endpoints[1], fleet.world
        assert endpoint.vehicle.name == "capture"

        # 10 sim s after the capture drone has climbed (preflight takes wall-clock time,
        # many sim seconds at this speed), 6 s of wall time (72 sim s) without a link
        def once_flying():
            if endpoint.vehicle.in_air and endpoint.vehicle.pos[2] > 3.0:
                world.schedule(world.clock.now() + 10.0, lambda: endpoint.lose_link(6.0))
            else:
                world.schedule(world.clock.now() + 0.5, once_flying)

        fleet.server.at_sim_time(0.0, once_flying)

    summary, fleet, executor, run_dir = fly_mavlink(
        tmp_path, cut_capture_link, scout_steps=8, capture_steps=1
    )
    assert isinstance(summary, dict), summary
    assert inside_fence_and_landed(fleet, executor.mission) == {"scout": True, "capture": True}
    events = read_journal(run_dir / "journal.jsonl")
    assert [e["vehicle"] for e in events if e["ev"] == "link_lost"] == ["capture"]
    assert [e for e in events if e["ev"] == "link_restored"]
    # the autopilot side: PX4's NAV_DLL_ACT after COM_DL_LOSS_T, holding COM_FAIL_ACT_T first
    failsafe = fleet.server.endpoints[1].failsafe
    assert (failsafe.reason, failsafe.action, failsafe.done) == ("no GCS link", "RTL", True)
    drone = fleet.world.vehicles["capture"]
    assert horizontal(drone.true_enu(), drone.home) < 1.0  # it returned home
    assert summary["vehicles"]["scout"]["failsafe"] is None


def test_rehearse_faults_land_on_the_mavlink_endpoints(tmp_path):
    mission = load_mission(write_small_mission(tmp_path))
    fleet = build_mavlink_sim_fleet(mission, images=False, speed=SPEED)
    try:
        specs = [
            "reject:armx2:scout",
            "timeout:rtl:capture",
            "link-loss@30+24:capture",
            "gps-jump@20:scout",
        ]
        apply_mavlink_faults(fleet, parse_faults(specs, mission), mission)
        scout, capture = fleet.server.endpoints
        fleet.server.stop()  # the switches are applied in the server thread: let it finish
        assert scout.faults.denied == {400: 2}  # MAV_CMD_COMPONENT_ARM_DISARM, twice
        assert capture.faults.ignored == {176: mission.safety.command_retries + 1}  # DO_SET_MODE
        assert [(g.start_s, g.offset_enu_m) for g in scout.vehicle.gps.glitches] == [
            (20.0, (50.0, 0.0, 0.0))
        ]
        with pytest.raises(ConfigError, match="reject:capture: that command does not travel"):
            apply_mavlink_faults(fleet, parse_faults(["reject:capture"], mission), mission)
    finally:
        asyncio.run(fleet.close())


def test_rehearse_cli_flies_mavlink_sim_with_a_fault_and_a_speed(tmp_path, capsys):
    """``aqr-fly rehearse --backend mavlink-sim --fault link-loss@T+S:capture --speed K``."""
    path = write_small_mission(tmp_path / "m", scout_steps=8, capture_steps=1)
    out = tmp_path / "run"
    args = ["rehearse", str(path), "--backend", "mavlink-sim", "--out", str(out)]
    flags = ["--fault", "link-loss@45+72:capture", "--speed", f"{SPEED:g}", "--no-report"]
    assert main([*args, *flags, "--plain"]) == 0, capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["backend"] == "mavlink-sim" and summary["sim"]["speed"] == SPEED
    assert summary["sim"]["faults"] == ["link-loss@45+72:capture"]
    assert all(v["landed"] and v["inside_fence"] for v in summary["vehicles"].values())
    events = read_journal(out / "journal.jsonl")
    lost = [e for e in events if e["ev"] == "link_lost"]
    assert [e["vehicle"] for e in lost] == ["capture"]
    assert [e for e in events if e["ev"] == "link_restored"]


def test_the_mission_fence_is_uploaded_to_each_autopilot_at_preflight(mavlink_run):
    _, fleet, executor, run_dir, _ = mavlink_run
    events = read_journal(run_dir / "journal.jsonl")
    uploads = {e["vehicle"]: e for e in events if e["ev"] == "autopilot_fence"}
    assert {name: e["uploaded"] for name, e in uploads.items()} == {"scout": True,
                                                                     "capture": True}
    order = [e["ev"] for e in events]
    assert order.index("autopilot_fence") < order.index("armed")
    fence = executor.mission.geofence_area().shape
    for endpoint in fleet.server.endpoints:
        (polygon,) = endpoint.fence_polygons
        # the same polygon, through lat/lon and back into the sim's metres
        assert polygon.symmetric_difference(fence).area < 1e-3 * fence.area
        # and PX4's cylinder around home just enclosing it: the farthest fence point from
        # home (shapely's Hausdorff distance from the point) and the ceiling, 2 m out
        # rounded up to a metre
        reach = shapely.Point(endpoint.vehicle.home[:2]).hausdorff_distance(fence)
        assert reach + 2.0 <= endpoint.params["GF_MAX_HOR_DIST"] < reach + 3.0
        assert endpoint.params["GF_MAX_VER_DIST"] == executor.mission.geofence.max_alt_m + 2.0
        cylinder = {r["name"]: r for r in uploads[endpoint.vehicle.name]["cylinder"]}
        assert cylinder["GF_MAX_HOR_DIST"]["was"] == 0.0  # PX4's default: off
        assert cylinder["GF_MAX_HOR_DIST"]["now"] == endpoint.params["GF_MAX_HOR_DIST"]


@pytest.mark.parametrize("flight", ["trajectory", "velocity"])
def test_a_fence_shrunk_under_the_flying_scout_ends_in_the_autopilots_return(tmp_path, flight):
    def shrink_scout_fence(fleet, mission):
        endpoint, world = fleet.server.endpoints[0], fleet.world
        assert endpoint.vehicle.name == "scout"
        grid = mission.grid_map()
        # a 4 m square at the field's far corner: the scout, on its route, is outside it
        corner = [(grid.width_m - dx, grid.length_m - dy) for dx, dy in
                  ((0, 0), (4, 0), (4, 4), (0, 4))]
        square = [grid.enu_to_geodetic(e, n, 0.0)[:2] for e, n in corner]

        def once_on_route():
            if endpoint.vehicle.mode == "OFFBOARD":  # flying its route's offboard path
                endpoint.replace_fence([(float(a), float(b)) for a, b in square])
            else:
                world.schedule(world.clock.now() + 0.5, once_on_route)

        fleet.server.at_sim_time(0.0, once_on_route)

    # a failsafe owns the vehicle under either kind of offboard setpoint
    summary, fleet, executor, run_dir = fly_mavlink(
        tmp_path, shrink_scout_fence, scout_steps=10, capture_steps=1, flight=flight
    )
    assert isinstance(summary, dict), summary
    assert fleet.server.endpoints[0].offboard_counts[flight] > 0  # flown as asked
    scout = fleet.world.vehicles["scout"]
    assert scout.on_ground and not scout.armed
    assert horizontal(scout.true_enu(), scout.home) < 1.0  # returned home and landed there
    # PX4's GF_ACTION (set to return at preflight), after COM_FAIL_ACT_T's hold
    failsafe = fleet.server.endpoints[0].failsafe
    assert (failsafe.reason, failsafe.action, failsafe.done) == ("geofence breached", "RTL", True)
    events = read_journal(run_dir / "journal.jsonl")
    followed = [e for e in events if e["ev"] == "failsafe" and e["vehicle"] == "scout"]
    assert followed and followed[0]["failsafe"] == "autopilot_failsafe"  # followed, not fought
    assert summary["vehicles"]["scout"]["landed"]


def test_a_refused_fence_upload_leaves_the_cylinder_whose_breach_returns_the_scout(tmp_path):
    def refuse_uploads_then_shrink_the_cylinder(fleet, mission):
        endpoint, world = fleet.server.endpoints[0], fleet.world
        assert endpoint.vehicle.name == "scout"
        endpoint.fail_mission_storage()  # as this PX4 SITL build with its dataman deaf

        def once_on_route():
            if endpoint.vehicle.mode == "OFFBOARD":  # flying its route in offboard
                endpoint.set_param("GF_MAX_HOR_DIST", 1.0)  # a ground station shrinks it
            else:
                world.schedule(world.clock.now() + 0.5, once_on_route)

        fleet.server.at_sim_time(0.0, once_on_route)

    summary, fleet, executor, run_dir = fly_mavlink(
        tmp_path, refuse_uploads_then_shrink_the_cylinder, scout_steps=10, capture_steps=1
    )
    assert isinstance(summary, dict), summary
    events = read_journal(run_dir / "journal.jsonl")
    fence = {e["vehicle"]: e for e in events if e["ev"] == "autopilot_fence"}
    assert fence["scout"]["uploaded"] is False
    assert fence["scout"]["error"] == ("scout: geofence upload refused by the autopilot "
                                       "(ERROR); autopilot: 'Unable to write on micro SD'")
    assert fence["capture"]["uploaded"] is True
    assert {r["name"] for r in fence["scout"]["cylinder"]} == {"GF_MAX_HOR_DIST",
                                                               "GF_MAX_VER_DIST"}
    endpoint = fleet.server.endpoints[0]
    assert endpoint.fence_polygons == []  # nothing but the cylinder on the scout's autopilot
    failsafe = endpoint.failsafe
    assert (failsafe.reason, failsafe.action, failsafe.done) == ("geofence breached", "RTL", True)
    scout = fleet.world.vehicles["scout"]
    assert scout.on_ground and not scout.armed
    assert horizontal(scout.true_enu(), scout.home) < 1.0  # returned home and landed there
    followed = [e for e in events if e["ev"] == "failsafe" and e["vehicle"] == "scout"]
    assert followed and followed[0]["failsafe"] == "autopilot_failsafe"
    assert summary["vehicles"]["scout"]["landed"]


def test_a_vehicle_left_in_offboard_on_the_ground_is_put_in_hold_before_arming(tmp_path):
    """PX4 restores OFFBOARD on the ground after a failsafe landing ended an offboard
    flight, and fails its pre-arm checks in it: the next run commands Hold, then arms."""
    def left_in_offboard(fleet, mission):
        for endpoint in fleet.server.endpoints:
            endpoint.vehicle.mode = "OFFBOARD"
            assert not endpoint._armable()  # as PX4: no arming in an unfed OFFBOARD

    summary, fleet, executor, run_dir = fly_mavlink(
        tmp_path, left_in_offboard, scout_steps=4, capture_steps=1
    )
    assert isinstance(summary, dict), summary
    events = read_journal(run_dir / "journal.jsonl")
    resets = {e["vehicle"] for e in events if e["ev"] == "mode_reset"}
    assert resets == {"scout", "capture"}
    assert inside_fence_and_landed(fleet, executor.mission) == {"scout": True, "capture": True}


def test_a_vehicle_left_in_mission_on_the_ground_flies_no_stale_mission(tmp_path):
    """PX4 shows MISSION again on the ground after a failsafe landing ended a mission
    flight, and armed in it takes off into the mission it holds (an earlier run's, maybe
    another field's). MAVSDK's arm commands Hold first from MISSION (its action plugin
    does for PX4): pinned here, so a change of the arm path cannot let that mission fly."""
    def left_in_mission(fleet, mission):
        for endpoint in fleet.server.endpoints:
            lat, lon, _ = endpoint.world.to_geodetic(60.0, 60.0, 0.0)  # 60 m off, NE
            stale = endpoint.mav.mission_item_int_encode(
                0, 0, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT, 1, 1,
                0, 2, 0, math.nan, int(lat * 1e7), int(lon * 1e7), 20.0, 0,
            )
            endpoint.mission.items[0], endpoint.mission.active = [stale], True
            assert endpoint.shown_mode() == "MISSION"

    summary, fleet, executor, run_dir = fly_mavlink(
        tmp_path, left_in_mission, scout_steps=4, capture_steps=1
    )
    assert isinstance(summary, dict), summary
    for endpoint in fleet.server.endpoints:
        assert not any("stored mission" in text for text in endpoint.status_texts)
        assert not endpoint.mission.active
    assert inside_fence_and_landed(fleet, executor.mission) == {"scout": True, "capture": True}


def test_the_trajectory_scout_stays_in_offboard_through_an_inspect_and_holds_its_cell(tmp_path):
    # value-coverage over 26 steps of the small mission: 25 cells and one INSPECT at the
    # table's best cell (2, 2), mid-route; the scout's true track sampled in sim time
    track = []

    def sample_scout(fleet, mission):
        endpoint, world = fleet.server.endpoints[0], fleet.world
        assert endpoint.vehicle.name == "scout"

        def every():
            v = endpoint.vehicle
            track.append((world.clock.now(), v.mode, *v.true_enu()[:2], math.hypot(*v.vel[:2])))
            world.schedule(world.clock.now() + 0.1, every)

        fleet.server.at_sim_time(0.0, every)

    summary, fleet, executor, run_dir = fly_mavlink(
        tmp_path, sample_scout, route="value-coverage", scout_steps=26, capture_steps=1
    )
    assert isinstance(summary, dict), summary
    events = read_journal(run_dir / "journal.jsonl")
    steps = [e for e in events if e["ev"] == "scout_step" and e["vehicle"] == "scout"]
    assert [e["index"] for e in steps] == list(range(26))  # every step journalled, in order
    (inspect,) = [e for e in steps if e["action"] == "INSPECT"]
    assert 0 < inspect["index"] < 25  # mid-route: the path goes on after it
    # one OFFBOARD from the route's first cell to its last: no hold, no new start at the stop
    modes = [m for _, m in fleet.server.endpoints[0].mode_log]
    assert modes.count("OFFBOARD") == 1
    grid = executor.mission.grid_map()
    centre = [float(x) for x in grid.cell_center_enu(*inspect["planned"])]
    # stopped at the INSPECT cell for its dwell, in OFFBOARD (the longest such run; the
    # vehicle flies in its GPS frame, metres off the true centre, and a load-delayed
    # vehicle arrives into the reference's 2-s dwell: half of it is asked). Passing
    # through, the scout would turn this cell's corner at 4-5 m/s
    held, run = 0.0, 0.0
    for (t0, mode, e, n, v), (t1, *_) in itertools.pairwise(track):
        near = mode == "OFFBOARD" and math.dist((e, n), centre) < 3.0 and v < 1.0
        run = run + (t1 - t0) if near else 0.0
        held = max(held, run)
    assert held >= INSPECT_HOVER_S / 2
    # it sensed at the INSPECT radius there, and the scout landed at home
    assert any(e["ev"] == "detection" and e["radius_m"] == INSPECT_RADIUS_M for e in events)
    scout = fleet.world.vehicles["scout"]
    assert scout.on_ground and not scout.armed and summary["vehicles"]["scout"]["landed"]

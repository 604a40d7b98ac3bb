"""``scout.flight: mission``: the scout's route as the autopilot's own mission, through the
real MAVSDK client against the MAVLink sim, which turns fly-through waypoints as PX4 does.

A flown mission lands inside the fence with every route step journalled; a refused
upload (a PX4 whose mission storage is dead) falls back to the trajectory and still
lands; a failsafe in mid-mission takes the vehicle out of it, home and down; a resumed
run flies on from the steps done.
"""

from __future__ import annotations

import asyncio
import math

import pytest
from exec_support import (
    arm_once_fixed,
    fly,
    horizontal,
    inside_fence_and_landed,
    write_small_mission,
)
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.mission import MissionAsync
from mavsdk.plugins.mission import MissionItem, MissionPlan
from pymavlink.dialects.v20 import common as M
from test_mavsdk_mission import SPEED, fly_mavlink

from aqr_field.flight.executor import MissionExecutor
from aqr_field.flight.journal import Journal, read_journal
from aqr_field.flight.scout_phase import INSPECT_HOVER_S
from aqr_field.mission import load_mission
from aqr_field.policy.package import load_package
from aqr_field.vehicles.mavlink_fleet import build_mavlink_sim_fleet
from aqr_field.vehicles.mavsdk_backend import MavsdkVehicle
from sim_backend.mavlink_autopilot import MavlinkSimServer, free_udp_port
from sim_backend.world import World

STEPS = 30  # the small field's value-coverage route: INSPECTs at its start, middle and end


def _route_steps(events) -> list[dict]:
    return [e for e in events if e["ev"] == "scout_step" and e["vehicle"] == "scout"]


@pytest.fixture(scope="module")
def mission_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("scout-mission")
    summary, fleet, executor, run_dir = fly_mavlink(
        folder, lambda fleet, mission: None, scout_steps=STEPS, capture_steps=1,
        route="value-coverage", flight="mission",
    )
    assert isinstance(summary, dict), summary
    return summary, fleet, executor, read_journal(run_dir / "journal.jsonl")


def test_a_mission_flown_route_lands_inside_the_fence_with_every_step_journalled(mission_run):
    summary, fleet, executor, events = mission_run
    assert inside_fence_and_landed(fleet, executor.mission) == {"scout": True, "capture": True}
    steps = _route_steps(events)
    assert [e["index"] for e in steps] == list(range(STEPS))
    assert any(e["action"] == "INSPECT" for e in steps)
    scout = fleet.server.endpoints[0]
    assert scout.vehicle.name == "scout"
    # flown as the autopilot's mission, never in offboard: one waypoint per cell entered
    # and per INSPECT, fly-through (hold 0) but for the INSPECTs, which hold the hover
    assert sum(scout.offboard_counts.values()) == 0
    assert not [e for e in events if e["ev"] == "scout_flight" and e["vehicle"] == "scout"]
    waypoints = [it for it in scout.mission.items[0] if it.command == M.MAV_CMD_NAV_WAYPOINT]
    (uploaded,) = [e for e in events if e["ev"] == "mission_uploaded"]
    assert uploaded["waypoints"] == len(waypoints)
    # MAVSDK's stop: a waypoint holding 0.5 s, then its hold as a NAV_DELAY there
    inspects = [e for e in steps if e["action"] == "INSPECT"]
    assert sorted(it.param1 for it in waypoints if it.param1 > 0) == [0.5] * len(inspects)
    loiters = [it.param1 for it in scout.mission.items[0]
               if it.command == M.MAV_CMD_NAV_DELAY]
    assert loiters == [INSPECT_HOVER_S] * len(inspects)
    grid = executor.mission.grid_map()
    for it, step in zip(waypoints, [s for k, s in enumerate(steps) if k == 0 or s["action"]
                                    == "INSPECT" or s["planned"] != steps[k - 1]["planned"]],
                        strict=True):
        e, n, _ = fleet.world.to_enu(it.x * 1e-7, it.y * 1e-7)
        assert math.dist((e, n), grid.cell_center_enu(*step["planned"])) < 0.01
        assert it.z == executor.mission.altitudes.scout_m
    speeds = [it.param2 for it in scout.mission.items[0]
              if it.command == M.MAV_CMD_DO_CHANGE_SPEED]
    assert set(speeds) == {executor.mission.speeds.cruise_m_s}
    assert summary["vehicles"]["scout"]["failsafe"] is None


def test_a_refused_mission_upload_falls_back_to_the_trajectory_and_lands(tmp_path):
    def refuse_uploads(fleet, mission):
        fleet.server.endpoints[0].fail_mission_storage()  # as a PX4 with its dataman deaf

    summary, fleet, executor, run_dir = fly_mavlink(
        tmp_path, refuse_uploads, scout_steps=12, capture_steps=1, route="value-coverage",
        flight="mission",
    )
    assert isinstance(summary, dict), summary
    events = read_journal(run_dir / "journal.jsonl")
    (fallback,) = [e for e in events if e["ev"] == "scout_flight" and e["vehicle"] == "scout"]
    assert fallback["flight"] == "trajectory"
    assert fallback["detail"] == (
        "the autopilot took no mission: scout: mission upload refused by the autopilot "
        "(PROTOCOL_ERROR); autopilot: 'Unable to write on micro SD'"
    )
    scout = fleet.server.endpoints[0]
    assert scout.mission.items[0] == [] and scout.offboard_counts["trajectory"] > 20
    assert [e["index"] for e in _route_steps(events)] == list(range(12))
    assert inside_fence_and_landed(fleet, executor.mission) == {"scout": True, "capture": True}


def test_a_low_battery_in_mid_mission_takes_the_scout_out_of_it_home_and_down(tmp_path):
    def drain_on_the_fifth_waypoint(fleet, mission):
        endpoint, world = fleet.server.endpoints[0], fleet.world

        def once_in_mission():
            if endpoint.mission.active and endpoint.mission.current >= 8:  # DO_ items between
                endpoint.battery_drop(30.0)  # above PX4's critical level: aqr-fly's own call
            else:
                world.schedule(world.clock.now() + 0.2, once_in_mission)

        fleet.server.at_sim_time(0.0, once_in_mission)

    summary, fleet, executor, run_dir = fly_mavlink(
        tmp_path, drain_on_the_fifth_waypoint, scout_steps=STEPS, capture_steps=1,
        route="value-coverage", flight="mission",
    )
    assert isinstance(summary, dict), summary
    events = read_journal(run_dir / "journal.jsonl")
    failsafes = [e for e in events if e["ev"] == "failsafe" and e["vehicle"] == "scout"]
    assert [(e["failsafe"], e["action"], e["phase"]) for e in failsafes] == [
        ("low_battery", "rtl", "scout")
    ]
    done = _route_steps(events)
    assert 4 <= len(done) < STEPS  # the mission was left part-way
    endpoint = fleet.server.endpoints[0]
    assert not endpoint.mission.active and endpoint.failsafe is None  # aqr-fly's RTL, not PX4's
    assert "RTL" in [mode for _, mode in endpoint.mode_log]
    scout = fleet.world.vehicles["scout"]
    assert scout.on_ground and not scout.armed
    assert horizontal(scout.true_enu(), scout.home) < 1.0
    assert summary["vehicles"]["scout"]["landed"]


async def _fly_waypoints(port: int, items: list[MissionItem], drone) -> None:
    ground = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        await ground.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await ground.first_autopilot(10.0)
        assert system is not None
        mission, action = MissionAsync(system), ActionAsync(system)
        await mission.upload_mission(MissionPlan(items))
        await arm_once_fixed(action)
        await action.set_takeoff_altitude(10.0)
        await action.takeoff()
        while not (drone.in_air and drone.mode == "HOLD" and drone.pos[2] > 9.7):
            await asyncio.sleep(0.05)
        await mission.start_mission()
        progress = mission.subscribe_mission_progress()
        try:
            async for p in progress:
                if p.current >= p.total:
                    break
        finally:
            await progress.aclose()
    finally:
        ground.destroy()


def test_the_sim_turns_fly_through_waypoints_as_px4_and_stops_at_a_hold(tmp_path):
    """PX4's cornering (``PositionSmoothing``): through a fly-through waypoint at most
    sqrt(MPC_XY_TRAJ_P * MPC_ACC_HOR * r * tan(alpha / 2)), switched to the next leg at
    the acceptance radius r; straight on, no slowing; a hold stops and holds."""
    world = World(-20.54, -47.401, 1000.0, seed=4)  # no wind
    drone = world.add_vehicle("d", (0.0, 0.0, 0.0), gps_sigma_m=0.3)
    server = MavlinkSimServer(world, speed=8.0)
    port = free_udp_port()
    server.add_vehicle(drone, sysid=1, port=port)
    # east 30 m (straight on through 15 m), a right angle north, 30 m on, a 3-s hold, on
    path = [(15.0, 0.0, 0.0), (30.0, 0.0, 0.0), (30.0, 30.0, 3.0), (30.0, 45.0, 0.0)]
    radius = 2.5
    items = []
    for e, n, hold in path:
        lat, lon, _ = world.to_geodetic(e, n)
        items.append(MissionItem(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=10.0,
                                 speed_m_s=5.0, is_fly_through=hold == 0,
                                 loiter_time_s=hold if hold else math.nan,
                                 acceptance_radius_m=radius if hold == 0 else 0.5))
    track: list[tuple[float, float, float, float]] = []

    def sample() -> None:
        track.append((world.clock.now(), drone.pos[0], drone.pos[1], math.hypot(*drone.vel[:2])))
        world.schedule(world.clock.now() + 0.05, sample)

    with server:
        server.call_soon(sample)
        asyncio.run(asyncio.wait_for(_fly_waypoints(port, items, drone), 120))

    def near(e, n, within):
        return [s for s in track if math.hypot(s[1] - e, s[2] - n) < within]

    # straight on: at cruise through the waypoint
    assert min(s[3] for s in near(15.0, 0.0, 3.0)) > 4.5
    # the right angle: PX4's 0.5 * 3 m/s^2 * 2.5 m * tan(45 deg), about 1.9 m/s, not a stop,
    # and the corner cut inside the acceptance radius
    turn = math.sqrt(0.5 * 3.0 * radius)
    corner = near(30.0, 0.0, radius + 1.0)
    assert 0.7 * turn < min(s[3] for s in corner) < 1.3 * turn
    assert 0.3 < min(math.hypot(s[1] - 30.0, s[2]) for s in track) < radius
    # the hold: stopped over the point for its 3 s
    held = [s for s in near(30.0, 30.0, 0.5) if s[3] < 0.3]
    assert held and held[-1][0] - held[0][0] >= 2.5


class Killed(SystemExit):
    """Stands in for SIGKILL: nothing after it is journalled, no handler catches it."""


def _killing_journal(after_scout_steps: int):
    class KilledJournal(Journal):
        def write(self, ev, **data):
            record = super().write(ev, **data)
            if ev == "scout_step" and data["index"] + 1 == after_scout_steps:
                raise Killed
            return record

    return KilledJournal


def test_a_resumed_mission_uploads_and_flies_the_steps_not_done(tmp_path, monkeypatch):
    """The run stopped dead in mid-mission (its last landing attempt lands the vehicles),
    then ``--resume``: the mission uploaded again holds only the steps not journalled, and
    each step is journalled once over both runs."""
    steps = 14
    mission = load_mission(write_small_mission(tmp_path, scout_steps=steps, capture_steps=1,
                                               route="value-coverage", flight="mission"))
    package = load_package(mission.policy_path)
    fleet = build_mavlink_sim_fleet(mission, images=False, speed=SPEED)
    run_dir = tmp_path / "run"
    run_dir.mkdir()

    async def fly(vehicles, resume):
        executor = MissionExecutor(mission, package, vehicles, run_dir, plants=fleet.plants,
                                   camera=fleet.camera, resume=resume)
        try:
            return await executor.run()
        finally:
            for v in vehicles.values():
                await v.close()

    with monkeypatch.context() as mp:
        mp.setattr("aqr_field.flight.executor.Journal", _killing_journal(6))
        with pytest.raises(Killed):
            asyncio.run(fly(fleet.vehicles, resume=False))
    again = {name: MavsdkVehicle(name, v.connection_url, origin=v.origin,
                                 detector=v.detect_positives, clock=v.clock)
             for name, v in fleet.vehicles.items()}
    try:
        summary = asyncio.run(fly(again, resume=True))
    finally:
        asyncio.run(fleet.close())
    assert isinstance(summary, dict), summary
    events = read_journal(run_dir / "journal.jsonl")
    assert sorted(e["index"] for e in _route_steps(events)) == list(range(steps))
    first, second = [e for e in events if e["ev"] == "mission_uploaded"]
    assert (first["waypoints"], second["waypoints"]) == (steps, steps - 6)  # a cell a step
    assert inside_fence_and_landed(fleet, mission) == {"scout": True, "capture": True}


def test_a_backend_without_missions_flies_the_route_as_repositions(tmp_path):
    """The in-process sim has neither missions nor offboard control: as for
    ``trajectory``, each cell a reposition, said once in the journal."""
    path = write_small_mission(tmp_path, scout_steps=12, capture_steps=1, flight="mission")
    summary, fleet, executor = fly(path, tmp_path / "run")
    events = read_journal(tmp_path / "run" / "journal.jsonl")
    flights = [e for e in events if e["ev"] == "scout_flight"]
    assert [(e["vehicle"], e["flight"]) for e in flights] == [("scout", "reposition")]
    assert not [e for e in events if e["ev"] == "mission_uploaded"]
    assert [e["index"] for e in _route_steps(events)] == list(range(12))
    assert inside_fence_and_landed(fleet, executor.mission) == {"scout": True, "capture": True}

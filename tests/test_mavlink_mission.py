"""An exported QGC .plan flown on the sim autopilot through MAVSDK's mission protocol:
imported, uploaded (MISSION_COUNT / REQUEST_INT / ITEM_INT / ACK), started, flown."""

from __future__ import annotations

import asyncio
import json
import math

import pytest
from exec_support import arm_once_fixed, write_small_mission
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync

from aqr_field.cli import main
from aqr_field.mission import load_mission
from sim_backend.mavlink_autopilot import MavlinkSimServer, free_udp_port
from sim_backend.world import World


async def _fly_plan(plan_path, port: int, drone) -> tuple[list[int], object]:
    ground = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        await ground.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await ground.first_autopilot(10.0)
        assert system is not None
        mission = MissionRawAsync(system)
        data = await mission.import_qgroundcontrol_mission(str(plan_path))
        await mission.clear_mission()
        await mission.upload_mission(data.mission_items)
        action = ActionAsync(system)
        await arm_once_fixed(action)
        await mission.start_mission()
        reached = []
        progress = mission.subscribe_mission_progress()
        try:
            async for p in progress:
                reached.append(p.current)
                if not drone.armed and drone.on_ground and p.current >= p.total:
                    break
        finally:
            await progress.aclose()
        return reached, data
    finally:
        ground.destroy()


def test_an_exported_plan_is_uploaded_started_and_flown_to_the_landing(tmp_path):
    path = write_small_mission(tmp_path, scout_steps=4)
    plan = tmp_path / "scout.plan"
    assert main(["plan", str(path), "--qgc", str(plan)]) == 0
    grid = load_mission(path).grid_map()
    world = World(grid.origin_lat, grid.origin_lon, grid.origin_alt, seed=2)
    drone = world.add_vehicle("solo", (0.0, 0.0, 0.0), gps_sigma_m=0.5)
    server = MavlinkSimServer(world, speed=10.0)
    port = free_udp_port()
    endpoint = server.add_vehicle(drone, sysid=1, port=port)
    track = []
    with server:
        server.call_soon(lambda: _sample(world, drone, track))
        reached, data = asyncio.run(asyncio.wait_for(_fly_plan(plan, port, drone), 120))
    items = json.loads(plan.read_text())["mission"]["items"]
    assert len(endpoint.mission.items[0]) == len(items) == len(data.mission_items)
    assert max(reached) == len(items)  # MAVSDK: every item reached, the return included
    assert drone.on_ground and not drone.armed
    assert math.hypot(*drone.true_enu()[:2]) < 1.0  # landed at home
    scout_m = load_mission(path).altitudes.scout_m
    for it in items[2:-1]:  # each waypoint visited at the scout altitude
        e, n, _ = world.to_enu(it["params"][4], it["params"][5])
        assert min(math.hypot(p[0] - e, p[1] - n) + abs(p[2] - scout_m) for p in track) < 1.5


def _sample(world, drone, track) -> None:
    track.append(drone.true_enu())
    world.schedule(world.clock.now() + 0.2, lambda: _sample(world, drone, track))


@pytest.mark.parametrize(
    "x, z, result", [(int(95e7), 15.0, "INVALID_PARAM5_X"), (0, math.nan, "INVALID_PARAM7")]
)
def test_an_item_px4_would_refuse_fails_the_upload(tmp_path, x, z, result):
    from pymavlink import mavutil

    M = mavutil.mavlink
    world = World(-20.54, -47.401, 1000.0)
    server = MavlinkSimServer(world, speed=5.0)
    port = free_udp_port()
    endpoint = server.add_vehicle(world.add_vehicle("d"), sysid=7, port=port)
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    try:
        with server:
            gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
            gcs.mav.mission_count_send(7, 1, 1, 0)
            req = gcs.recv_match(type="MISSION_REQUEST_INT", blocking=True, timeout=5)
            assert req is not None and req.seq == 0
            gcs.mav.mission_item_int_send(7, 1, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                          M.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, math.nan,
                                          x, 0, z, 0)
            ack = gcs.recv_match(type="MISSION_ACK", blocking=True, timeout=5)
            assert ack.type == getattr(M, f"MAV_MISSION_{result}")
            assert endpoint.mission.items[0] == []
            gcs.mav.mission_clear_all_send(7, 1, 0)
            ack = gcs.recv_match(type="MISSION_ACK", blocking=True, timeout=5)
            assert ack.type == M.MAV_MISSION_ACCEPTED
    finally:
        gcs.close()

"""MavsdkVehicle through the real MAVSDK client against the MAVLink sim autopilot on loopback."""

from __future__ import annotations

import asyncio
import contextlib
import math

import pymap3d
import pytest

from aqr_field.errors import CommandRejected, CommandTimeout, VehicleError
from aqr_field.flight.estimation import PositionFilter
from aqr_field.vehicles.mavsdk_backend import MavsdkVehicle, ScaledWallClock
from sim_backend.mavlink_autopilot import MavlinkSimServer, free_udp_port
from sim_backend.world import World

ORIGIN = (-20.5400, -47.4010, 1000.0)


@contextlib.contextmanager
def sim(n: int = 1, speed: float = 5.0, params: dict | None = None, gps_sigma_m: float = 1.0):
    """``n`` drones 20 m apart in one world, each behind its own endpoint; yields (server, urls)."""
    world = World(*ORIGIN, seed=11)
    server = MavlinkSimServer(world, speed=speed)
    urls = []
    for i in range(n):
        drone = world.add_vehicle(
            f"d{i + 1}",
            (5.0 + 20.0 * i, 5.0, 0.0),
            gps_sigma_m=gps_sigma_m,
            gps_bias_sigma_m=1.5 * gps_sigma_m,
        )
        port = free_udp_port()
        server.add_vehicle(drone, sysid=i + 1, port=port, params=params)
        urls.append(f"udpin://0.0.0.0:{port}")
    with server:
        yield server, urls


async def first(stream, pred, timeout_s: float = 30.0):
    """The first value of ``stream`` satisfying ``pred``, bounded in time."""

    async def scan():
        async for value in stream:
            if pred(value):
                return value

    try:
        return await asyncio.wait_for(scan(), timeout_s)
    finally:
        await stream.aclose()


async def ready_vehicle(name: str, url: str, clock=None) -> MavsdkVehicle:
    v = MavsdkVehicle(name, url, origin=ORIGIN, clock=clock)
    await v.connect(timeout_s=10)
    await v.wait_ready(timeout_s=15)
    return v


async def flying(v: MavsdkVehicle, alt_m: float) -> None:
    await v.arm()
    await v.takeoff(alt_m)
    await first(v.position_stream(), lambda p: p.alt_rel_m > alt_m - 2.0)


def test_two_drones_fly_through_mavsdk_with_distinct_system_ids():
    async def scenario(server: MavlinkSimServer, urls: list[str]) -> None:
        a, b = await asyncio.gather(ready_vehicle("a", urls[0]), ready_vehicle("b", urls[1]))
        try:
            assert (a.sysid, b.sysid) == (1, 2)
            da, db = server.world.vehicles["d1"], server.world.vehicles["d2"]
            for v, drone in ((a, da), (b, db)):
                home = server.world.to_geodetic(*drone.home)
                assert v.home.lat_deg == pytest.approx(home[0], abs=1e-6)
                assert v.home.lon_deg == pytest.approx(home[1], abs=1e-6)
                assert v.home.alt_amsl_m == pytest.approx(home[2], abs=0.01)
            await asyncio.gather(flying(a, 8.0), flying(b, 12.0))
            await first(a.state_stream(), lambda s: s.armed and s.in_air)
            assert da.armed and db.armed

            # a: goto (AMSL = home + relative), yaw, gimbal, capture; b: return to launch
            lat, lon, _ = server.world.to_geodetic(25.0, 30.0)
            await asyncio.gather(a.goto(lat, lon, 8.0, 90.0), b.return_to_launch())
            await a.set_gimbal_pitch(-45.0)
            assert da.target == pytest.approx([25.0, 30.0, 8.0], abs=0.05)
            assert da.gimbal_pitch_deg == pytest.approx(-45.0)
            await first(a.position_stream(), lambda p: True)  # fresh telemetry after the command
            for _ in range(200):
                if math.dist(da.true_enu(), (25.0, 30.0, 8.0)) < 0.3 and abs(da.yaw_deg - 90) < 1:
                    break
                await asyncio.sleep(0.05)
            assert math.dist(da.true_enu(), (25.0, 30.0, 8.0)) < 0.3
            frame = await a.capture_frame()
            assert frame.image is None and frame.meta["camera"] == "none"
            assert "no MAVLink camera" in frame.meta["note"]
            assert (await a.capture_frame()).meta.get("note") is None  # said once, not per frame
            # the pose is the autopilot's (GPS) position in field ENU: truth within GPS error
            assert math.hypot(frame.pose.east_m - 25.0, frame.pose.north_m - 30.0) < 10.0
            assert frame.pose.pitch_deg == pytest.approx(-45.0, abs=0.5)
            assert frame.pose.yaw_deg == pytest.approx(90.0, abs=2.0)

            await a.land()
            await asyncio.gather(
                first(a.state_stream(), lambda s: not s.armed and not s.in_air),
                first(b.state_stream(), lambda s: not s.armed and not s.in_air),
            )
            assert da.on_ground and not da.armed and da.true_enu()[2] == 0.0
            assert math.hypot(db.pos[0] - db.home[0], db.pos[1] - db.home[1]) < 0.6
            assert not db.armed
        finally:
            await asyncio.gather(a.close(), b.close())

    with sim(n=2, speed=8.0) as (server, urls):
        asyncio.run(scenario(server, urls))


def test_no_autopilot_on_the_url_is_a_clear_error_naming_it():
    url = f"udpin://0.0.0.0:{free_udp_port()}"

    async def scenario() -> None:
        v = MavsdkVehicle("px4", url)
        with pytest.raises(VehicleError, match=f"px4: no autopilot heard on {url} within 0.5 s"):
            await v.connect(timeout_s=0.5)

    asyncio.run(scenario())


def test_a_serial_port_that_does_not_exist_is_a_clear_error():
    async def scenario() -> None:
        v = MavsdkVehicle("px4", "serial:///dev/ttyNOSUCH0:57600")
        with pytest.raises(
            VehicleError, match="px4: cannot open connection 'serial:///dev/ttyNOSUCH0"
        ):
            await v.connect(timeout_s=1.0)

    asyncio.run(scenario())


def test_a_command_before_connect_is_refused():
    async def scenario() -> None:
        with pytest.raises(VehicleError, match="not connected"):
            await MavsdkVehicle("px4", "udpin://0.0.0.0:14540").arm()

    asyncio.run(scenario())


def test_denied_arm_gives_a_clear_error_and_nothing_flies():
    async def scenario(server: MavlinkSimServer, urls: list[str]) -> None:
        server.endpoints[0].deny_command("arm")
        v = await ready_vehicle("scout", urls[0])
        try:
            with pytest.raises(CommandRejected) as err:
                await v.arm()
            text = str(err.value)
            assert text.startswith("scout: arm refused by the autopilot (COMMAND_DENIED)")
            assert "denied (fault injection)" in text  # the autopilot's own STATUSTEXT
            with pytest.raises(CommandRejected, match="takeoff"):
                await v.takeoff(10.0)
            await asyncio.sleep(0.5)
            drone = server.world.vehicles["d1"]
            assert not drone.armed and drone.on_ground and drone.true_enu()[2] == 0.0
            # a swallowed command (no ACK at all, retries included) is a timeout, not a refusal
            server.endpoints[0].allow_command("arm")
            server.endpoints[0].ignore_command("arm", times=1)
            with pytest.raises(CommandTimeout, match=r"scout: arm: no answer \(TIMEOUT\)"):
                await v.arm()
            await v.arm()  # the fault is spent: the next arm is answered
            await first(v.state_stream(), lambda s: s.armed)
        finally:
            await v.close()

    with sim() as (server, urls):
        asyncio.run(scenario(server, urls))


def test_link_loss_mid_route_holds_then_returns_and_lands_at_home():
    params = {"COM_DL_LOSS_T": 1, "COM_FAIL_ACT_T": 4.0, "NAV_DLL_ACT": 2}

    async def scenario(server: MavlinkSimServer, urls: list[str]) -> None:
        endpoint = server.endpoints[0]
        drone = endpoint.vehicle
        v = await ready_vehicle("scout", urls[0])
        try:
            await flying(v, 10.0)
            lat, lon, _ = server.world.to_geodetic(5.0, 120.0)
            await v.goto(lat, lon, 10.0, 0.0)
            await first(v.position_stream(), lambda p: drone.pos[1] > 20.0)
            endpoint.lose_link(4.0)
            with pytest.raises(CommandTimeout, match="scout: hold: no answer"):
                await v.hold()  # nobody answers while the link is down
            await first(v.state_stream(), lambda s: s.flight_mode == "RTL", timeout_s=20)
            await first(v.state_stream(), lambda s: not s.armed and not s.in_air, timeout_s=60)
            modes = [mode for _, mode in endpoint.mode_log]
            assert modes[-3:] == ["HOLD", "RTL", "HOLD"]  # holding, return, landed
            failsafe = endpoint.failsafe
            assert (failsafe.reason, failsafe.action, failsafe.done) == ("no GCS link", "RTL", True)
            t_rtl = endpoint.mode_log[-2][0]
            # held COM_FAIL_ACT_T sim seconds before returning, as PX4 does
            assert t_rtl - failsafe.started_sim_s == pytest.approx(4.0, abs=0.2)
            assert any("Failsafe: no GCS link, RTL" in t for t in endpoint.status_texts)
            assert drone.pos[1] < 120.0 - 50.0  # it turned back long before the goto's end
            assert math.hypot(drone.pos[0] - drone.home[0], drone.pos[1] - drone.home[1]) < 0.6
            assert not drone.armed and drone.on_ground
        finally:
            await v.close()

    with sim(params=params, speed=8.0) as (server, urls):
        asyncio.run(scenario(server, urls))


def test_battery_drop_to_critical_returns_as_px4_does():
    params = {"COM_FAIL_ACT_T": 1.0, "COM_LOW_BAT_ACT": 3}

    async def scenario(server: MavlinkSimServer, urls: list[str]) -> None:
        endpoint = server.endpoints[0]
        v = await ready_vehicle("capture", urls[0])
        try:
            await flying(v, 6.0)
            endpoint.battery_drop(6.0)
            low = await first(v.battery_stream(), lambda b: b.remaining_frac < 0.07)
            assert low.remaining_frac == pytest.approx(0.06, abs=0.01)
            await first(v.state_stream(), lambda s: s.flight_mode == "RTL", timeout_s=20)
            assert any("battery critical" in t for t in endpoint.status_texts)
        finally:
            await v.close()

    with sim(params=params) as (server, urls):
        asyncio.run(scenario(server, urls))


def test_gps_glitch_through_mavlink_is_rejected_by_the_position_filter():
    async def scenario(server: MavlinkSimServer, urls: list[str]) -> None:
        endpoint = server.endpoints[0]
        drone = endpoint.vehicle
        v = await ready_vehicle("scout", urls[0], clock=ScaledWallClock(4.0))
        kf = PositionFilter(gps_sigma_m=0.5, bias_sigma_m=0.75)
        worst_raw = worst_filtered = 0.0
        glitched = False
        stream = v.position_stream()
        try:
            async for fix in stream:
                e, n, _ = pymap3d.geodetic2enu(fix.lat_deg, fix.lon_deg, ORIGIN[2], *ORIGIN)
                kf.update_gps(fix.time_s, e, n)
                if kf.accepted == 20 and not glitched:
                    endpoint.gps_glitch(40.0, duration_s=3.0)  # 40 m east for 3 sim seconds
                    glitched = True
                    t_glitch = fix.time_s
                if glitched:
                    te, tn, _ = drone.true_enu()
                    fe, fn = kf.position(fix.time_s)
                    worst_raw = max(worst_raw, math.hypot(e - te, n - tn))
                    worst_filtered = max(worst_filtered, math.hypot(fe - te, fn - tn))
                    if fix.time_s - t_glitch > 5.0:  # sim seconds: the glitch and its aftermath
                        break
        finally:
            await stream.aclose()
            await v.close()
        assert worst_raw > 35.0  # the jump reached the client through MAVLink
        assert kf.rejected >= 3  # and the 5-sigma gate threw those fixes out
        # the filter never followed the jump. (Wall-clock run: how far the estimate drifts
        # meanwhile depends on the machine's load, so no tighter tolerance here; the
        # filter's accuracy is tested on the simulated clock in test_estimation.)
        assert worst_filtered < 0.5 * worst_raw

    with sim(speed=4.0, gps_sigma_m=0.5) as (server, urls):
        asyncio.run(scenario(server, urls))

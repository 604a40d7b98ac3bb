"""The sim autopilot as a plain MAVLink peer sees it: pymavlink's mavutil on loopback UDP."""

from __future__ import annotations

import math

import pytest
from pymavlink import mavutil

from sim_backend import mavlink_params
from sim_backend.mavlink_autopilot import (
    CAPABILITIES,
    PX4_MODES,
    MavlinkSimServer,
    free_udp_port,
    px4_custom_mode,
)
from sim_backend.world import World

M = mavutil.mavlink
ORIGIN = (-20.5400, -47.4010, 1000.0)


@pytest.fixture
def link():
    """A one-drone sim at 10x speed and a mavutil GCS listening where it sends."""
    world = World(*ORIGIN, seed=3)
    server = MavlinkSimServer(world, speed=10.0)
    port = free_udp_port()
    endpoint = server.add_vehicle(world.add_vehicle("d1"), sysid=7, port=port)
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    with server:
        recv(gcs, "HEARTBEAT")  # mavutil's udpin learns where to answer from the first datagram
        yield server, endpoint, gcs
    gcs.close()


def recv(gcs, kind: str, timeout: float = 5.0, pred=lambda m: True):
    """The next ``kind`` message satisfying ``pred`` (fails the test after ``timeout`` s)."""
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = gcs.recv_match(type=kind, blocking=True, timeout=0.5)
        if msg is not None and msg.get_srcSystem() == 7 and pred(msg):
            return msg
    raise AssertionError(f"no {kind} within {timeout} s")


def command(gcs, cmd: int, *params: float) -> int:
    p = list(params) + [0.0] * (7 - len(params))
    gcs.mav.command_long_send(7, 1, cmd, 0, *p)
    return recv(gcs, "COMMAND_ACK", pred=lambda m: m.command == cmd).result


def test_heartbeat_is_a_px4_quadrotor_and_shows_arming_and_climb(link):
    _, endpoint, gcs = link
    hb = recv(gcs, "HEARTBEAT")
    assert hb.type == M.MAV_TYPE_QUADROTOR
    assert hb.autopilot == M.MAV_AUTOPILOT_PX4
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert (hb.custom_mode >> 16) & 0xFF == 4 and (hb.custom_mode >> 24) & 0xFF == 3  # AUTO.LOITER
    home = recv(gcs, "GLOBAL_POSITION_INT")
    assert abs(home.lat * 1e-7 - ORIGIN[0]) < 1e-4 and abs(home.lon * 1e-7 - ORIGIN[1]) < 1e-4

    assert command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    recv(gcs, "HEARTBEAT", pred=lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
    assert command(gcs, M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_ACCEPTED
    # MIS_TAKEOFF_ALT is PX4's 2.5 m: the relative altitude climbs to it, GPS noise aside
    climbed = recv(gcs, "GLOBAL_POSITION_INT", timeout=10, pred=lambda m: m.relative_alt > 1500)
    assert climbed.relative_alt < 2500 + 6000  # 2.5 m plus a generous GPS error
    recv(gcs, "HEARTBEAT", timeout=10, pred=lambda m: m.custom_mode == px4_custom_mode("HOLD"))
    assert abs(endpoint.vehicle.true_enu()[2] - 2.5) < 0.25
    assert [mode for _, mode in endpoint.mode_log][:3] == ["HOLD", "TAKEOFF", "HOLD"]
    landed = recv(gcs, "EXTENDED_SYS_STATE", pred=lambda m: m.landed_state == 2)  # IN_AIR
    assert landed.vtol_state == M.MAV_VTOL_STATE_UNDEFINED


def test_takeoff_altitude_comes_from_the_parameter_as_on_px4(link):
    _, endpoint, gcs = link
    recv(gcs, "HEARTBEAT")
    gcs.mav.param_set_send(7, 1, b"MIS_TAKEOFF_ALT", 6.0, M.MAV_PARAM_TYPE_REAL32)
    echo = recv(gcs, "PARAM_VALUE", pred=lambda m: m.param_id == "MIS_TAKEOFF_ALT")
    assert echo.param_value == pytest.approx(6.0)
    # INT32 parameters travel byte-wise, as PX4 sends them
    wire = mavlink_params.encode(mavlink_params.INT32, 3)
    gcs.mav.param_set_send(7, 1, b"NAV_DLL_ACT", wire, M.MAV_PARAM_TYPE_INT32)
    echo = recv(gcs, "PARAM_VALUE", pred=lambda m: m.param_id == "NAV_DLL_ACT")
    assert mavlink_params.decode(echo.param_type, echo.param_value) == 3
    assert endpoint.params["NAV_DLL_ACT"] == 3

    assert command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert command(gcs, M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_ACCEPTED
    recv(gcs, "HEARTBEAT", timeout=15, pred=lambda m: m.custom_mode == px4_custom_mode("HOLD"))
    assert abs(endpoint.vehicle.true_enu()[2] - 6.0) < 0.25


def test_param_list_serves_every_parameter_once(link):
    _, _, gcs = link
    gcs.mav.param_request_list_send(7, 1)
    names = set()
    while len(names) < len(mavlink_params.PX4_PARAMS):
        msg = recv(gcs, "PARAM_VALUE")
        assert msg.param_count == len(mavlink_params.PX4_PARAMS)
        names.add(msg.param_id)
    assert {"MIS_TAKEOFF_ALT", "NAV_DLL_ACT", "COM_DL_LOSS_T", "EKF2_GPS_P_GATE"} <= names


def test_capabilities_intervals_and_unknown_commands(link):
    _, endpoint, gcs = link
    recv(gcs, "HEARTBEAT")
    gcs.mav.command_long_send(
        7, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0
    )
    version = recv(gcs, "AUTOPILOT_VERSION")
    ack = recv(gcs, "COMMAND_ACK", pred=lambda m: m.command == M.MAV_CMD_REQUEST_MESSAGE)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    for bit in (
        M.MAV_PROTOCOL_CAPABILITY_MAVLINK2,
        M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
        M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT,
        M.MAV_PROTOCOL_CAPABILITY_MISSION_INT,
    ):
        assert version.capabilities & bit
    assert version.capabilities == CAPABILITIES
    home = recv(gcs, "HOME_POSITION")  # streamed until the client has it
    assert home.altitude == pytest.approx(ORIGIN[2] * 1000, abs=1)
    # switch BATTERY_STATUS off, then on at 20 Hz
    assert command(gcs, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_BATTERY_STATUS, -1) == 0
    assert endpoint.intervals[M.MAVLINK_MSG_ID_BATTERY_STATUS] == 0.0
    assert command(gcs, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_BATTERY_STATUS, 50000) == 0
    assert endpoint.intervals[M.MAVLINK_MSG_ID_BATTERY_STATUS] == pytest.approx(0.05)
    assert command(gcs, M.MAV_CMD_DO_PARACHUTE, 1) == M.MAV_RESULT_UNSUPPORTED
    assert command(gcs, M.MAV_CMD_REQUEST_MESSAGE, 9999) == M.MAV_RESULT_UNSUPPORTED


def test_reposition_flies_to_the_amsl_point_with_yaw_in_radians(link):
    server, endpoint, gcs = link
    recv(gcs, "HEARTBEAT")
    command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    command(gcs, M.MAV_CMD_NAV_TAKEOFF)
    recv(gcs, "HEARTBEAT", timeout=10, pred=lambda m: m.custom_mode == px4_custom_mode("HOLD"))
    lat, lon, alt = server.world.to_geodetic(20.0, 30.0, 8.0)
    gcs.mav.command_int_send(
        7,
        1,
        M.MAV_FRAME_GLOBAL_INT,
        M.MAV_CMD_DO_REPOSITION,
        0,
        0,
        -1,
        1,
        0,
        math.radians(90),
        int(lat * 1e7),
        int(lon * 1e7),
        alt,
    )
    ack = recv(gcs, "COMMAND_ACK", pred=lambda m: m.command == M.MAV_CMD_DO_REPOSITION)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    assert endpoint.vehicle.target == pytest.approx([20.0, 30.0, 8.0], abs=0.01)
    recv(
        gcs,
        "LOCAL_POSITION_NED",
        timeout=20,
        pred=lambda m: math.hypot(m.x - 30.0, m.y - 20.0) < 0.5 and abs(m.z + 8.0) < 0.3,
    )
    att = recv(gcs, "ATTITUDE", timeout=10, pred=lambda m: abs(m.yaw - math.pi / 2) < 0.02)
    assert att.yaw == pytest.approx(math.pi / 2, abs=0.02)


def test_denied_arm_fault_answers_denied_and_says_why(link):
    _, endpoint, gcs = link
    recv(gcs, "HEARTBEAT")
    endpoint.deny_command("arm")
    gcs.mav.command_long_send(7, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    text = recv(gcs, "STATUSTEXT")  # the reason comes first, as PX4 sends it
    assert "denied" in text.text
    ack = recv(gcs, "COMMAND_ACK", pred=lambda m: m.command == M.MAV_CMD_COMPONENT_ARM_DISARM)
    assert ack.result == M.MAV_RESULT_DENIED
    assert not endpoint.vehicle.armed
    endpoint.allow_command("arm")
    assert command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED


def test_mode_change_to_mission_and_offboard_is_denied_not_ignored(link):
    _, _, gcs = link
    recv(gcs, "HEARTBEAT")
    main, sub = PX4_MODES["MISSION"]
    assert command(gcs, M.MAV_CMD_DO_SET_MODE, 1, main, sub) == M.MAV_RESULT_DENIED
    main, sub = PX4_MODES["OFFBOARD"]
    assert command(gcs, M.MAV_CMD_DO_SET_MODE, 1, main, sub) == M.MAV_RESULT_DENIED
    main, sub = PX4_MODES["HOLD"]
    assert command(gcs, M.MAV_CMD_DO_SET_MODE, 1, main, sub) == M.MAV_RESULT_ACCEPTED


def test_link_loss_silences_the_endpoint_then_it_comes_back(link):
    import time

    _, endpoint, gcs = link
    recv(gcs, "HEARTBEAT")
    endpoint.lose_link(1.5)
    time.sleep(0.2)  # let datagrams already in flight drain
    while gcs.recv_match(blocking=False) is not None:
        pass
    silent_until = time.monotonic() + 1.0
    while time.monotonic() < silent_until:
        assert gcs.recv_match(blocking=True, timeout=0.1) is None
    recv(gcs, "HEARTBEAT", timeout=3)


def test_sim_serve_prints_where_mavsdk_connects_and_refuses_bad_flags(capsys):
    from aqr_field.cli import main

    port = free_udp_port()
    assert main(["sim", "serve", "--port", str(port), "--count", "2", "--duration", "0.3"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert f"connect MAVSDK with udpin://0.0.0.0:{port}" in out[0]
    assert "sysid 2" in out[1] and f"udpin://0.0.0.0:{port + 1}" in out[1]
    with pytest.raises(SystemExit) as exit_:
        main(["sim", "serve", "--sysid", "300"])
    assert exit_.value.code == 2
    assert "--sysid: must be 1-254, got 300" in capsys.readouterr().err
    assert main(["sim", "serve", "--deny", "launch"]) == 2
    assert "--deny: unknown command 'launch'" in capsys.readouterr().err


def _velocity_setpoint(gcs, north: float, east: float) -> None:
    mask = (M.POSITION_TARGET_TYPEMASK_X_IGNORE | M.POSITION_TARGET_TYPEMASK_Y_IGNORE
            | M.POSITION_TARGET_TYPEMASK_Z_IGNORE | M.POSITION_TARGET_TYPEMASK_AX_IGNORE
            | M.POSITION_TARGET_TYPEMASK_AY_IGNORE | M.POSITION_TARGET_TYPEMASK_AZ_IGNORE
            | M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
    gcs.mav.set_position_target_local_ned_send(0, 7, 1, M.MAV_FRAME_LOCAL_NED, mask,
                                               0, 0, 0, north, east, 0.0, 0, 0, 0, 0.0, 0)


def test_offboard_velocity_needs_a_setpoint_stream_flies_it_and_sinks_when_it_stops(link):
    import time

    server, endpoint, gcs = link
    world, drone = server.world, endpoint.vehicle
    endpoint.set_param("MIS_TAKEOFF_ALT", 15.0)  # room to sink
    main, sub = PX4_MODES["OFFBOARD"]
    assert command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert command(gcs, M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_ACCEPTED
    recv(gcs, "HEARTBEAT", timeout=25, pred=lambda m: m.custom_mode == px4_custom_mode("HOLD"))
    # PX4 refuses OFFBOARD until setpoints stream
    assert command(gcs, M.MAV_CMD_DO_SET_MODE, 1, main, sub) == M.MAV_RESULT_DENIED
    _velocity_setpoint(gcs, 2.0, 0.0)
    assert command(gcs, M.MAV_CMD_DO_SET_MODE, 1, main, sub) == M.MAV_RESULT_ACCEPTED
    start = drone.true_enu()
    deadline = time.monotonic() + 3.0  # 30 sim seconds at 10x
    while time.monotonic() < deadline and drone.true_enu()[1] - start[1] < 20.0:
        _velocity_setpoint(gcs, 2.0, 0.0)  # 2 m/s north, streamed as MAVSDK does (20 Hz)
        time.sleep(0.05)
    recv(gcs, "HEARTBEAT", pred=lambda m: m.custom_mode == px4_custom_mode("OFFBOARD"))
    moved = [a - b for a, b in zip(drone.true_enu(), start, strict=True)]
    assert moved[1] >= 20.0 and abs(moved[0]) < 1.0 and abs(moved[2]) < 0.3
    assert drone.vel[1] == pytest.approx(2.0, abs=0.3)
    # the stream stops: after COM_OF_LOSS_T (1 wall second) PX4's default offboard-loss
    # mode (COM_OBL_RC_ACT 0): Position mode, which with no RC sinks, as PX4 SITL did
    recv(gcs, "HEARTBEAT", timeout=5, pred=lambda m: m.custom_mode == px4_custom_mode("POSCTL"))
    assert "Offboard loss: Position mode" in endpoint.status_texts
    t0, z0 = world.clock.now(), drone.true_enu()[2]
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and world.clock.now() - t0 < 10.0:
        time.sleep(0.05)
    t1, z1 = world.clock.now(), drone.true_enu()[2]
    # 0.6 m/s (POSCTL_SINK_M_S) once the vertical speed has settled, within a 0.5 s lag
    assert z0 - z1 == pytest.approx(0.6 * (t1 - t0), abs=0.6 * 0.5 + 0.1)
    assert z0 - z1 > 4.0


def _offboard_flight(gcs, params_endpoint, **params):
    """Armed, climbed to MIS_TAKEOFF_ALT (2.5 m) and flying OFFBOARD velocity setpoints."""
    for name, value in params.items():
        params_endpoint.set_param(name, value)
    main, sub = PX4_MODES["OFFBOARD"]
    assert command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert command(gcs, M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_ACCEPTED
    recv(gcs, "HEARTBEAT", timeout=15, pred=lambda m: m.custom_mode == px4_custom_mode("HOLD"))
    _velocity_setpoint(gcs, 0.0, 0.0)
    assert command(gcs, M.MAV_CMD_DO_SET_MODE, 1, main, sub) == M.MAV_RESULT_ACCEPTED


def test_offboard_loss_holds_at_altitude_with_com_obl_rc_act_hold(link):
    import time

    server, endpoint, gcs = link
    drone = endpoint.vehicle
    _offboard_flight(gcs, endpoint, COM_OBL_RC_ACT=5)
    z0 = drone.true_enu()[2]
    recv(gcs, "HEARTBEAT", timeout=5, pred=lambda m: m.custom_mode == px4_custom_mode("HOLD"))
    assert "Offboard loss: holding" in endpoint.status_texts
    t0 = server.world.clock.now()
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and server.world.clock.now() - t0 < 10.0:
        time.sleep(0.05)
    assert server.world.clock.now() - t0 >= 10.0
    assert abs(drone.true_enu()[2] - z0) < 0.3


def test_after_a_failsafe_landing_px4_shows_offboard_again_and_will_not_arm_in_it(link):
    """PX4's user intention: the client chose OFFBOARD; the link-loss return landed and
    disarmed the vehicle; the heartbeat then reports OFFBOARD again, on the ground."""
    _, endpoint, gcs = link
    drone = endpoint.vehicle
    gcs.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    _offboard_flight(gcs, endpoint, COM_OBL_RC_ACT=5, NAV_DLL_ACT=2, COM_DL_LOSS_T=2,
                     COM_FAIL_ACT_T=0.0)
    # no heartbeat and no setpoint since: offboard loss (hold), then the link-loss return
    recv(gcs, "HEARTBEAT", timeout=10, pred=lambda m: m.custom_mode == px4_custom_mode("RTL"))
    down = recv(gcs, "HEARTBEAT", timeout=30,
                pred=lambda m: not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
    assert down.custom_mode == px4_custom_mode("OFFBOARD")
    assert drone.on_ground and not drone.armed
    modes = [mode for _, mode in endpoint.mode_log]
    assert modes[-2:] == ["RTL", "OFFBOARD"] and "OFFBOARD" in modes[:-2]
    # without a setpoint stream PX4 refuses to arm in OFFBOARD
    assert command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_DENIED


def test_offboard_position_setpoints_with_feed_forward_are_flown_in_the_local_frame(link):
    import time

    _, endpoint, gcs = link
    drone = endpoint.vehicle
    main, sub = PX4_MODES["OFFBOARD"]
    assert command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert command(gcs, M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_ACCEPTED
    recv(gcs, "HEARTBEAT", timeout=15, pred=lambda m: m.custom_mode == px4_custom_mode("HOLD"))
    # a position (NED from home, as LOCAL_POSITION_NED reports) with velocity and
    # acceleration fed forward, as MAVSDK's set_position_velocity_acceleration_ned sends
    mask = M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE

    def trajectory_setpoint(north: float, east: float, down: float) -> None:
        gcs.mav.set_position_target_local_ned_send(0, 7, 1, M.MAV_FRAME_LOCAL_NED, mask,
                                                   north, east, down, 0.0, 0.0, 0.0,
                                                   0.0, 0.0, 0.0, 0.0, 0)

    trajectory_setpoint(-6.0, 12.0, -4.0)
    assert command(gcs, M.MAV_CMD_DO_SET_MODE, 1, main, sub) == M.MAV_RESULT_ACCEPTED
    h = drone.home
    target = (h[0] + 12.0, h[1] - 6.0, h[2] + 4.0)
    deadline = time.monotonic() + 4.0  # 40 sim seconds at 10x
    while time.monotonic() < deadline and math.dist(drone.true_enu(), target) > 0.2:
        trajectory_setpoint(-6.0, 12.0, -4.0)
        time.sleep(0.05)
    assert drone.mode == "OFFBOARD"
    assert math.dist(drone.true_enu(), target) < 0.3  # held there, not flown past
    # the frame is the one LOCAL_POSITION_NED reports in (older reports are still queued)
    recv(gcs, "LOCAL_POSITION_NED", pred=lambda m: math.dist((m.x, m.y, m.z), (-6, 12, -4)) < 0.5)

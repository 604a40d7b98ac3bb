"""The sim autopilot against bad input: NaN/inf parameters, garbage, out-of-range setpoints
and parameters, a takeoff altitude, a reposition 111 km away; loopback only, bounded."""

from __future__ import annotations

import itertools
import math

import pytest
from pymavlink import mavutil
from test_mavlink_autopilot import command, link, recv  # noqa: F401 - link is a fixture

from sim_backend.mavlink_autopilot import PX4_MODES, MavlinkSimServer, px4_custom_mode
from sim_backend.world import World

M = mavutil.mavlink
BAD = (math.nan, math.inf, -math.inf)


def _still_answers(server, endpoint, gcs) -> None:
    """Heartbeats keep coming and a parameter read is answered: the autopilot lives."""
    recv(gcs, "HEARTBEAT", timeout=5)
    gcs.mav.param_request_read_send(7, 1, b"MIS_TAKEOFF_ALT", -1)
    recv(gcs, "PARAM_VALUE", pred=lambda m: m.param_id == "MIS_TAKEOFF_ALT")
    assert server.error is None


@pytest.mark.parametrize("bad", BAD, ids=["nan", "inf", "-inf"])
def test_a_non_finite_parameter_is_answered_never_fatal(link, bad):  # noqa: F811
    server, endpoint, gcs = link
    recv(gcs, "HEARTBEAT")
    assert command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, bad) == M.MAV_RESULT_ACCEPTED
    assert command(gcs, M.MAV_CMD_DO_SET_MODE, 1, bad, 0) in (
        M.MAV_RESULT_DENIED,
        M.MAV_RESULT_UNSUPPORTED,
    )
    assert command(gcs, M.MAV_CMD_SET_MESSAGE_INTERVAL, bad, 1e5) == M.MAV_RESULT_UNSUPPORTED
    assert command(gcs, M.MAV_CMD_REQUEST_MESSAGE, bad) == M.MAV_RESULT_UNSUPPORTED
    _still_answers(server, endpoint, gcs)


HANDLED = (
    M.MAV_CMD_COMPONENT_ARM_DISARM,
    M.MAV_CMD_NAV_TAKEOFF,
    M.MAV_CMD_NAV_LAND,
    M.MAV_CMD_NAV_RETURN_TO_LAUNCH,
    M.MAV_CMD_DO_SET_MODE,
    M.MAV_CMD_DO_REPOSITION,
    M.MAV_CMD_DO_CHANGE_SPEED,
    M.MAV_CMD_DO_MOUNT_CONTROL,
    M.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW,
    M.MAV_CMD_SET_MESSAGE_INTERVAL,
    M.MAV_CMD_REQUEST_MESSAGE,
)


def test_fuzz_garbage_and_non_finite_fields_in_every_handled_command(link):  # noqa: F811
    server, endpoint, gcs = link
    recv(gcs, "HEARTBEAT")
    for n in (1, 7, 64, 280):  # garbage datagrams, one with a MAVLink 2 start byte
        gcs.write(bytes([0xFD]) + bytes((i * 37) % 256 for i in range(n)))
    for cmd, slot, bad in itertools.product(HANDLED, range(7), BAD):
        p = [1.0, 0.0, 0.0, 0.0, -20.54, -47.40, 1010.0]
        p[slot] = bad
        gcs.mav.command_long_send(7, 1, cmd, 0, *p)
        x = 0 if slot != 4 else 2**31 - 1
        gcs.mav.command_int_send(7, 1, M.MAV_FRAME_GLOBAL_INT, cmd, 0, 0, *p[:4], x, 0, p[6])
    for bad in BAD:
        gcs.mav.param_set_send(7, 1, b"MPC_XY_CRUISE", bad, M.MAV_PARAM_TYPE_REAL32)
        gcs.mav.gimbal_manager_set_pitchyaw_send(7, 1, 0, 0, bad, bad, bad, bad)
        gcs.mav.gimbal_manager_set_attitude_send(7, 1, 0, 0, [bad, 0, 0, 0], bad, bad, bad)
    _still_answers(server, endpoint, gcs)
    assert math.isfinite(endpoint.params["MPC_XY_CRUISE"])
    assert all(math.isfinite(c) for c in endpoint.vehicle.target)


def test_a_reposition_px4_would_deny_is_denied(link):  # noqa: F811
    server, endpoint, gcs = link
    recv(gcs, "HEARTBEAT")
    command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    command(gcs, M.MAV_CMD_NAV_TAKEOFF)
    recv(gcs, "HEARTBEAT", timeout=10, pred=lambda m: m.custom_mode == px4_custom_mode("HOLD"))
    before = list(endpoint.vehicle.target)
    for lat, lon, alt in ((95.0, -47.40, 1010.0), (-20.54, 200.0, 1010.0), (-20.54, -47.40, 1e9)):
        assert command(gcs, M.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan, lat, lon, alt) == (
            M.MAV_RESULT_DENIED
        )
    assert endpoint.vehicle.target == before


def test_a_reposition_111_km_away_keeps_its_height_above_the_ground(link):  # noqa: F811
    server, endpoint, gcs = link
    recv(gcs, "HEARTBEAT")
    command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    command(gcs, M.MAV_CMD_NAV_TAKEOFF)
    recv(gcs, "HEARTBEAT", timeout=10, pred=lambda m: m.custom_mode == px4_custom_mode("HOLD"))
    lat0, lon0, ground = server.world.origin
    # 10 m above home, one degree (111 km) north: the flat tangent plane is 960 m up there
    gcs.mav.command_int_send(7, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_DO_REPOSITION,
                             0, 0, -1, 1, 0, math.nan, int((lat0 + 1) * 1e7), int(lon0 * 1e7),
                             10.0)
    ack = recv(gcs, "COMMAND_ACK", pred=lambda m: m.command == M.MAV_CMD_DO_REPOSITION)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    e, n, up = endpoint.vehicle.target
    assert up == pytest.approx(10.0, abs=0.01) and n == pytest.approx(110_717, abs=50)
    lat, lon, alt = server.world.to_geodetic(e, n, up)  # and back: the same point
    assert (lat, lon, alt) == pytest.approx((lat0 + 1, lon0, ground + 10.0), abs=1e-6)


def test_parameters_outside_px4s_range_are_refused(link):  # noqa: F811
    _, endpoint, gcs = link
    recv(gcs, "HEARTBEAT")
    for name, value in (("MIS_TAKEOFF_ALT", 10000.0), ("COM_FAIL_ACT_T", -100.0)):
        before = endpoint.params[name]
        gcs.mav.param_set_send(7, 1, name.encode(), value, M.MAV_PARAM_TYPE_REAL32)
        echo = recv(gcs, "PARAM_VALUE", pred=lambda m, n=name: m.param_id == n)
        assert echo.param_value == pytest.approx(before) and endpoint.params[name] == before


def test_takeoff_honours_param_7(link):  # noqa: F811
    server, endpoint, gcs = link
    recv(gcs, "HEARTBEAT")
    ground = server.world.origin[2]
    assert command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    nan = math.nan
    result = command(gcs, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan, ground + 7.0)
    assert result == M.MAV_RESULT_ACCEPTED
    recv(gcs, "HEARTBEAT", timeout=15, pred=lambda m: m.custom_mode == px4_custom_mode("HOLD"))
    assert endpoint.vehicle.true_enu()[2] == pytest.approx(7.0, abs=0.25)  # not 2.5 m
    main, sub = PX4_MODES["HOLD"]
    assert command(gcs, M.MAV_CMD_DO_SET_MODE, 1, main, sub) == M.MAV_RESULT_ACCEPTED


def test_the_autopilot_listens_on_loopback_unless_told(capsys):
    world = World(-20.54, -47.401, 1000.0)
    server = MavlinkSimServer(world)
    shut = server.add_vehicle(world.add_vehicle("a"), sysid=1, port=14999)
    opened = server.add_vehicle(world.add_vehicle("b"), sysid=2, port=14998, bind="0.0.0.0")
    assert shut.sock.getsockname()[0] == "127.0.0.1"
    assert opened.sock.getsockname()[0] == "0.0.0.0"
    server.stop()
    from aqr_field.cli import main

    with pytest.raises(SystemExit) as exit_:
        main(["sim", "serve", "--param", "MIS_TAKEOFF_ALT=10000", "--duration", "0"])
    assert exit_.value.code == 2
    assert "MIS_TAKEOFF_ALT: 10000 is outside 0..80" in capsys.readouterr().err
    assert main(["sim", "serve", "--bind", "192.0.2.1", "--duration", "0"]) == 2
    assert "--bind 192.0.2.1: cannot listen there" in capsys.readouterr().err

"""The kinematic sim behind a MAVLink endpoint that MAVSDK (or QGC, MAVProxy) takes for PX4.

One ``MavlinkSimServer`` steps one ``World`` in a background thread, at wall-clock
speed times ``speed``, and serves one ``AutopilotEndpoint`` per simulated drone.
Each endpoint is a UDP socket that sends to the client's port (``udpout``, as PX4
SITL sends to 14540), so the client connects with ``udpin://0.0.0.0:PORT``.

What an endpoint speaks (MAVLink 2, system ``sysid``, component 1):

- HEARTBEAT 1 Hz: MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, SAFETY_ARMED bit, PX4
  custom mode (main mode in byte 2, sub mode in byte 3).
- Streams: SYS_STATUS (sensor and pre-arm bits), GLOBAL_POSITION_INT, GPS_RAW_INT,
  ATTITUDE, LOCAL_POSITION_NED, EXTENDED_SYS_STATE, BATTERY_STATUS,
  GIMBAL_DEVICE_ATTITUDE_STATUS; rates set by SET_MESSAGE_INTERVAL.
- On request: AUTOPILOT_VERSION, HOME_POSITION, gimbal manager/device information,
  any streamed message (REQUEST_MESSAGE).
- Commands (COMMAND_LONG and COMMAND_INT, each answered by COMMAND_ACK): arm/disarm,
  NAV_TAKEOFF (param 7's altitude, else MIS_TAKEOFF_ALT, as PX4), NAV_LAND,
  NAV_RETURN_TO_LAUNCH, DO_SET_MODE, DO_REPOSITION (AMSL altitude, yaw in radians),
  DO_CHANGE_SPEED, DO_MOUNT_CONTROL and the gimbal-manager commands; anything else is
  MAV_RESULT_UNSUPPORTED. A NaN or infinite parameter where a number is meant, a
  reposition outside +-90 / +-180 deg or 10 km above or below home, is DENIED;
  garbage and unusable messages are dropped and counted, never fatal.
- Missions (MAVLink mission protocol, MISSION_INT): upload (MISSION_COUNT ->
  MISSION_REQUEST_INT per item -> MISSION_ITEM_INT -> MISSION_ACK, items PX4 would
  refuse refused), MISSION_CLEAR_ALL, MISSION_SET_CURRENT, download; DO_SET_MODE
  AUTO.MISSION (or MISSION_START) flies NAV_TAKEOFF, NAV_WAYPOINT, NAV_LOITER_TIME,
  NAV_DELAY, DO_CHANGE_SPEED, NAV_RETURN_TO_LAUNCH and NAV_LAND items, reporting MISSION_CURRENT
  and MISSION_ITEM_REACHED; any other flight command or a failsafe leaves the mission.
  Armed on the ground in AUTO.MISSION (PX4 shows it again after a failsafe landing ended
  a mission flight), it takes off into the stored mission, as PX4's navigator does.
  A waypoint with hold time 0 is flown through as PX4 does: switched to the next leg at
  its acceptance radius (param 2, else 2 m), at most sqrt(MPC_XY_TRAJ_P * MPC_ACC_HOR *
  r * tan(alpha / 2)) through it (alpha between the legs); a hold stops and holds it.
- Offboard (PX4's OFFBOARD mode): SET_POSITION_TARGET_LOCAL_NED velocity setpoints
  (NED, yaw), or position setpoints (NED from home, as LOCAL_POSITION_NED) with
  velocity and acceleration fed forward; DO_SET_MODE OFFBOARD is accepted only while
  they stream and the drone flies; setpoints silent for COM_OF_LOSS_T wall seconds: the
  mode COM_OBL_RC_ACT names (PX4's default 0, Position mode, sinks at
  ``POSCTL_SINK_M_S`` without an RC, as PX4 SITL did; 3 return and 4 land after
  COM_FAIL_ACT_T in hold; 5 hold). PX4's user-intended mode comes back when a failsafe's
  landing disarms: an offboard flight ended by a failsafe reports OFFBOARD on the ground.
- Geofence (the mission protocol's fence type, as MAVSDK's geofence plugin uploads it):
  inclusion polygons (NAV_FENCE_POLYGON_VERTEX_INCLUSION); leaving every one of them,
  or the cylinder around home (GF_MAX_HOR_DIST, GF_MAX_VER_DIST), is a breach, acted
  on by GF_ACTION as PX4 does. ``fail_mission_storage`` refuses uploads as a PX4 whose
  dataman never answers does.
- Parameters: PARAM_REQUEST_LIST / READ / SET (``mavlink_params``), PX4's ranges held.
- PX4's failsafes: link loss (NAV_DLL_ACT after COM_DL_LOSS_T without a GCS
  heartbeat), low battery (COM_LOW_BAT_ACT), geofence (GF_ACTION), each after
  holding COM_FAIL_ACT_T seconds, as PX4 does.

GLOBAL_POSITION_INT carries the drone's GPS receiver fix horizontally (noise, bias,
glitches): the sim has no onboard EKF, so the client's own filter sees what the
receiver sees; its heights are the baro-aided estimate (true height), as PX4 reports.
Stream rates are sim-time rates (as under PX4 SITL's speed factor), capped at 50 Hz
of wall time; the heartbeat and the link-loss timer run on wall-clock time (MAVSDK
times them so at any sim speed); flight and failsafe delays run on sim time.
"""

from __future__ import annotations

import math
import queue
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import shapely
from pymavlink.dialects.v20 import common as mavlink2

from sim_backend import mavlink_params
from sim_backend.multirotor import CommandDenied, Multirotor, OffboardSetpoint
from sim_backend.world import World

M = mavlink2

# PX4 custom modes: (main mode, sub mode); see PX4's px4_custom_mode.h
PX4_MODES: dict[str, tuple[int, int]] = {
    "HOLD": (4, 3),
    "TAKEOFF": (4, 2),
    "MISSION": (4, 4),
    "RTL": (4, 5),
    "LAND": (4, 6),
    "POSCTL": (3, 0),
    "OFFBOARD": (6, 0),
}
MODE_BY_CUSTOM = {v: k for k, v in PX4_MODES.items()}

COMMAND_NAMES = {
    "arm": M.MAV_CMD_COMPONENT_ARM_DISARM,
    "takeoff": M.MAV_CMD_NAV_TAKEOFF,
    "land": M.MAV_CMD_NAV_LAND,
    "rtl": M.MAV_CMD_NAV_RETURN_TO_LAUNCH,
    "set-mode": M.MAV_CMD_DO_SET_MODE,
    "goto": M.MAV_CMD_DO_REPOSITION,
    "speed": M.MAV_CMD_DO_CHANGE_SPEED,
    "gimbal": M.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW,
}

SENSORS = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | M.MAV_SYS_STATUS_SENSOR_3D_MAG
    | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_GPS
    | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | M.MAV_SYS_STATUS_AHRS
    | M.MAV_SYS_STATUS_SENSOR_BATTERY
    | M.MAV_SYS_STATUS_PREARM_CHECK
)

CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
)
PX4_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # v1.15.0, FIRMWARE_VERSION_TYPE_OFFICIAL

# datagrams read per server tick: MAVSDK sends tens a second (setpoints, heartbeats,
# mission items one at a time); a 2,000-a-second COMMAND_LONG flood read unbounded held
# the thread in receive() for its whole 10 s (no heartbeat, no physics step)
MAX_DATAGRAMS_PER_TICK = 32

# default stream intervals, sim seconds (the heartbeat's is wall seconds: MAVSDK times it)
DEFAULT_INTERVALS_S: dict[int, float] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.1,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 0.2,
    M.MAVLINK_MSG_ID_ATTITUDE: 0.1,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.1,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.5,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 1.0,
    M.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS: 0.2,
    M.MAVLINK_MSG_ID_GIMBAL_MANAGER_STATUS: 1.0,
}

MIN_WALL_INTERVAL_S = 0.02  # streams run at sim rate x speed, but at most 50 Hz of wall time
GIMBAL_DEVICE_ID = 1  # a non-MAVLink gimbal driven by the autopilot's gimbal manager
SWALLOW_RETRIES_S = 2.0  # MAVSDK retries an unanswered command for 3 x 0.5 s
MAGIC_FORCE = 21196  # COMPONENT_ARM_DISARM param2 that forces arm/disarm
MAX_ALT_FROM_HOME_M = 10_000.0  # a setpoint further above or below home is denied
# PX4 SITL in Position mode after an offboard loss, no RC: 15 -> 7.4 m in 12 s
POSCTL_SINK_M_S = 0.6
# COM_OBL_RC_ACT -> what the offboard loss does (Position, Altitude and Stabilized with no
# pilot: the sink PX4 SITL showed; Terminate and Disarm are not modelled: hold)
OFFBOARD_LOSS_ACTIONS = {0: "POSCTL", 1: "POSCTL", 2: "POSCTL", 3: "RTL", 4: "LAND"}


MISSION_MESSAGES = (
    "MISSION_COUNT",
    "MISSION_ITEM_INT",
    "MISSION_CLEAR_ALL",
    "MISSION_SET_CURRENT",
    "MISSION_REQUEST_LIST",
    "MISSION_REQUEST_INT",
    "MISSION_ACK",
)
LEAVES_MISSION = (
    M.MAV_CMD_NAV_TAKEOFF,
    M.MAV_CMD_NAV_LAND,
    M.MAV_CMD_NAV_RETURN_TO_LAUNCH,
    M.MAV_CMD_DO_REPOSITION,
)
RELATIVE_FRAMES = (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
GLOBAL_FRAMES = (*RELATIVE_FRAMES, M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT)
# a waypoint without its own acceptance radius: PX4 SITL's multicopter turned its
# fly-through waypoints about 2 m out (1.7 m/s through a right angle, 1.0-1.4 m inside)
MISSION_ACCEPT_RADIUS_M = 2.0
MISSION_ALT_RADIUS_M = 0.8  # NAV_MC_ALT_RAD
RETURNING_ITEMS = (M.MAV_CMD_NAV_RETURN_TO_LAUNCH, M.MAV_CMD_NAV_LAND)
# items flown to a point and held there param 1 s (0: a fly-through waypoint); MAVSDK
# uploads a waypoint's loiter time as a NAV_DELAY after it (held where the vehicle is)
HOLDING_ITEMS = (M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_TIME, M.MAV_CMD_NAV_DELAY)


def _accept_radius(item) -> float:
    """A NAV_WAYPOINT's acceptance radius (param 2), PX4's default where it has none."""
    given = item.param2 if item.command == M.MAV_CMD_NAV_WAYPOINT else math.nan
    return given if math.isfinite(given) and given > 0 else MISSION_ACCEPT_RADIUS_M


def _mission_item_problem(item) -> int | None:
    """The MAV_MISSION_RESULT refusing an uploaded item PX4 would refuse, or None."""
    if item.frame in GLOBAL_FRAMES and item.command in (
        M.MAV_CMD_NAV_WAYPOINT,
        M.MAV_CMD_NAV_TAKEOFF,
        M.MAV_CMD_NAV_LAND,
    ):
        if item.command == M.MAV_CMD_NAV_WAYPOINT and not -90e7 <= item.x <= 90e7:
            return M.MAV_MISSION_INVALID_PARAM5_X
        if item.command == M.MAV_CMD_NAV_WAYPOINT and not -180e7 <= item.y <= 180e7:
            return M.MAV_MISSION_INVALID_PARAM6_Y
        if not (math.isfinite(item.z) and abs(item.z) <= MAX_ALT_FROM_HOME_M):
            return M.MAV_MISSION_INVALID_PARAM7
    return None


@dataclass
class MissionStore:
    """The MAVLink mission protocol's state: uploaded items per mission type (0 mission,
    1 geofence, 2 rally), an upload under way, and the mission item being flown."""

    items: dict[int, list] = field(default_factory=lambda: {0: [], 1: [], 2: []})
    upload: tuple[int, int, list] | None = None  # (mission type, count, items so far)
    current: int = 0
    active: bool = False  # flying the mission (PX4 AUTO.MISSION)
    started: int = -1  # the item whose action has been commanded
    arrived_s: float | None = None  # sim time the current waypoint's radius was reached
    next_current_wall: float = 0.0
    takeoff_first: bool = False  # armed on the ground in AUTO.MISSION: PX4 climbs, then flies it


def _whole(value: float) -> int:
    """A command's float parameter used as a number (id, mode, flag); -1 when not finite."""
    return int(value) if math.isfinite(value) else -1


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port nobody on ``host`` is bound to right now (for a client to ``udpin`` on)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind((host, 0))
        return probe.getsockname()[1]


def px4_custom_mode(mode: str) -> int:
    main, sub = PX4_MODES[mode]
    return (main << 16) | (sub << 24)


@dataclass
class _Failsafe:
    """A pending PX4 failsafe: hold now, ``action`` once ``due_sim_s`` passes."""

    reason: str
    action: str  # "HOLD", "RTL" or "LAND"
    started_sim_s: float
    due_sim_s: float
    done: bool = False


@dataclass
class Faults:
    """Fault switches of one endpoint; set them through ``AutopilotEndpoint`` methods."""

    link_down_until_wall: float = 0.0
    # command -> how many more to refuse / swallow (None = until allowed again)
    denied: dict[int, int | None] = field(default_factory=dict)
    ignored: dict[int, int | None] = field(default_factory=dict)
    # a swallowed command's retries (MAVSDK resends for 1.5 s) are swallowed with it
    swallowing_until_wall: dict[int, float] = field(default_factory=dict)
    # the mission store cannot write (PX4 whose dataman never answers): uploads refused
    mission_storage_failed: bool = False

    @staticmethod
    def spend(table: dict[int, int | None], cmd: int) -> bool:
        """Whether ``cmd`` is in ``table``; counts one use of a limited entry."""
        if cmd not in table:
            return False
        left = table[cmd]
        if left is not None:
            if left <= 1:
                del table[cmd]
            else:
                table[cmd] = left - 1
        return True


class AutopilotEndpoint:
    """One simulated drone as a MAVLink autopilot on UDP.

    ``home_below_m``: how far the reported home (and so every relative altitude) sits
    below the resting drone, as PX4 SITL's did (0.3-0.6 m); 0 by default.

    Parameters
    ----------
    server : MavlinkSimServer
        The server whose thread steps the world and drives this endpoint.
    vehicle : Multirotor
        The drone in ``server.world`` this endpoint flies.
    sysid : int
        MAVLink system ID (1-254).
    port : int
        UDP port the client listens on (``udpin://0.0.0.0:PORT``); we send to it.
    host : str
        Address of the client.
    gimbal : bool
        Whether the drone carries a pitchable gimbal (MAVLink gimbal protocol v2).
    params : dict, optional
        PX4 parameter overrides, e.g. ``{"COM_DL_LOSS_T": 2}``.
    """

    home_below_m = 0.0

    def __init__(
        self,
        server: MavlinkSimServer,
        vehicle: Multirotor,
        sysid: int,
        port: int,
        host: str = "127.0.0.1",
        gimbal: bool = True,
        params: dict[str, float] | None = None,
        bind: str = "127.0.0.1",
    ):
        if not 1 <= sysid <= 254:
            raise ValueError(f"sysid must be 1-254, got {sysid}")
        self.server = server
        self.world = server.world
        self.vehicle = vehicle
        self.sysid = sysid
        self.target = (host, int(port))
        self.gimbal = gimbal
        self.mav_type = M.MAV_TYPE_QUADROTOR  # the heartbeat's vehicle type
        self.autopilot = M.MAV_AUTOPILOT_PX4  # the heartbeat's autopilot (a fault hook: not PX4)
        self.params = mavlink_params.ParamStore({"MAV_SYS_ID": sysid, **(params or {})})
        self.faults = Faults()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((bind, 0))  # loopback unless opened on purpose (sim serve --bind)
        self.sock.setblocking(False)
        self.mav = M.MAVLink(self, srcSystem=sysid, srcComponent=M.MAV_COMP_ID_AUTOPILOT1)
        self.mav.robust_parsing = True
        self.intervals = dict(DEFAULT_INTERVALS_S)
        self.next_due: dict[int, float] = {}
        self.last_gcs_heartbeat_wall: float | None = None
        self.link_lost = False
        self.failsafe: _Failsafe | None = None
        self.battery_level_acted = 0  # 0 none, 1 critical, 2 emergency
        self.fence_breached = False
        self.status_texts: list[str] = []
        self.sent_counts: dict[str, int] = {}
        self.mode_log: list[tuple[float, str]] = []  # (sim s, mode) at every mode change
        self.bad_messages = 0  # datagrams or messages refused as unusable
        self.mission = MissionStore()
        self.fence_polygons: list[shapely.Polygon] = []  # uploaded inclusion fences, sim ENU
        # the last offboard setpoint and the wall time it came
        self.offboard_setpoint: tuple[OffboardSetpoint, float] | None = None
        self.offboard_counts = {"velocity": 0, "trajectory": 0}  # setpoints received, by kind
        # PX4's user intention: OFFBOARD as the client last chose it (a failsafe does not
        # change it), shown again once a failsafe's landing disarms the vehicle
        self.offboard_intended = False
        self.sinking = False  # Position mode after an offboard loss, no pilot: descending
        self._was_armed = False
        self._apply_params()

    # ----------------------------------------------------------------- fault switches
    def lose_link(self, seconds: float) -> None:
        """Drop every datagram in both directions for ``seconds`` wall-clock seconds."""
        self.server.call_soon(
            lambda: setattr(self.faults, "link_down_until_wall", time.monotonic() + float(seconds))
        )

    def deny_command(self, command: int | str, times: int | None = None) -> None:
        """Answer ``command`` (a MAV_CMD id or a name in ``COMMAND_NAMES``) with DENIED.

        ``times`` limits how often (``None``: until ``allow_command``).
        """
        cmd = COMMAND_NAMES[command] if isinstance(command, str) else int(command)
        self.server.call_soon(lambda: self.faults.denied.__setitem__(cmd, times))

    def ignore_command(self, command: int | str, times: int | None = None) -> None:
        """Swallow ``command`` without an ACK (the client times out); ``times`` as for deny."""
        cmd = COMMAND_NAMES[command] if isinstance(command, str) else int(command)
        self.server.call_soon(lambda: self.faults.ignored.__setitem__(cmd, times))

    def allow_command(self, command: int | str) -> None:
        """Undo ``deny_command`` and ``ignore_command``."""
        cmd = COMMAND_NAMES[command] if isinstance(command, str) else int(command)

        def allow() -> None:
            self.faults.denied.pop(cmd, None)
            self.faults.ignored.pop(cmd, None)

        self.server.call_soon(allow)

    def gps_glitch(
        self, jump_m: float, duration_s: float = 10.0, bearing_deg: float = 90.0
    ) -> None:
        """Add a ``jump_m`` jump towards ``bearing_deg`` to every fix for ``duration_s`` sim s."""
        offset = (
            jump_m * math.sin(math.radians(bearing_deg)),
            jump_m * math.cos(math.radians(bearing_deg)),
            0.0,
        )
        self.server.call_soon(
            lambda: self.vehicle.gps.add_glitch(self.world.clock.now(), duration_s, offset)
        )

    def replace_fence(self, polygon: list[tuple[float, float]]) -> None:
        """The autopilot's inclusion fence becomes ``polygon`` ([(lat, lon), ...] deg), as
        a second ground station uploading a smaller one would make it."""
        shape = shapely.Polygon([self.world.to_enu(lat, lon)[:2] for lat, lon in polygon])
        self.server.call_soon(lambda: setattr(self, "fence_polygons", [shape]))

    def fail_mission_storage(self) -> None:
        """Refuse every mission and fence upload after its first item (MAV_MISSION_ERROR),
        as PX4 does when its dataman never answers the write."""
        self.server.call_soon(lambda: setattr(self.faults, "mission_storage_failed", True))

    def set_param(self, name: str, value: float) -> None:
        """Set PX4 parameter ``name``, as a second ground station's PARAM_SET would."""

        def apply() -> None:
            self.params.set(name, value)
            self._apply_params()

        self.server.call_soon(apply)

    def battery_drop(self, percent: float) -> None:
        """The battery falls to ``percent`` % at once."""
        self.server.call_soon(lambda: self.vehicle.battery.inject_drop(percent / 100.0))

    # ----------------------------------------------------------------- I/O
    def write(self, buf: bytes) -> None:
        """pymavlink's file interface: send one packed message unless the link is down."""
        if time.monotonic() < self.faults.link_down_until_wall:
            return
        try:
            self.sock.sendto(buf, self.target)
        except OSError:
            pass  # nobody listening yet (ICMP port unreachable): as a radio into the void

    def send(self, msg) -> None:
        self.mav.send(msg)
        name = msg.get_type()
        self.sent_counts[name] = self.sent_counts.get(name, 0) + 1

    def receive(self, now_wall: float) -> None:
        """Read and handle at most ``MAX_DATAGRAMS_PER_TICK`` datagrams: a flood waits in
        the socket (or the kernel drops it, as a saturated radio does) while heartbeats
        and physics keep their rate."""
        for _ in range(MAX_DATAGRAMS_PER_TICK):
            try:
                data, _addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return  # ICMP errors from earlier sends surface here on Linux
            # fault switches set before this datagram was sent apply to it
            self.server.drain_calls()
            if now_wall < self.faults.link_down_until_wall:
                continue
            try:
                messages = self.mav.parse_buffer(data) or []
            except Exception:  # noqa: BLE001 - garbage on the wire: dropped, as PX4 drops it
                self.bad_messages += 1
                continue
            for msg in messages:
                self._handle_safely(msg, now_wall)

    # ----------------------------------------------------------------- state
    @property
    def mode(self) -> str:
        return self.vehicle.mode

    def _apply_params(self) -> None:
        lim, p = self.vehicle.limits, self.params
        lim.max_speed_m_s = p["MPC_XY_VEL_MAX"]
        lim.climb_m_s = p["MPC_Z_VEL_MAX_UP"]
        lim.descend_m_s = p["MPC_Z_VEL_MAX_DN"]
        lim.land_m_s = p["MPC_LAND_SPEED"]
        lim.rtl_alt_m = p["RTL_RETURN_ALT"]
        lim.disarm_after_land_s = p["COM_DISARM_LAND"]

    def _home_geodetic(self) -> tuple[float, float, float]:
        east, north, up = self.vehicle.home
        return self.world.to_geodetic(east, north, up - self.home_below_m)

    def _armable(self) -> bool:
        fix, sp = self.vehicle.last_gps, self.offboard_setpoint
        # as PX4: OFFBOARD (restored on the ground after a failsafe ended an offboard
        # flight) fails the pre-arm checks without a live setpoint stream
        offboard_unfed = self.vehicle.mode == "OFFBOARD" and (
            sp is None or time.monotonic() - sp[1] > self.params["COM_OF_LOSS_T"]
        )
        return (
            fix is not None
            and fix.fix_type >= 3
            and self.vehicle.battery.remaining_frac >= self.params["BAT_LOW_THR"]
            and not offboard_unfed
        )

    def _boot_ms(self) -> int:
        return int(self.world.clock.now() * 1000) & 0xFFFFFFFF

    def statustext(self, text: str, severity: int = M.MAV_SEVERITY_WARNING) -> None:
        self.status_texts.append(text)
        self.send(self.mav.statustext_encode(severity, text[:50].encode()))

    # ----------------------------------------------------------------- messages out
    def _message(self, msg_id: int):
        """Build message ``msg_id`` from the current state, or None if we do not have it."""
        v, mav = self.vehicle, self.mav
        if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:
            base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
            base |= M.MAV_MODE_FLAG_GUIDED_ENABLED | M.MAV_MODE_FLAG_AUTO_ENABLED
            if v.armed:
                base |= M.MAV_MODE_FLAG_SAFETY_ARMED
            state = M.MAV_STATE_ACTIVE if v.armed else M.MAV_STATE_STANDBY
            if self.failsafe and not self.failsafe.done:
                state = M.MAV_STATE_CRITICAL
            return mav.heartbeat_encode(
                self.mav_type, self.autopilot, base, px4_custom_mode(self.shown_mode()), state
            )
        if msg_id == M.MAVLINK_MSG_ID_SYS_STATUS:
            health = SENSORS
            if v.last_gps is None or v.last_gps.fix_type < 3:
                health &= ~M.MAV_SYS_STATUS_SENSOR_GPS
            if not self._armable():
                health &= ~M.MAV_SYS_STATUS_PREARM_CHECK
            bat = v.battery
            return mav.sys_status_encode(
                SENSORS,
                SENSORS,
                health,
                250,
                int(bat.voltage_v * 1000),
                -1,
                int(round(bat.remaining_frac * 100)),
                0,
                0,
                0,
                0,
                0,
                0,
            )
        if msg_id in (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_GPS_RAW_INT):
            fix = v.last_gps
            if fix is None:
                return None
            if fix.fix_type < 3:
                lat = lon = alt = 0.0
            else:
                lat, lon, alt = self.world.to_geodetic(fix.east_m, fix.north_m, fix.up_m)
            if msg_id == M.MAVLINK_MSG_ID_GPS_RAW_INT:
                ground = math.hypot(v.vel[0], v.vel[1])
                cog = math.degrees(math.atan2(v.vel[0], v.vel[1])) % 360.0
                return mav.gps_raw_int_encode(
                    int(fix.time_s * 1e6),
                    fix.fix_type,
                    int(lat * 1e7),
                    int(lon * 1e7),
                    int(alt * 1000),
                    int(fix.hdop * 100),
                    int(fix.hdop * 150),
                    int(ground * 100),
                    int(cog * 100),
                    fix.num_satellites,
                )
            if fix.fix_type < 3:
                return None
            # height from the (ideal) baro-aided estimate, as PX4's EKF2 reports it
            up = v.pos[2]
            alt = self.world.origin[2] + up
            return mav.global_position_int_encode(
                self._boot_ms(),
                int(lat * 1e7),
                int(lon * 1e7),
                int(alt * 1000),
                int((up - v.home[2] + self.home_below_m) * 1000),
                int(v.vel[1] * 100),
                int(v.vel[0] * 100),
                int(-v.vel[2] * 100),
                int(round(v.yaw_deg * 100)) % 36000,
            )
        if msg_id == M.MAVLINK_MSG_ID_ATTITUDE:
            roll, pitch = v.attitude_deg()
            yaw = math.radians((v.yaw_deg + 180.0) % 360.0 - 180.0)
            return mav.attitude_encode(
                self._boot_ms(), math.radians(roll), math.radians(pitch), yaw, 0.0, 0.0, 0.0
            )
        if msg_id == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            h = v.home
            return mav.local_position_ned_encode(
                self._boot_ms(),
                v.pos[1] - h[1],
                v.pos[0] - h[0],
                -(v.pos[2] - h[2]),
                v.vel[1],
                v.vel[0],
                -v.vel[2],
            )
        if msg_id == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            landed = getattr(M, f"MAV_LANDED_STATE_{v.landed_state}")
            return mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, landed)
        if msg_id == M.MAVLINK_MSG_ID_BATTERY_STATUS:
            bat = v.battery
            cell_mv = int(bat.voltage_v / bat.cells * 1000)
            cells = [cell_mv] * bat.cells + [65535] * (10 - bat.cells)
            remaining_s = int(bat.remaining_frac * bat.capacity_s)
            return mav.battery_status_encode(
                0,
                M.MAV_BATTERY_FUNCTION_ALL,
                M.MAV_BATTERY_TYPE_LIPO,
                32767,
                cells,
                -1,
                -1,
                -1,
                int(round(bat.remaining_frac * 100)),
                remaining_s,
            )
        if msg_id == M.MAVLINK_MSG_ID_HOME_POSITION:
            lat, lon, alt = self._home_geodetic()
            return mav.home_position_encode(
                int(lat * 1e7),
                int(lon * 1e7),
                int(alt * 1000),
                0.0,
                0.0,
                0.0,
                [1.0, 0.0, 0.0, 0.0],
                0.0,
                0.0,
                0.0,
            )
        if msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return mav.autopilot_version_encode(
                CAPABILITIES,
                PX4_VERSION,
                PX4_VERSION,
                0,
                0,
                [0] * 8,
                [0] * 8,
                [0] * 8,
                0x26AC,
                0x0011,
                0x5A51 << 8 | self.sysid,
            )
        if not self.gimbal:
            return None
        if msg_id == M.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION:
            caps = (
                M.GIMBAL_MANAGER_CAP_FLAGS_HAS_PITCH_AXIS
                | M.GIMBAL_MANAGER_CAP_FLAGS_HAS_PITCH_LOCK
                | M.GIMBAL_MANAGER_CAP_FLAGS_HAS_YAW_FOLLOW
            )
            return mav.gimbal_manager_information_encode(
                self._boot_ms(),
                caps,
                GIMBAL_DEVICE_ID,
                0.0,
                0.0,
                math.radians(-90),
                math.radians(30),
                0.0,
                0.0,
            )
        if msg_id == M.MAVLINK_MSG_ID_GIMBAL_DEVICE_INFORMATION:
            caps = (
                M.GIMBAL_DEVICE_CAP_FLAGS_HAS_PITCH_AXIS | M.GIMBAL_DEVICE_CAP_FLAGS_HAS_PITCH_LOCK
            )
            return mav.gimbal_device_information_encode(
                self._boot_ms(),
                b"aqr-field",
                b"sim gimbal",
                b"",
                0,
                0,
                self.sysid,
                caps,
                0,
                0.0,
                0.0,
                math.radians(-90),
                math.radians(30),
                0.0,
                0.0,
                GIMBAL_DEVICE_ID,
            )
        if msg_id == M.MAVLINK_MSG_ID_GIMBAL_MANAGER_STATUS:
            return mav.gimbal_manager_status_encode(
                self._boot_ms(), 0, GIMBAL_DEVICE_ID, 0, 0, 0, 0
            )
        if msg_id == M.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS:
            half = math.radians(v.gimbal_pitch_deg) / 2.0
            q = [math.cos(half), 0.0, math.sin(half), 0.0]  # pitch only, vehicle (forward) frame
            flags = (
                M.GIMBAL_DEVICE_FLAGS_ROLL_LOCK
                | M.GIMBAL_DEVICE_FLAGS_PITCH_LOCK
                | M.GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME
            )
            return mav.gimbal_device_attitude_status_encode(
                0, 0, self._boot_ms(), flags, q, 0.0, 0.0, 0.0, 0, 0.0, 0.0, GIMBAL_DEVICE_ID
            )
        return None

    def _send_streams(self, now_wall: float) -> None:
        speed = self.server.speed
        for msg_id, interval in self.intervals.items():
            if interval <= 0:
                continue
            if msg_id != M.MAVLINK_MSG_ID_HEARTBEAT:
                interval = max(interval / speed, MIN_WALL_INTERVAL_S)
            if now_wall >= self.next_due.get(msg_id, 0.0):
                self.next_due[msg_id] = now_wall + interval
                msg = self._message(msg_id)
                if msg is not None:
                    self.send(msg)

    # ----------------------------------------------------------------- messages in
    def _handle_safely(self, msg, now_wall: float) -> None:
        """``_handle``, but a message it cannot use (NaN where an id belongs, a value out
        of range) is refused and counted: one bad message never stops the autopilot."""
        try:
            self._handle(msg, now_wall)
        except (ValueError, OverflowError, TypeError, KeyError, IndexError) as err:
            self.bad_messages += 1
            self.statustext(f"Rejected {msg.get_type()}: {err}"[:50])
            command = getattr(msg, "command", None)
            if msg.get_type() in ("COMMAND_LONG", "COMMAND_INT") and command is not None:
                self.send(
                    self.mav.command_ack_encode(
                        command, M.MAV_RESULT_DENIED, 0, 0, msg.get_srcSystem(),
                        msg.get_srcComponent(),
                    )
                )

    def _handle(self, msg, now_wall: float) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if msg.type == M.MAV_TYPE_GCS:
                self.last_gcs_heartbeat_wall = now_wall
                if self.link_lost:
                    self.link_lost = False
                    self.statustext("Data link regained", M.MAV_SEVERITY_INFO)
            return
        target_sys = getattr(msg, "target_system", None)
        if target_sys not in (None, 0, self.sysid):
            return
        target_comp = getattr(msg, "target_component", None)
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            if target_comp not in (0, M.MAV_COMP_ID_AUTOPILOT1):
                return  # for a component we do not have (camera, ...): no answer, as on a real bus
            result = self._command(msg, now_wall)
            if result is None:
                return
            self.send(
                self.mav.command_ack_encode(
                    msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
                )
            )
        elif kind in MISSION_MESSAGES:
            self._mission_message(kind, msg)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._offboard_setpoint(msg, now_wall)
        elif kind == "PARAM_REQUEST_LIST":
            for i in range(len(self.params.names)):
                self._send_param(i)
        elif kind == "PARAM_REQUEST_READ":
            name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else ""
            index = (
                msg.param_index
                if msg.param_index >= 0
                else (self.params.index(name) if name in self.params.values else -1)
            )
            if 0 <= index < len(self.params.names):
                self._send_param(index)
        elif kind == "PARAM_SET":
            name = msg.param_id.rstrip("\x00")
            if name in self.params.values:
                spec = self.params.specs[name]
                try:
                    self.params.set(name, mavlink_params.decode(spec.kind, msg.param_value))
                except ValueError:
                    pass  # PX4 answers with the unchanged value
                self._apply_params()
                self._send_param(self.params.index(name))
        elif kind == "GIMBAL_MANAGER_SET_ATTITUDE" and self.gimbal:
            w, x, y, z = msg.q
            if all(math.isfinite(c) for c in msg.q):
                pitch = math.degrees(math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x)))))
                self.vehicle.set_gimbal_pitch(pitch)
        elif kind == "GIMBAL_MANAGER_SET_PITCHYAW" and self.gimbal:
            if math.isfinite(msg.pitch):
                self.vehicle.set_gimbal_pitch(math.degrees(msg.pitch))

    def _send_param(self, index: int) -> None:
        name = self.params.names[index]
        spec = self.params.specs[name]
        self.send(
            self.mav.param_value_encode(
                name.encode(),
                mavlink_params.encode(spec.kind, self.params[name]),
                spec.kind,
                len(self.params.names),
                index,
            )
        )

    def _command(self, msg, now_wall: float) -> int | None:
        """The MAV_RESULT for a command, or None to send no ACK at all."""
        cmd, faults = msg.command, self.faults
        if now_wall < faults.swallowing_until_wall.get(cmd, 0.0):
            return None
        if faults.spend(faults.ignored, cmd):
            faults.swallowing_until_wall[cmd] = now_wall + SWALLOW_RETRIES_S
            return None
        if faults.spend(faults.denied, cmd):
            self.statustext(f"Command {cmd} denied (fault injection)")
            return M.MAV_RESULT_DENIED
        try:
            result = self._execute(cmd, msg)
            if result == M.MAV_RESULT_ACCEPTED and cmd in LEAVES_MISSION:
                self.mission.active = False  # PX4 leaves AUTO.MISSION for it
            if result == M.MAV_RESULT_ACCEPTED and cmd in (*LEAVES_MISSION, M.MAV_CMD_DO_SET_MODE,
                                                           M.MAV_CMD_MISSION_START):
                # the client chose a mode: OFFBOARD only if that is the one it chose
                self.offboard_intended = self.vehicle.mode == "OFFBOARD"
                self.sinking = False
            return result
        except CommandDenied as err:
            self.statustext(str(err))
            return M.MAV_RESULT_DENIED

    def _execute(self, cmd: int, msg) -> int:
        v = self.vehicle
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        is_int = msg.get_type() == "COMMAND_INT"
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] >= 0.5:
                if not self._armable() and _whole(p[1]) != MAGIC_FORCE:
                    raise CommandDenied("Arming denied: pre-arm checks failed")
                v.arm()
                if self.mission.active and v.on_ground:
                    # as PX4's navigator: armed landed in AUTO.MISSION, it takes off to
                    # MIS_TAKEOFF_ALT and flies whatever mission it holds
                    v.takeoff(self.params["MIS_TAKEOFF_ALT"])
                    self.mission.takeoff_first, self.mission.started = True, -1
                    self.statustext("Armed in Mission: taking off into the stored mission",
                                    M.MAV_SEVERITY_INFO)
            else:
                if _whole(p[1]) == MAGIC_FORCE:
                    v.armed = False  # kill: motors off wherever we are
                else:
                    v.disarm()
            self.failsafe = None
            return M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_NAV_TAKEOFF:
            v.takeoff(self._takeoff_alt_rel(msg, is_int))
            self.failsafe = None
            return M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_MISSION_START:
            return self._start_mission()
        if cmd == M.MAV_CMD_NAV_LAND:
            v.land()
            return M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            v.return_to_launch()
            return M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_DO_SET_MODE:
            return self._set_mode(_whole(p[1]), _whole(p[2]))
        if cmd == M.MAV_CMD_DO_REPOSITION:
            return self._reposition(msg, is_int)
        if cmd == M.MAV_CMD_DO_CHANGE_SPEED:
            if math.isfinite(p[1]) and p[1] > 0:
                self.params.set("MPC_XY_CRUISE", min(p[1], self.params["MPC_XY_VEL_MAX"]))
                v.speed_limit_m_s = self.params["MPC_XY_CRUISE"]
            return M.MAV_RESULT_ACCEPTED
        if cmd in (M.MAV_CMD_DO_MOUNT_CONTROL, M.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW):
            if not self.gimbal:
                return M.MAV_RESULT_UNSUPPORTED
            if math.isfinite(p[0]):
                v.set_gimbal_pitch(p[0])
            return M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE:
            return M.MAV_RESULT_ACCEPTED if self.gimbal else M.MAV_RESULT_UNSUPPORTED
        if cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = _whole(p[0]), p[1]
            if not math.isfinite(interval_us):
                return M.MAV_RESULT_DENIED
            if self._message(msg_id) is None and msg_id not in self.intervals:
                return M.MAV_RESULT_UNSUPPORTED
            if interval_us < 0:
                self.intervals[msg_id] = 0.0
            elif interval_us == 0:
                self.intervals[msg_id] = DEFAULT_INTERVALS_S.get(msg_id, 0.0)
            else:
                self.intervals[msg_id] = max(interval_us * 1e-6, 0.01)
            self.next_due[msg_id] = 0.0
            return M.MAV_RESULT_ACCEPTED
        if cmd in (
            M.MAV_CMD_REQUEST_MESSAGE,
            M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
            M.MAV_CMD_GET_HOME_POSITION,
        ):
            msg_id = {
                M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                M.MAV_CMD_GET_HOME_POSITION: M.MAVLINK_MSG_ID_HOME_POSITION,
            }.get(cmd, _whole(p[0]))
            out = self._message(msg_id)
            if out is None:
                return M.MAV_RESULT_UNSUPPORTED
            self.send(out)
            return M.MAV_RESULT_ACCEPTED
        return M.MAV_RESULT_UNSUPPORTED

    def _set_mode(self, main: int, sub: int) -> int:
        mode = MODE_BY_CUSTOM.get((main, sub))
        if mode is None and main == PX4_MODES["POSCTL"][0]:
            mode = "POSCTL"
        if mode in ("HOLD", "POSCTL", "RTL", "LAND", "TAKEOFF"):
            self.mission.active = False
        v = self.vehicle
        if mode in ("HOLD", "POSCTL"):  # position control with centred sticks holds, too
            if (v.armed and v.in_air) or not v.armed:  # disarmed: a mode change on the ground
                v.hold()
                v.mode = mode  # POSCTL: shown as the pilot's, until a command takes it back
            self.failsafe = None
            return M.MAV_RESULT_ACCEPTED
        if mode == "RTL":
            v.return_to_launch()
            return M.MAV_RESULT_ACCEPTED
        if mode == "LAND":
            v.land()
            return M.MAV_RESULT_ACCEPTED
        if mode == "TAKEOFF":
            v.takeoff(self.params["MIS_TAKEOFF_ALT"])
            return M.MAV_RESULT_ACCEPTED
        if mode == "OFFBOARD":
            sp = self.offboard_setpoint
            if sp is None or time.monotonic() - sp[1] > self.params["COM_OF_LOSS_T"]:
                raise CommandDenied("Offboard denied: no setpoint stream")
            if not v.armed and v.on_ground:  # as PX4: the mode is taken on the ground too
                v.mode = "OFFBOARD"
                return M.MAV_RESULT_ACCEPTED
            v.offboard(sp[0])
            self.failsafe = None
            return M.MAV_RESULT_ACCEPTED
        if mode == "MISSION":
            return self._start_mission()
        return M.MAV_RESULT_UNSUPPORTED

    def _reposition(self, msg, is_int: bool) -> int:
        if is_int:
            lat, lon, alt, frame = msg.x * 1e-7, msg.y * 1e-7, msg.z, msg.frame
        else:
            lat, lon, alt, frame = msg.param5, msg.param6, msg.param7, M.MAV_FRAME_GLOBAL
        v = self.vehicle
        if not (math.isfinite(lat) and math.isfinite(lon)) or (lat == 0 and lon == 0):
            return M.MAV_RESULT_DENIED
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            return M.MAV_RESULT_DENIED  # PX4: an invalid global position is denied
        home_alt = self._home_geodetic()[2]
        if not math.isfinite(alt):
            alt_amsl = self.world.origin[2] + v.pos[2]
        elif frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            alt_amsl = home_alt + alt
        else:
            alt_amsl = alt
        if abs(alt_amsl - home_alt) > MAX_ALT_FROM_HOME_M:
            return M.MAV_RESULT_DENIED
        east, north, up = self.world.to_enu(lat, lon, alt_amsl)
        yaw_rad = msg.param4
        yaw = math.degrees(yaw_rad) % 360.0 if math.isfinite(yaw_rad) else None
        speed = (
            msg.param1
            if math.isfinite(msg.param1) and msg.param1 > 0
            else self.params["MPC_XY_CRUISE"]
        )
        if not v.armed and v.on_ground:  # PX4 switches to Hold and stays on the ground
            v.hold()
            return M.MAV_RESULT_ACCEPTED
        v.goto(east, north, up, yaw, speed_m_s=speed)
        self.failsafe = None
        return M.MAV_RESULT_ACCEPTED

    def _offboard_setpoint(self, msg, now_wall: float) -> None:
        """A setpoint as MAVSDK's offboard plugin sends it (NED): a velocity, or a position
        (from home) with velocity and acceleration fed forward; kept, and flown at once in
        OFFBOARD. Position-only and acceleration-only setpoints are not modelled."""
        mask = msg.type_mask
        vel_ignored = mask & (
            M.POSITION_TARGET_TYPEMASK_VX_IGNORE
            | M.POSITION_TARGET_TYPEMASK_VY_IGNORE
            | M.POSITION_TARGET_TYPEMASK_VZ_IGNORE
        )
        pos_ignored = mask & (
            M.POSITION_TARGET_TYPEMASK_X_IGNORE
            | M.POSITION_TARGET_TYPEMASK_Y_IGNORE
            | M.POSITION_TARGET_TYPEMASK_Z_IGNORE
        )
        acc_ignored = mask & (
            M.POSITION_TARGET_TYPEMASK_AX_IGNORE
            | M.POSITION_TARGET_TYPEMASK_AY_IGNORE
            | M.POSITION_TARGET_TYPEMASK_AZ_IGNORE
        )
        if msg.coordinate_frame != M.MAV_FRAME_LOCAL_NED or vel_ignored:
            return
        values = [msg.vx, msg.vy, msg.vz]
        values += [] if pos_ignored else [msg.x, msg.y, msg.z]
        values += [] if acc_ignored else [msg.afx, msg.afy, msg.afz]
        if not all(math.isfinite(x) for x in values):
            return
        yaw_ignored = mask & M.POSITION_TARGET_TYPEMASK_YAW_IGNORE
        yaw = None if yaw_ignored or not math.isfinite(msg.yaw) else math.degrees(msg.yaw) % 360
        h = self.vehicle.home
        sp = OffboardSetpoint(
            velocity_enu=(float(msg.vy), float(msg.vx), -float(msg.vz)),
            yaw_deg=yaw,
            position_enu=None if pos_ignored
            else (h[0] + float(msg.y), h[1] + float(msg.x), h[2] - float(msg.z)),
            accel_enu=None if acc_ignored or pos_ignored
            else (float(msg.afy), float(msg.afx), -float(msg.afz)),
        )
        self.offboard_setpoint = (sp, now_wall)
        self.offboard_counts["velocity" if sp.position_enu is None else "trajectory"] += 1
        if self.vehicle.mode == "OFFBOARD" and self.vehicle.armed and self.vehicle.in_air:
            self.vehicle.offboard(sp)

    def _offboard_loss(self, now_wall: float) -> None:
        """PX4's offboard loss: setpoints silent for COM_OF_LOSS_T: COM_OBL_RC_ACT's mode."""
        sp, v = self.offboard_setpoint, self.vehicle
        if v.mode == "OFFBOARD" and v.armed and v.in_air and (
            sp is None or now_wall - sp[1] > self.params["COM_OF_LOSS_T"]
        ):  # disarmed on the ground, PX4 stays in OFFBOARD (and will not arm in it)
            action = OFFBOARD_LOSS_ACTIONS.get(int(self.params["COM_OBL_RC_ACT"]), "HOLD")
            v.hold()
            if action == "POSCTL":
                v.mode, self.sinking = "POSCTL", True
                self.statustext("Offboard loss: Position mode", M.MAV_SEVERITY_CRITICAL)
            elif action == "HOLD":
                self.statustext("Offboard loss: holding", M.MAV_SEVERITY_CRITICAL)
            else:
                self._start_failsafe("offboard loss", action)

    def _after_failsafe(self) -> None:
        """Per physics step: Position mode with no pilot sinks; once disarmed, PX4 shows the
        user's mode again (OFFBOARD, if that is what the client last chose)."""
        v = self.vehicle
        if self.sinking and v.mode == "POSCTL" and v.armed and v.in_air:
            v.target[2] = v.pos[2] - POSCTL_SINK_M_S / v.limits.k_pz
        elif self.sinking and v.mode != "POSCTL":
            self.sinking = False
        if self._was_armed and not v.armed:
            self.sinking = False
            if self.offboard_intended and v.on_ground:
                v.mode = "OFFBOARD"
        self._was_armed = v.armed

    # ----------------------------------------------------------------- mission protocol
    def _mission_message(self, kind: str, msg) -> None:
        """Upload (COUNT -> REQUEST_INT per item -> ACK), clear, set current, download."""
        store, peer = self.mission, (msg.get_srcSystem(), msg.get_srcComponent())
        kind_of = getattr(msg, "mission_type", 0)
        if kind == "MISSION_COUNT":
            if msg.count == 0:
                store.items[kind_of] = []
                self.send(self.mav.mission_ack_encode(*peer, M.MAV_MISSION_ACCEPTED, kind_of))
                return
            store.upload = (kind_of, msg.count, [])
            self.send(self.mav.mission_request_int_encode(*peer, 0, kind_of))
        elif kind == "MISSION_ITEM_INT" and store.upload is not None:
            kind_of, count, got = store.upload
            if msg.seq != len(got):  # a repeat or one ahead: ask again for the one we need
                self.send(self.mav.mission_request_int_encode(*peer, len(got), kind_of))
                return
            problem = (
                M.MAV_MISSION_ERROR if self.faults.mission_storage_failed
                else _mission_item_problem(msg)
            )
            if problem is not None:
                store.upload = None
                self.statustext("Unable to write on micro SD" if self.faults.mission_storage_failed
                                else f"Mission item {msg.seq} rejected")
                self.send(self.mav.mission_ack_encode(*peer, problem, kind_of))
                return
            got.append(msg)
            if len(got) < count:
                self.send(self.mav.mission_request_int_encode(*peer, len(got), kind_of))
                return
            store.items[kind_of], store.upload = got, None
            if kind_of == M.MAV_MISSION_TYPE_FENCE:
                self._load_fence(got)
            if kind_of == 0:
                store.current, store.started, store.active = 0, -1, False
            self.send(self.mav.mission_ack_encode(*peer, M.MAV_MISSION_ACCEPTED, kind_of))
        elif kind == "MISSION_CLEAR_ALL":
            types = (0, 1, 2) if kind_of == M.MAV_MISSION_TYPE_ALL else (kind_of,)
            for t in types:
                store.items[t] = []
            if M.MAV_MISSION_TYPE_FENCE in types:
                self.fence_polygons = []
            if 0 in types:
                store.current, store.started, store.active = 0, -1, False
            self.send(self.mav.mission_ack_encode(*peer, M.MAV_MISSION_ACCEPTED, kind_of))
        elif kind == "MISSION_SET_CURRENT":
            if 0 <= msg.seq < len(store.items[0]):
                store.current, store.started = msg.seq, -1
            self._send_mission_current()
        elif kind == "MISSION_REQUEST_LIST":
            self.send(self.mav.mission_count_encode(*peer, len(store.items[kind_of]), kind_of))
        elif kind == "MISSION_REQUEST_INT":
            items = store.items.get(kind_of, [])
            if 0 <= msg.seq < len(items):
                it = items[msg.seq]
                self.send(
                    self.mav.mission_item_int_encode(
                        *peer, it.seq, it.frame, it.command, int(it.seq == store.current),
                        it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                        it.x, it.y, it.z, kind_of,
                    )
                )

    def _load_fence(self, items: list) -> None:
        """Uploaded fence items -> inclusion polygons (param1 = the polygon's vertex count)."""
        polygons, vertices = [], []
        for it in items:
            if it.command != M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION:
                continue
            vertices.append(self.world.to_enu(it.x * 1e-7, it.y * 1e-7, self.world.origin[2])[:2])
            if len(vertices) >= max(int(it.param1), 3):
                polygons.append(shapely.Polygon(vertices))
                vertices = []
        self.fence_polygons = polygons

    def _send_mission_current(self) -> None:
        store = self.mission
        self.send(self.mav.mission_current_encode(store.current, len(store.items[0])))

    def _start_mission(self) -> int:
        """AUTO.MISSION: fly the uploaded mission from the current item (PX4)."""
        store = self.mission
        if not store.items[0] or store.current >= len(store.items[0]):
            raise CommandDenied("Mission denied: no mission uploaded")
        if not self.vehicle.armed:
            raise CommandDenied("Mission denied: not armed")
        store.active, store.started = True, -1
        self.failsafe = None
        return M.MAV_RESULT_ACCEPTED

    def shown_mode(self) -> str:
        """The mode the heartbeat reports (and `sim serve` prints): MISSION while the mission
        flies, whatever mode the airframe holds under it."""
        return "MISSION" if self.mission.active else self.vehicle.mode

    def _send_mission_current_due(self, now_wall: float) -> None:
        store = self.mission
        if store.items[0] and now_wall >= store.next_current_wall:
            store.next_current_wall = now_wall + 1.0
            self._send_mission_current()

    def _fly_mission(self) -> None:
        """One step of AUTO.MISSION: command the current item, advance when it is done."""
        store, v = self.mission, self.vehicle
        if not store.active:
            return
        if not v.armed and store.started < 0:
            return  # shown on the ground, not begun: nothing flies until armed
        if store.takeoff_first:
            if v.mode == "TAKEOFF":
                return
            store.takeoff_first = False
        items = store.items[0]
        item = items[store.current]
        cmd = item.command
        if v.mode in ("RTL", "LAND") and cmd not in RETURNING_ITEMS:
            store.active = False  # a failsafe (or the battery) took over
            return
        try:
            if store.started != store.current:
                store.started = store.current
                self._begin_mission_item(item)
            done = self._mission_item_done(item)
        except CommandDenied as err:
            store.active = False
            self.statustext(f"Mission stopped: {err}"[:50])
            return
        if done:
            self.send(self.mav.mission_item_reached_encode(store.current))
            store.current += 1
            if store.current >= len(items):
                store.active, store.current = False, len(items) - 1
            self._send_mission_current()

    def _item_target(self, item) -> tuple[float, float, float]:
        """An item's position in sim metres (relative or AMSL altitude, as its frame says);
        a delay, or a loiter at no position, is where the vehicle is."""
        if item.command == M.MAV_CMD_NAV_DELAY or (
            item.command == M.MAV_CMD_NAV_LOITER_TIME and item.x == 0 and item.y == 0
        ):
            return tuple(self.vehicle.target)
        lat, lon = item.x * 1e-7, item.y * 1e-7
        home_alt = self._home_geodetic()[2]
        alt = home_alt + item.z if item.frame in RELATIVE_FRAMES else item.z
        return self.world.to_enu(lat, lon, alt)

    def _begin_mission_item(self, item) -> None:
        v, cmd = self.vehicle, item.command
        if cmd == M.MAV_CMD_NAV_TAKEOFF:
            alt_rel = item.z if item.frame in RELATIVE_FRAMES else item.z - self._home_geodetic()[2]
            if v.on_ground:
                v.takeoff(alt_rel)
            else:
                v.goto(v.pos[0], v.pos[1], v.home[2] + alt_rel)
        elif cmd in HOLDING_ITEMS:
            if v.on_ground:
                raise CommandDenied("waypoint on the ground: takeoff first")
            e, n, up = self._item_target(item)
            yaw = math.degrees(item.param4) % 360 if math.isfinite(item.param4) else None
            self.mission.arrived_s = None
            v.goto(e, n, up, yaw, speed_m_s=self.params["MPC_XY_CRUISE"],
                   pass_speed_m_s=self._pass_speed(item, (e, n)),
                   pass_within_m=_accept_radius(item))
        elif cmd == M.MAV_CMD_DO_CHANGE_SPEED:
            if math.isfinite(item.param2) and item.param2 > 0:
                self.params.set("MPC_XY_CRUISE", min(item.param2, self.params["MPC_XY_VEL_MAX"]))
                v.speed_limit_m_s = self.params["MPC_XY_CRUISE"]
        elif cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            v.return_to_launch()
        elif cmd == M.MAV_CMD_NAV_LAND:
            v.land()

    def _pass_speed(self, item, target_en: tuple[float, float]) -> float | None:
        """The speed PX4 flies a fly-through waypoint (hold time 0) at, turning onto the
        next waypoint's leg; None where it stops (a hold, the last waypoint, a next
        waypoint inside the acceptance radius or straight back)."""
        if math.isfinite(item.param1) and item.param1 > 0:
            return None
        store = self.mission
        if item.command != M.MAV_CMD_NAV_WAYPOINT:
            return None
        later = store.items[0][store.current + 1:]
        nxt = next((it for it in later if it.command in HOLDING_ITEMS), None)
        if nxt is None:
            return None
        radius = _accept_radius(item)
        ne, nn, _ = self._item_target(nxt)
        te, tn = target_en
        pe, pn = self.vehicle.pos[0], self.vehicle.pos[1]
        back = (pe - te, pn - tn)
        ahead = (ne - te, nn - tn)
        if math.hypot(*ahead) <= radius or math.hypot(*back) < 1e-6:
            return None
        # alpha: the angle between the legs at the waypoint (pi when straight on)
        cos_a = (back[0] * ahead[0] + back[1] * ahead[1]) / (math.hypot(*back) * math.hypot(*ahead))
        alpha = math.acos(max(-1.0, min(1.0, cos_a)))
        p = self.params
        turn = math.sqrt(p["MPC_XY_TRAJ_P"] * p["MPC_ACC_HOR"] * radius
                         * math.tan(min(alpha, math.pi - 1e-6) / 2.0))
        return min(turn, p["MPC_XY_CRUISE"])

    def _mission_item_done(self, item) -> bool:
        v, cmd = self.vehicle, item.command
        if cmd == M.MAV_CMD_NAV_TAKEOFF:
            return v.in_air and v.mode == "HOLD" and abs(v.pos[2] - v.target[2]) < 0.3
        if cmd in HOLDING_ITEMS:
            e, n, up = v.target
            within = (math.hypot(v.pos[0] - e, v.pos[1] - n) < _accept_radius(item)
                      and abs(v.pos[2] - up) < MISSION_ALT_RADIUS_M)
            hold = item.param1 if math.isfinite(item.param1) else 0.0
            if hold <= 0.0 or not within:
                return within
            # a hold: counted from reaching the radius, as PX4's time inside
            now, store = self.world.clock.now(), self.mission
            store.arrived_s = now if store.arrived_s is None else store.arrived_s
            return now - store.arrived_s >= hold
        if cmd in RETURNING_ITEMS:
            return not v.armed
        return True  # DO_ items act at once; unknown items are skipped

    def _takeoff_alt_rel(self, msg, is_int: bool) -> float:
        """NAV_TAKEOFF's altitude above home: param 7 (AMSL, or relative in a relative
        COMMAND_INT frame) when given, as PX4 takes it; MIS_TAKEOFF_ALT when NaN."""
        home_alt = self._home_geodetic()[2]
        alt = msg.z if is_int else msg.param7
        if not math.isfinite(alt):
            return self.params["MIS_TAKEOFF_ALT"]
        relative = is_int and msg.frame in (
            M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
            M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        )
        alt_rel = alt if relative else alt - home_alt
        if alt_rel > MAX_ALT_FROM_HOME_M:
            raise CommandDenied(f"Takeoff denied: altitude {alt_rel:.0f} m above home")
        # at or below home (a 0 where the caller meant "unset"): PX4's own takeoff altitude
        return alt_rel if alt_rel > 0.0 else self.params["MIS_TAKEOFF_ALT"]

    # ----------------------------------------------------------------- failsafes
    def _start_failsafe(self, reason: str, action: str) -> None:
        v = self.vehicle
        if not (v.armed and v.in_air) or (self.failsafe and not self.failsafe.done):
            return
        delay = self.params["COM_FAIL_ACT_T"]
        v.hold()
        now = self.world.clock.now()
        self.failsafe = _Failsafe(reason, action, now, now + delay)
        self.statustext(f"Failsafe: {reason}, {action} in {delay:.0f} s", M.MAV_SEVERITY_CRITICAL)

    def _update_failsafes(self, now_wall: float) -> None:
        v, p = self.vehicle, self.params
        flying = v.armed and v.in_air
        # link loss: no GCS heartbeat for COM_DL_LOSS_T wall seconds
        if (
            self.last_gcs_heartbeat_wall is not None
            and not self.link_lost
            and now_wall - self.last_gcs_heartbeat_wall > p["COM_DL_LOSS_T"]
        ):
            self.link_lost = True
            action = {1: "HOLD", 2: "RTL", 3: "LAND"}.get(int(p["NAV_DLL_ACT"]))
            if flying and action:
                self._start_failsafe("no GCS link", action)
        # battery: COM_LOW_BAT_ACT at critical / emergency levels
        frac = v.battery.remaining_frac
        level = 2 if frac <= p["BAT_EMERGEN_THR"] else 1 if frac <= p["BAT_CRIT_THR"] else 0
        if flying and level > self.battery_level_acted and int(p["COM_LOW_BAT_ACT"]) in (2, 3):
            self.battery_level_acted = level
            action = "LAND" if level == 2 or int(p["COM_LOW_BAT_ACT"]) == 2 else "RTL"
            if level == 2 and v.mode not in ("LAND",):
                self.failsafe = None
                v.land()
                self.statustext("Failsafe: battery emergency, landing", M.MAV_SEVERITY_EMERGENCY)
            else:
                self._start_failsafe("battery critical", action)
        # geofence around home
        dh = math.hypot(v.pos[0] - v.home[0], v.pos[1] - v.home[1])
        dv = v.pos[2] - v.home[2]
        outside_fence = bool(self.fence_polygons) and not any(
            poly.covers(shapely.Point(v.pos[0], v.pos[1])) for poly in self.fence_polygons
        )
        breach = outside_fence or (p["GF_MAX_HOR_DIST"] > 0 and dh > p["GF_MAX_HOR_DIST"]) or (
            p["GF_MAX_VER_DIST"] > 0 and dv > p["GF_MAX_VER_DIST"]
        )
        if flying and breach and not self.fence_breached:
            self.fence_breached = True
            action = {2: "HOLD", 3: "RTL", 5: "LAND"}.get(int(p["GF_ACTION"]))
            if action:
                self._start_failsafe("geofence breached", action)
            else:
                self.statustext("Geofence breached")
        elif not breach:
            self.fence_breached = False
        self.step_due()

    def step_due(self) -> None:
        """Act on a failsafe whose hold has run out, log a mode change and fly the mission
        on, at sim time.

        Called before every physics step as well as with each update, so the action comes
        at the step its ``COM_FAIL_ACT_T`` ends however late the host runs the thread.
        """
        v, fs = self.vehicle, self.failsafe
        if fs and not fs.done and self.world.clock.now() >= fs.due_sim_s:
            fs.done = True
            if v.armed and v.in_air:
                {"HOLD": v.hold, "RTL": v.return_to_launch, "LAND": v.land}[fs.action]()
        self._after_failsafe()
        if not self.mode_log or self.mode_log[-1][1] != v.mode:
            self.mode_log.append((self.world.clock.now(), v.mode))
        # a mission's leg switches at its acceptance radius: once a wall tick, a loaded
        # host's 0.5-s tick at 8x passed 4 m of a corner before turning
        self._fly_mission()

    def update(self, now_wall: float) -> None:
        """Run failsafes and send what is due (called by the server thread)."""
        self._update_failsafes(now_wall)
        self._offboard_loss(now_wall)
        self._send_mission_current_due(now_wall)
        self.step_due()
        self._send_streams(now_wall)

    def close(self) -> None:
        self.sock.close()


class MavlinkSimServer:
    """Steps a ``World`` at ``speed`` x wall-clock time and serves its drones over MAVLink.

    Use as a context manager, or ``start()`` / ``stop()``::

        world = World(-20.54, -47.401, 1000.0)
        with MavlinkSimServer(world, speed=5.0) as server:
            server.add_vehicle(world.add_vehicle("scout"), sysid=1, port=14540)
            ...  # MAVSDK: udpin://0.0.0.0:14540
    """

    def __init__(self, world: World, speed: float = 1.0, tick_s: float = 0.01):
        if not speed > 0:
            raise ValueError(f"speed must be positive, got {speed}")
        self.world = world
        self.speed = float(speed)
        self.tick_s = tick_s
        self.endpoints: list[AutopilotEndpoint] = []
        self._calls: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    def add_vehicle(
        self,
        vehicle: Multirotor,
        sysid: int,
        port: int,
        host: str = "127.0.0.1",
        gimbal: bool = True,
        params: dict[str, float] | None = None,
        bind: str = "127.0.0.1",
    ) -> AutopilotEndpoint:
        """Serve ``vehicle`` as MAVLink system ``sysid``, sending to ``host:port`` from a
        socket bound to ``bind`` (loopback by default)."""
        if any(e.sysid == sysid for e in self.endpoints):
            raise ValueError(f"sysid {sysid} already served")
        endpoint = AutopilotEndpoint(self, vehicle, sysid, port, host, gimbal, params, bind)
        self.endpoints.append(endpoint)
        return endpoint

    def call_soon(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` in the server thread (every change to the sim goes through here)."""
        if self._thread is None or not self._thread.is_alive():
            fn()
        else:
            self._calls.put(fn)

    def drain_calls(self) -> None:
        while not self._calls.empty():
            self._calls.get()()

    def at_sim_time(self, t_s: float, fn: Callable[[], None]) -> None:
        """Run ``fn`` in the server thread once the sim clock reaches ``t_s``."""
        self.call_soon(lambda: self.world.schedule(t_s, fn))

    def start(self) -> MavlinkSimServer:
        self._thread = threading.Thread(target=self._run, name="mavlink-sim", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.drain_calls()  # switches queued at the end still apply to the stopped sim
        for endpoint in self.endpoints:
            endpoint.close()

    def __enter__(self) -> MavlinkSimServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _run(self) -> None:
        try:
            last = time.monotonic()
            owed_s = 0.0
            while not self._stop.is_set():
                socks = [e.sock for e in self.endpoints]
                if socks:
                    select.select(socks, [], [], self.tick_s)
                else:
                    time.sleep(self.tick_s)
                now = time.monotonic()
                self.drain_calls()
                for endpoint in self.endpoints:
                    endpoint.receive(now)
                # physics: catch the sim clock up with speed x wall time, in fixed steps
                owed_s += min(now - last, 0.5) * self.speed
                last = now
                while owed_s >= self.world.dt_s:
                    for endpoint in self.endpoints:
                        endpoint.step_due()
                    self.world.step()
                    owed_s -= self.world.dt_s
                for endpoint in self.endpoints:
                    endpoint.update(now)
        except BaseException as err:  # surfaced to the owner through .error
            self.error = err
            raise

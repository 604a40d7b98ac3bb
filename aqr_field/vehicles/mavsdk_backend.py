"""The MAVSDK backend: ``Vehicle`` over the ``mavsdk`` v4 native binding (PX4, the MAVLink sim).

One ``Mavsdk`` instance per vehicle (each its own connection and system), so two
drones on two ports fly from one process. Every telemetry subscription runs in its
own task and feeds bounded fan-out queues (a slow consumer loses the oldest values,
never stalls the binding's callback thread). Every command is bounded in time;
MAVSDK's refusals become ``CommandRejected`` and silences ``CommandTimeout``, each
naming the vehicle, the action, MAVSDK's result and the autopilot's last status text.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import time
from collections.abc import AsyncIterator, Callable
from typing import Any

import numpy as np
import pymap3d
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkConnectionError
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.camera import CameraAsync
from mavsdk.asyncio.plugins.geofence import GeofenceAsync
from mavsdk.asyncio.plugins.gimbal import GimbalAsync
from mavsdk.asyncio.plugins.mission import MissionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.exceptions import MavsdkError
from mavsdk.plugins import camera, gimbal, telemetry
from mavsdk.plugins.geofence import FenceType, GeofenceData, Point, Polygon
from mavsdk.plugins.gimbal import ControlMode, GimbalMode, SendMode
from mavsdk.plugins.mission import MissionItem, MissionPlan
from mavsdk.plugins.offboard import AccelerationNed, PositionNedYaw, VelocityNedYaw
from mavsdk.system import System

from aqr_field.errors import CommandRejected, CommandTimeout, VehicleError
from aqr_field.vehicles.base import (
    PX4_ALTITUDE_DRIFT_M,
    BatteryState,
    CameraPoseStamp,
    CapturedFrame,
    Clock,
    GpsInfo,
    Home,
    PositionFix,
    StreamingVehicle,
    TelemetryStream,
    VehicleState,
    Velocity,
    WallClock,
    Waypoint,
)
from aqr_field.vehicles.camera_download import fetch_capture_image, is_http_url
from aqr_field.vehicles.connection_lock import ConnectionLock, lock_connection
from aqr_field.vehicles.mavsdk_log import TALLY, route_mavsdk_logs

log = logging.getLogger(__name__)

COMMAND_TIMEOUT_S = 10.0  # above MAVSDK's own (3 tries x 0.5 s, plus a mode change first)
GIMBAL_DISCOVERY_S = 5.0
CAPTURE_WAIT_S = 5.0
STATE_PERIOD_S = 1.0
FIXED_CAMERA_PITCH_DEG = -90.0  # a vehicle without a gimbal: a nadir camera
STATUS_TEXT_FRESH_S = 2.0
MISSION_UPLOAD_S_PER_ITEM = 0.1  # the upload's bound beyond COMMAND_TIMEOUT_S, per waypoint
PARAM_SETTLE_S = 1.0  # wall seconds for PX4's modules to pick up a parameter change
# MAVSDK results that mean "nobody answered" rather than "the autopilot said no"
_SILENT_RESULTS = {"TIMEOUT", "NO_SYSTEM", "CONNECTION_ERROR"}
# MAVSDK flight-mode names -> the names every backend reports (PX4's short names)
_MODE_NAMES = {"RETURN_TO_LAUNCH": "RTL"}

class ScaledWallClock(Clock):
    """Wall time times ``speed``: the clock of a simulator running ``speed`` x real time.

    A sim autopilot at ``--speed 4`` moves four sim seconds per wall second; timestamping
    its telemetry (and timing hovers) on this clock keeps the ground side's filter and
    dwell times in the vehicle's own time, as PX4 SITL's speed factor does.
    """

    def __init__(self, speed: float):
        if not speed > 0:
            raise ValueError(f"speed must be positive, got {speed}")
        self.speed = float(speed)
        self._epoch: float | None = None

    def now(self) -> float:
        """Sim-rate seconds since this clock was first read."""
        wall = asyncio.get_running_loop().time()
        if self._epoch is None:
            self._epoch = wall
        return (wall - self._epoch) * self.speed

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(max(0.0, seconds) / self.speed)

    def at_monotonic(self, t_mono: float) -> float:
        return self.now() - (time.monotonic() - t_mono) * self.speed


class MavsdkVehicle(StreamingVehicle):
    """A PX4 autopilot (real, SITL, or ``aqr-fly sim serve``) reached through MAVSDK.

    Parameters
    ----------
    name : str
        The mission's name for the vehicle (used in every message).
    connection_url : str
        MAVSDK connection URL: ``udpin://0.0.0.0:14540`` (PX4 SITL, the built-in sim),
        ``serial:///dev/ttyACM0:57600`` (telemetry radio / USB), ``tcpout://host:5760``.
    origin : (lat deg, lon deg, alt m AMSL), optional
        Origin of the ENU frame the camera poses are given in (the field's origin
        corner); defaults to home.
    command_timeout_s : float
        Upper bound on any one command, s.
    detector : callable, optional
        ``detector(radius_m) -> plant indices``: a scout sensor, when the rehearsal
        supplies one (the built-in sim's ground truth); real vehicles have none.
    clock : Clock, optional
        ``WallClock`` (default; real vehicles, PX4 SITL at real time) or
        ``ScaledWallClock(speed)`` for a sim autopilot running faster than real time.
    """

    has_params = True
    altitude_drift_m = PX4_ALTITUDE_DRIFT_M  # the sim's MAVLink endpoint sets 0: ideal heights
    has_velocity_control = True
    has_trajectory_control = True
    has_fence_upload = True
    has_mission = True

    def __init__(
        self,
        name: str,
        connection_url: str,
        *,
        origin: tuple[float, float, float] | None = None,
        command_timeout_s: float = COMMAND_TIMEOUT_S,
        detector: Callable[[float], np.ndarray] | None = None,
        clock: Clock | None = None,
    ):
        self.name = name
        self.connection_url = connection_url
        self.clock = clock or WallClock()
        self.origin = origin
        self.command_timeout_s = command_timeout_s
        if detector is not None:
            # the executor senses through ``detect_positives`` only where the vehicle has it
            self.detect_positives = detector
        self._mavsdk: Mavsdk | None = None
        self._system: System | None = None
        self._tasks: list[asyncio.Task] = []
        # no attitude channel: the yaw is kept for the camera, the wind stays unknown
        self._streams = {
            k: TelemetryStream() for k in ("position", "velocity", "battery", "state", "gps")
        }
        self.home: Home | None = None
        self.health: telemetry.Health | None = None
        self.sysid: int | None = None
        self._armed = False
        self._in_air = False
        self._mode = "UNKNOWN"
        self._fix_type = 0
        self._satellites = 0
        self._hdop = math.nan
        self._last_fix: PositionFix | None = None
        self._yaw_deg = math.nan
        self._local_ned: tuple[float, float, float] | None = None  # PX4's local position, m
        self._local_offset = (0.0, 0.0, 0.0)  # local NED minus the trajectory's frame
        self._gimbal_id: int | None = None
        self._gimbal_controlled = False
        self._gimbal_pitch: tuple[float, float] | None = None  # (time, pitch deg) reported
        self._gimbal_commanded_at = -math.inf
        self._commanded_pitch_deg = FIXED_CAMERA_PITCH_DEG
        self._camera_id: int | None = None
        self._captures: asyncio.Queue | None = None
        self._noted: set[str] = set()
        self.status_texts: collections.deque[tuple[float, str]] = collections.deque(maxlen=50)
        self._fixed_camera = False
        self._state_heard: set[str] = set()  # armed, in-air, mode: each reported at least once
        self._lock: ConnectionLock | None = None
        self._mission_items = 0  # waypoints of the mission last uploaded

    # ------------------------------------------------------------- connection
    async def connect(self, timeout_s: float) -> None:
        route_mavsdk_logs()
        # before binding the port: a second aqr-fly on it would silently take the vehicle
        self._lock = lock_connection(self.connection_url, self.name)
        self._mavsdk = Mavsdk(
            Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        )
        try:
            await self._mavsdk.add_any_connection(self.connection_url)
        except MavsdkConnectionError as err:
            await self.close()
            raise VehicleError(
                f"{self.name}: cannot open connection {self.connection_url!r}: {err}"
            ) from None
        system = await self._mavsdk.first_autopilot(timeout_s)
        if system is None:
            await self.close()
            raise VehicleError(
                f"{self.name}: no autopilot heard on {self.connection_url} within {timeout_s:g} s "
                "(is PX4 or 'aqr-fly sim serve' running and sending to this address?)"
            )
        self._system = system
        self.sysid = await system.get_system_id()
        self.action = ActionAsync(system)
        self.telemetry = TelemetryAsync(system)
        self.gimbal = GimbalAsync(system)
        self.param = ParamAsync(system)
        self.offboard = OffboardAsync(system)
        self.geofence = GeofenceAsync(system)
        self.mission = MissionAsync(system)
        t = self.telemetry
        self._spawn("position", t.subscribe_position(), self._on_position)
        self._spawn("velocity", t.subscribe_velocity_ned(), self._on_velocity)
        self._spawn("local-position", t.subscribe_position_velocity_ned(), self._on_local)
        self._spawn("battery", t.subscribe_battery(), self._on_battery)
        self._spawn("gps-info", t.subscribe_gps_info(), self._on_gps_info)
        self._spawn("raw-gps", t.subscribe_raw_gps(), self._on_raw_gps)
        self._spawn("armed", t.subscribe_armed(), self._on_armed)
        self._spawn("in-air", t.subscribe_in_air(), self._on_in_air)
        self._spawn("flight-mode", t.subscribe_flight_mode(), self._on_flight_mode)
        self._spawn("attitude", t.subscribe_attitude_euler(), self._on_attitude)
        self._spawn("home", t.subscribe_home(), self._on_home)
        self._spawn("health", t.subscribe_health(), self._on_health)
        self._spawn("status-text", t.subscribe_status_text(), self._on_status_text)
        self._spawn("gimbal-list", self.gimbal.subscribe_gimbal_list(), self._on_gimbal_list)
        self._spawn("gimbal-attitude", self.gimbal.subscribe_attitude(), self._on_gimbal_attitude)
        self._tasks.append(
            asyncio.get_running_loop().create_task(
                self._state_heartbeat(), name=f"{self.name}-state"
            )
        )
        log.info("%s: connected to system %s on %s", self.name, self.sysid, self.connection_url)

    def _spawn(
        self, label: str, stream: AsyncIterator[Any], handler: Callable[[Any], None]
    ) -> None:
        async def consume() -> None:
            try:
                async for value in stream:
                    handler(value)
            except asyncio.CancelledError:
                raise
            except Exception as err:  # one broken stream must not take the others down
                log.warning("%s: telemetry stream %s ended: %s", self.name, label, err)
            finally:
                await stream.aclose()

        self._tasks.append(
            asyncio.get_running_loop().create_task(consume(), name=f"{self.name}-{label}")
        )

    # ------------------------------------------------------------- telemetry handlers
    def _on_position(self, p: telemetry.Position) -> None:
        if not math.isfinite(p.latitude_deg):
            return
        last = self._last_fix
        if last is not None and (last.lat_deg, last.lon_deg, last.alt_amsl_m) == (
            p.latitude_deg,
            p.longitude_deg,
            p.absolute_altitude_m,
        ):
            return  # the same estimate again carries no new information
        fix = PositionFix(
            self.clock.now(),
            p.latitude_deg,
            p.longitude_deg,
            p.absolute_altitude_m,
            p.relative_altitude_m,
        )
        self._last_fix = fix
        self._streams["position"].publish(fix)

    def _on_velocity(self, v: telemetry.VelocityNed) -> None:
        self._streams["velocity"].publish(
            Velocity(self.clock.now(), v.east_m_s, v.north_m_s, -v.down_m_s)
        )

    def _on_local(self, pv: telemetry.PositionVelocityNed) -> None:
        p = pv.position
        if math.isfinite(p.north_m) and math.isfinite(p.east_m) and math.isfinite(p.down_m):
            self._local_ned = (float(p.north_m), float(p.east_m), float(p.down_m))

    def _on_battery(self, b: telemetry.Battery) -> None:
        frac = b.remaining_percent / 100.0 if math.isfinite(b.remaining_percent) else math.nan
        self._streams["battery"].publish(BatteryState(self.clock.now(), frac, b.voltage_v))

    def _on_gps_info(self, g: telemetry.GpsInfo) -> None:
        self._fix_type, self._satellites = int(g.fix_type), int(g.num_satellites)
        self._streams["gps"].publish(
            GpsInfo(self.clock.now(), self._fix_type, self._satellites, self._hdop)
        )

    def _on_raw_gps(self, raw: telemetry.RawGps) -> None:
        self._hdop = float(raw.hdop)

    def _publish_state(self) -> None:
        # nothing until armed, in-air and mode have each been reported: a default
        # "disarmed, on the ground" would let a run command a vehicle already flying
        if len(self._state_heard) < 3:
            return
        self._streams["state"].publish(
            VehicleState(self.clock.now(), self._armed, self._in_air, self._mode)
        )

    def _on_armed(self, armed: bool) -> None:
        if armed != self._armed or "armed" not in self._state_heard:
            self._state_heard.add("armed")
            self._armed = bool(armed)
            self._publish_state()

    def _on_in_air(self, in_air: bool) -> None:
        if in_air != self._in_air or "in-air" not in self._state_heard:
            self._state_heard.add("in-air")
            self._in_air = bool(in_air)
            self._publish_state()

    def _on_flight_mode(self, mode: telemetry.FlightMode) -> None:
        name = _MODE_NAMES.get(mode.name, mode.name)
        if name != self._mode or "mode" not in self._state_heard:
            self._state_heard.add("mode")
            self._mode = name
            self._publish_state()

    def _on_attitude(self, euler: telemetry.EulerAngle) -> None:
        self._yaw_deg = float(euler.yaw_deg) % 360.0

    def _on_home(self, h: telemetry.Position) -> None:
        if math.isfinite(h.latitude_deg) and not (h.latitude_deg == 0 and h.longitude_deg == 0):
            self.home = Home(h.latitude_deg, h.longitude_deg, h.absolute_altitude_m)

    def _on_health(self, health: telemetry.Health) -> None:
        self.health = health

    def _on_status_text(self, st: telemetry.StatusText) -> None:
        self.status_texts.append((self.clock.now(), st.text))
        log.info("%s: autopilot says [%s] %s", self.name, st.type.name, st.text)

    def _on_gimbal_list(self, gimbals: gimbal.GimbalList) -> None:
        if gimbals.gimbals and self._gimbal_id is None and not self._fixed_camera:
            self._gimbal_id = int(gimbals.gimbals[0].gimbal_id)

    def _on_gimbal_attitude(self, att: gimbal.Attitude) -> None:
        if self._gimbal_id is not None and att.gimbal_id == self._gimbal_id:
            self._gimbal_pitch = (self.clock.now(), float(att.euler_angle_forward.pitch_deg))

    async def _state_heartbeat(self) -> None:
        """Republish the state every second, so a consumer that joins late learns it."""
        while True:
            await asyncio.sleep(STATE_PERIOD_S)
            self._publish_state()

    # ------------------------------------------------------------- readiness
    async def identity(self) -> dict[str, Any]:
        """What answered the connection: system id, autopilot and vehicle type (heartbeat)."""
        self._require_connection()
        autopilot = await self._system.autopilot_type()
        vehicle = await self._system.vehicle_type()
        return {"sysid": self.sysid, "autopilot": autopilot.name, "vehicle_type": vehicle.name}

    async def wait_ready(self, timeout_s: float) -> Home:
        self._require_connection()
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while True:
            missing = self._not_ready()
            if not missing:
                return self.home
            if missing == ["pre-arm checks failing"] and self._unfed_offboard_on_ground():
                # PX4 restores OFFBOARD on the ground after a failsafe landing ended an
                # offboard flight, and fails its pre-arm checks in it: Hold clears that
                self.mode_reset_from = self._mode
                log.warning("%s: on the ground in %s: commanding HOLD", self.name, self._mode)
                await self.hold()
            if loop.time() >= deadline:
                raise VehicleError(
                    f"{self.name} ({self.connection_url}): not ready after "
                    f"{timeout_s:g} s: {', '.join(missing)}"
                )
            await asyncio.sleep(0.1)

    def _unfed_offboard_on_ground(self) -> bool:
        return (
            self._mode == "OFFBOARD" and self.mode_reset_from is None
            and {"armed", "in-air"} <= self._state_heard and not self._armed and not self._in_air
        )

    def _not_ready(self) -> list[str]:
        missing = []
        if self._fix_type < 3:
            missing.append(f"no 3-D GPS fix (fix type {self._fix_type})")
        if self.home is None:
            missing.append("home position not set")
        h = self.health
        if h is None:
            missing.append("no health report yet")
        else:
            if not h.is_global_position_ok:
                missing.append("global position not OK")
            if not h.is_armable:
                missing.append("pre-arm checks failing")
        return missing

    def _require_connection(self) -> None:
        if self._system is None:
            raise VehicleError(f"{self.name}: not connected (call connect first)")

    # ------------------------------------------------------------- commands
    def _last_status_text(self) -> str:
        now = self.clock.now()
        recent = [text for t, text in self.status_texts if now - t <= STATUS_TEXT_FRESH_S]
        return f"; autopilot: {recent[-1]!r}" if recent else ""

    async def _command(
        self, action_name: str, call: Callable[[], Any], timeout_s: float | None = None
    ) -> Any:
        """Run one MAVSDK call, bounded in time, with MAVSDK's errors turned into ours."""

        self._require_connection()
        bound = self.command_timeout_s if timeout_s is None else timeout_s
        try:
            return await asyncio.wait_for(call(), bound)
        except asyncio.TimeoutError:
            raise CommandTimeout(
                f"{self.name}: {action_name}: no answer within "
                f"{bound:g} s on {self.connection_url}"
            ) from None
        except MavsdkError as err:
            result = getattr(err, "result", None)
            result_name = getattr(result, "name", str(err))
            text = self._last_status_text()
            if result_name in _SILENT_RESULTS:
                raise CommandTimeout(
                    f"{self.name}: {action_name}: no answer ({result_name}){text}"
                ) from None
            raise CommandRejected(
                f"{self.name}: {action_name} refused by the autopilot ({result_name}){text}"
            ) from None

    async def arm(self) -> None:
        await self._command("arm", lambda: self.action.arm())

    async def disarm(self) -> None:
        await self._command("disarm", lambda: self.action.disarm())

    async def takeoff(self, alt_rel_m: float) -> None:
        # PX4 climbs to MIS_TAKEOFF_ALT; MAVSDK sets that parameter for us. PX4's navigator
        # takes a parameter change up asynchronously: a takeoff right after the set once
        # climbed to the 2.5 m default on PX4 SITL, so give it a moment
        await self._command("takeoff altitude", lambda: self.action.set_takeoff_altitude(alt_rel_m))
        await asyncio.sleep(PARAM_SETTLE_S)
        await self._command("takeoff", lambda: self.action.takeoff())

    async def goto(self, lat_deg: float, lon_deg: float, alt_rel_m: float, yaw_deg: float) -> None:
        if self.home is None:
            raise VehicleError(f"{self.name}: goto before home is known (call wait_ready first)")
        alt_amsl = self.home.alt_amsl_m + alt_rel_m
        await self._command(
            "goto", lambda: self.action.goto_location(lat_deg, lon_deg, alt_amsl, yaw_deg)
        )

    async def set_speed(self, ground_speed_m_s: float) -> None:
        """Cruise speed of the following gotos (MAV_CMD_DO_CHANGE_SPEED)."""
        await self._command("set speed", lambda: self.action.set_current_speed(ground_speed_m_s))

    async def upload_fence(self, polygon: list[tuple[float, float]]) -> None:
        """The fence as one inclusion polygon (MAVLink fence protocol, PX4's geofence)."""
        fence = Polygon([Point(lat, lon) for lat, lon in polygon], FenceType.INCLUSION)
        data = GeofenceData(polygons=[fence], circles=[])
        await self._command("geofence upload", lambda: self.geofence.upload_geofence(data))

    async def upload_mission(self, waypoints: list[Waypoint]) -> None:
        """The waypoints as MAVSDK mission items (each a NAV_WAYPOINT, its speed a
        DO_CHANGE_SPEED after it); no return after the mission (aqr-fly commands the
        return itself). The autopilot's mission is cleared first: PX4 SITL kept refusing
        AUTO.MISSION ("Switching to Mission is currently not available") after the same
        mission was uploaded again, its feasibility check failed at boot against an
        earlier geofence and not re-run for an unchanged mission."""
        items = [
            MissionItem(
                latitude_deg=w.lat_deg,
                longitude_deg=w.lon_deg,
                relative_altitude_m=w.alt_rel_m,
                speed_m_s=w.speed_m_s,
                is_fly_through=w.hold_s <= 0.0,
                loiter_time_s=w.hold_s if w.hold_s > 0.0 else math.nan,
                acceptance_radius_m=w.acceptance_m,
            )
            for w in waypoints
        ]
        bound = self.command_timeout_s + MISSION_UPLOAD_S_PER_ITEM * len(items)
        self._mission_items = 0
        await self._command("mission clear", lambda: self.mission.clear_mission())
        await self._command(
            "mission upload", lambda: self.mission.upload_mission(MissionPlan(items)), bound
        )
        self._mission_items = len(items)

    async def start_mission(self) -> None:
        await self._command("mission start", lambda: self.mission.start_mission())

    async def mission_progress(self) -> AsyncIterator[int]:
        """MAVSDK's mission progress (MISSION_CURRENT, MISSION_ITEM_REACHED): its current
        item, which counts the items done; reports of another mission (a count other
        than the upload's) are left out."""
        self._require_connection()
        stream = self.mission.subscribe_mission_progress()
        try:
            async for p in stream:
                if self._mission_items and int(p.total) == self._mission_items:
                    yield int(p.current)
        finally:
            await stream.aclose()

    def _velocity_setpoint(self, east_m_s: float, north_m_s: float, up_m_s: float):
        # the heading held while flying: the last reported (no yawing along the route)
        yaw = self._yaw_deg if math.isfinite(self._yaw_deg) else 0.0
        return VelocityNedYaw(north_m_s, east_m_s, -up_m_s, yaw)

    async def start_velocity(self, east_m_s: float, north_m_s: float, up_m_s: float) -> None:
        """PX4 OFFBOARD velocity control; MAVSDK streams the last setpoint at 20 Hz."""
        sp = self._velocity_setpoint(east_m_s, north_m_s, up_m_s)
        await self._command("velocity setpoint", lambda: self.offboard.set_velocity_ned(sp))
        await self._command("offboard start", lambda: self.offboard.start())

    async def set_velocity(self, east_m_s: float, north_m_s: float, up_m_s: float) -> None:
        sp = self._velocity_setpoint(east_m_s, north_m_s, up_m_s)
        await self._command("velocity setpoint", lambda: self.offboard.set_velocity_ned(sp))

    async def stop_velocity(self) -> None:
        """Hold where the vehicle is (MAVSDK: offboard stop = HOLD), only if still in
        OFFBOARD: after a failsafe's RTL the stop would turn the return into a hover."""
        sp = self._velocity_setpoint(0.0, 0.0, 0.0)
        await self._command("velocity setpoint", lambda: self.offboard.set_velocity_ned(sp))
        if self._mode == "OFFBOARD":
            await self._command("offboard stop", lambda: self.offboard.stop())

    async def start_trajectory(
        self,
        position_enu: tuple[float, float, float],
        velocity_enu: tuple[float, float, float],
        accel_enu: tuple[float, float, float],
        here_enu: tuple[float, float, float],
    ) -> None:
        """PX4 OFFBOARD position control with velocity and acceleration fed forward
        (SET_POSITION_TARGET_LOCAL_NED), in PX4's local frame: offset from the caller's
        by where the vehicle is now in both (MAVSDK streams the last setpoint at 20 Hz)."""
        if self._local_ned is None:
            raise VehicleError(f"{self.name}: no local position reported yet (trajectory)")
        n, e, d = self._local_ned
        self._local_offset = (n - here_enu[1], e - here_enu[0], d + here_enu[2])
        await self.set_trajectory(position_enu, velocity_enu, accel_enu)
        await self._command("offboard start", lambda: self.offboard.start())

    async def set_trajectory(
        self,
        position_enu: tuple[float, float, float],
        velocity_enu: tuple[float, float, float],
        accel_enu: tuple[float, float, float],
    ) -> None:
        on, oe, od = self._local_offset
        yaw = self._yaw_deg if math.isfinite(self._yaw_deg) else 0.0
        pos = PositionNedYaw(position_enu[1] + on, position_enu[0] + oe, od - position_enu[2], yaw)
        vel = VelocityNedYaw(velocity_enu[1], velocity_enu[0], -velocity_enu[2], yaw)
        acc = AccelerationNed(accel_enu[1], accel_enu[0], -accel_enu[2])
        await self._command(
            "trajectory setpoint",
            lambda: self.offboard.set_position_velocity_acceleration_ned(pos, vel, acc),
        )

    async def get_param(self, name: str, integer: bool) -> float:
        get = self.param.get_param_int if integer else self.param.get_param_float
        return float(await self._command(f"read {name}", lambda: get(name)))

    async def set_param(self, name: str, value: float, integer: bool) -> None:
        if integer:
            await self._command(f"set {name}", lambda: self.param.set_param_int(name, int(value)))
        else:
            await self._command(f"set {name}", lambda: self.param.set_param_float(name, value))

    def fix_camera(self, pitch_deg: float) -> None:
        """No gimbal (PX4 SITL's SIH quad has none): frames carry the mount's pitch."""
        self._commanded_pitch_deg = float(pitch_deg)
        self._fixed_camera = True

    def library_log(self) -> list[dict]:
        """MAVSDK's log lines so far, counted by kind (one tally for the process)."""
        return TALLY.snapshot()

    async def hold(self) -> None:
        await self._command("hold", lambda: self.action.hold())

    async def return_to_launch(self) -> None:
        await self._command("return to launch", lambda: self.action.return_to_launch())

    async def land(self) -> None:
        await self._command("land", lambda: self.action.land())

    async def set_gimbal_pitch(self, pitch_deg: float) -> None:

        self._require_connection()
        if self._gimbal_id is None:
            await self._wait_for(lambda: self._gimbal_id is not None, GIMBAL_DISCOVERY_S)
        if self._gimbal_id is None:
            self._note_once(
                "no-gimbal",
                f"{self.name}: no gimbal found; the camera stays at {FIXED_CAMERA_PITCH_DEG:g} deg",
            )
            return
        if not self._gimbal_controlled:
            await self._command(
                "gimbal take control",
                lambda: self.gimbal.take_control(self._gimbal_id, ControlMode.PRIMARY),
            )
            self._gimbal_controlled = True
        await self._command(
            "gimbal pitch",
            lambda: self.gimbal.set_angles(
                self._gimbal_id, 0.0, pitch_deg, 0.0, GimbalMode.YAW_FOLLOW, SendMode.ONCE
            ),
        )
        self._commanded_pitch_deg = float(pitch_deg)
        self._gimbal_commanded_at = self.clock.now()

    async def capture_frame(self) -> CapturedFrame:
        """A pose-stamped frame, with the picture where the camera serves it over HTTP.

        Otherwise (no MAVLink camera, no URL, a download that fails) the frame is
        pose-only, said once per reason; ``meta['image_url']`` keeps what the camera gave.
        """
        self._require_connection()
        fix = self._last_fix
        if fix is None:
            raise VehicleError(f"{self.name}: capture before any position arrived")
        meta: dict[str, Any] = {"backend": "mavsdk", "sysid": self.sysid}
        image = None
        if self._camera_id is None:
            meta["camera"] = "none"
            if self._note_once(
                "no-camera",
                f"{self.name}: no MAVLink camera; frames carry the pose "
                "and projected labels, no image",
            ):
                meta["note"] = "vehicle has no MAVLink camera: frames hold no image"
        else:
            meta.update(await self._take_photo())
            image = await self._download(meta.get("image_url"), meta)
        # the gimbal's own report once it postdates our last command, else what we commanded
        pitch = self._commanded_pitch_deg
        reported = self._gimbal_pitch
        if reported and reported[0] > self._gimbal_commanded_at and math.isfinite(reported[1]):
            pitch = reported[1]
        east, north = self._enu(fix.lat_deg, fix.lon_deg)
        yaw = self._yaw_deg if math.isfinite(self._yaw_deg) else 0.0
        pose = CameraPoseStamp(east, north, fix.alt_rel_m, yaw, pitch)
        return CapturedFrame(
            self.clock.now(), fix.lat_deg, fix.lon_deg, fix.alt_rel_m, pose, image, meta=meta
        )

    async def _download(self, url: str | None, meta: dict[str, Any]) -> np.ndarray | None:
        """The photo at the capture info's HTTP URL, or None (pose-only, said once)."""
        if not is_http_url(url):
            if self._note_once(
                "no-image-url",
                f"{self.name}: the camera serves no HTTP image URL (got {url!r}); frames "
                "carry the pose and projected labels, the pictures stay on the camera",
            ):
                meta["note"] = "camera gives no HTTP image URL: frames hold no image"
            return None
        try:
            return await asyncio.to_thread(fetch_capture_image, url)
        except VehicleError as err:
            if self._note_once("download-failed", f"{self.name}: {err}; frames are pose-only"):
                meta["note"] = str(err)
            return None

    async def _take_photo(self) -> dict[str, Any]:
        await self._command("take photo", lambda: self.camera.take_photo(self._camera_id))
        try:
            info = await asyncio.wait_for(self._captures.get(), CAPTURE_WAIT_S)
        except asyncio.TimeoutError:
            return {
                "camera": self._camera_id,
                "image_url": None,
                "note": f"no CAMERA_IMAGE_CAPTURED within {CAPTURE_WAIT_S:g} s",
            }
        return {
            "camera": self._camera_id,
            "image_url": info.file_url or None,
            "capture_ok": bool(info.is_success),
        }

    async def enable_camera(self, timeout_s: float = 5.0) -> bool:
        """Look for a MAVLink camera (component 100+) and use it for ``capture_frame``."""

        self._require_connection()
        self.camera = CameraAsync(self._system)
        found: list[int] = []

        async def first_camera() -> None:
            async for cameras in self.camera.subscribe_camera_list():
                if cameras.cameras:
                    found.append(int(cameras.cameras[0].component_id))
                    return

        try:
            await asyncio.wait_for(first_camera(), timeout_s)
        except asyncio.TimeoutError:
            return False
        self._camera_id = found[0]
        self._captures = asyncio.Queue(maxsize=16)
        self._spawn("capture-info", self.camera.subscribe_capture_info(), self._on_capture_info)
        return True

    def _on_capture_info(self, info: camera.CaptureInfo) -> None:
        if self._captures.full():
            self._captures.get_nowait()
        self._captures.put_nowait(info)

    @property
    def yaw_deg(self) -> float:
        """The last reported heading (deg, 0 north, clockwise), NaN before any report."""
        return self._yaw_deg

    def _enu(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        origin = self.origin or (self.home.lat_deg, self.home.lon_deg, self.home.alt_amsl_m)
        e, n, _ = pymap3d.geodetic2enu(lat_deg, lon_deg, origin[2], *origin)
        return float(e), float(n)

    def last_enu(self) -> tuple[float, float] | None:
        """The last reported position in field ENU metres (east, north), or None."""
        fix = self._last_fix
        return None if fix is None else self._enu(fix.lat_deg, fix.lon_deg)

    def _note_once(self, key: str, message: str) -> bool:
        if key in self._noted:
            return False
        self._noted.add(key)
        log.warning("%s", message)
        return True

    async def _wait_for(self, predicate: Callable[[], bool], timeout_s: float) -> None:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while not predicate() and loop.time() < deadline:
            await asyncio.sleep(0.05)

    async def close(self) -> None:
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks.clear()
        if self._mavsdk is not None:
            self._mavsdk.destroy()
            self._mavsdk = None
        self._system = None
        if self._lock is not None:
            self._lock.release()
            self._lock = None

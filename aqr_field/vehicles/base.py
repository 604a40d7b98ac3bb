"""The one vehicle interface: the in-process sim, the MAVLink sim and MAVSDK all sit behind it.

Designed for a real autopilot: every command is asynchronous and may be rejected
(``CommandRejected``) or go unanswered (``CommandTimeout``); telemetry arrives as
streams, each consumed in its own task. Altitudes in commands are metres above
home; yaw is degrees, 0 = north, clockwise (as MAVLink uses); the gimbal pitch is
degrees, 0 = level, negative = down.
"""

from __future__ import annotations

import abc
import asyncio
import time
from collections.abc import AsyncIterator, Awaitable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from aqr_field.errors import VehicleError

TELEMETRY_QUEUE = 256  # values a stream subscriber may fall behind before losing the oldest


class Clock(abc.ABC):
    """Time as the vehicle lives it: simulated seconds in the sim, wall seconds in the field."""

    @abc.abstractmethod
    def now(self) -> float:
        """Seconds since an arbitrary epoch."""

    @abc.abstractmethod
    async def sleep(self, seconds: float) -> None:
        """Wait ``seconds`` of this clock's time."""

    async def pause_while(self, work: Awaitable[Any]) -> Any:
        """Await wall-clock work (frames being written) and return its result.

        A simulated clock stands still meanwhile, so the flight does not depend on the
        machine's speed; real time does not stop, so a wall clock just awaits.
        """
        return await work

    def at_monotonic(self, t_mono: float) -> float:
        """This clock's time at the wall-clock instant ``t_mono`` (``time.monotonic()``).

        For stamps taken off the event loop (a camera thread): wall clocks run at wall
        rate; a simulated clock stands still while such work is awaited (``pause_while``),
        so its override answers ``now()``.
        """
        return self.now() - (time.monotonic() - t_mono)


class WallClock(Clock):
    """The event loop's monotonic clock, for real vehicles and MAVLink peers."""

    def now(self) -> float:
        return asyncio.get_running_loop().time()

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(seconds)


@dataclass(frozen=True)
class PositionFix:
    """A global position as the autopilot reports it (its own estimate, or raw GPS)."""

    time_s: float
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    alt_rel_m: float


@dataclass(frozen=True)
class GpsInfo:
    """Fix quality: ``fix_type`` as MAVLink GPS_FIX_TYPE (3 = 3D fix)."""

    time_s: float
    fix_type: int
    num_satellites: int
    hdop: float = float("nan")


@dataclass(frozen=True)
class Velocity:
    """Ground velocity in ENU metres per second."""

    time_s: float
    east_m_s: float
    north_m_s: float
    up_m_s: float


@dataclass(frozen=True)
class BatteryState:
    time_s: float
    remaining_frac: float
    voltage_v: float = float("nan")


@dataclass(frozen=True)
class VehicleState:
    """Armed, in-air and flight mode (PX4 names: HOLD, TAKEOFF, MISSION, RTL, LAND, ...)."""

    time_s: float
    armed: bool
    in_air: bool
    flight_mode: str


@dataclass(frozen=True)
class Attitude:
    """Vehicle attitude, degrees: roll right-wing-down, pitch nose-up, yaw as everywhere."""

    time_s: float
    roll_deg: float
    pitch_deg: float
    yaw_deg: float


@dataclass(frozen=True)
class CameraPoseStamp:
    """Where the camera was when a frame was taken: ENU metres in the field frame + angles."""

    east_m: float
    north_m: float
    up_m: float
    yaw_deg: float
    pitch_deg: float


@dataclass
class CapturedFrame:
    """One camera frame. ``image`` is HxWx3 BGR uint8 when the vehicle delivers pixels.

    ``ground_truth_boxes`` is set only by simulators (labels from the true pose);
    real flights leave it ``None`` and labels are projected from the plant map and
    the filtered pose, marked as projected.
    """

    time_s: float
    lat_deg: float
    lon_deg: float
    alt_rel_m: float
    pose: CameraPoseStamp
    image: np.ndarray | None = None
    ground_truth_boxes: list | None = None
    meta: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Waypoint:
    """One item of an autopilot mission (PX4 AUTO.MISSION): a point at ``alt_rel_m`` above
    home, flown to at ``speed_m_s``. ``hold_s`` 0 is a fly-through waypoint (the autopilot
    turns onto the next leg once within ``acceptance_m``, without stopping); above 0 it
    stops there and holds that long."""

    lat_deg: float
    lon_deg: float
    alt_rel_m: float
    speed_m_s: float
    hold_s: float = 0.0
    acceptance_m: float = 2.0


@dataclass(frozen=True)
class Home:
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float


# PX4's EKF2 height (baro-aided) drifted 0.47 m over PX4 SITL's demo-sized mission
# (824.9 s armed; issue 22): the margin a PX4 vehicle's lowest orbit pass keeps
PX4_ALTITUDE_DRIFT_M = 0.5


class Vehicle(abc.ABC):
    """An autopilot we can command: ``vehicles.sim``, ``vehicles.mavsdk_backend``."""

    name: str
    clock: Clock
    # the mode ``wait_ready`` took the vehicle out of, on the ground, so that it could arm
    mode_reset_from: str | None = None
    # how far the autopilot's height estimate can drift over a flight, m: the lowest
    # orbit pass is lifted by it above ``safety.min_agl_m`` (``Mission.orbit_pass_heights``)
    altitude_drift_m: float = 0.0

    @abc.abstractmethod
    async def connect(self, timeout_s: float) -> None:
        """Reach the autopilot, or raise ``VehicleError`` naming it after ``timeout_s``."""

    @abc.abstractmethod
    async def wait_ready(self, timeout_s: float) -> Home:
        """Wait for a 3-D GPS fix, home set and armable; return home or raise ``VehicleError``."""

    @abc.abstractmethod
    async def arm(self) -> None: ...

    @abc.abstractmethod
    async def disarm(self) -> None: ...

    @abc.abstractmethod
    async def takeoff(self, alt_rel_m: float) -> None:
        """Command a takeoff to ``alt_rel_m`` above home; returns once the command is accepted."""

    @abc.abstractmethod
    async def goto(self, lat_deg: float, lon_deg: float, alt_rel_m: float, yaw_deg: float) -> None:
        """Command a reposition; returns once accepted. Arrival is watched through telemetry."""

    async def set_speed(self, ground_speed_m_s: float) -> None:
        """Cruise ground speed for the gotos that follow (MAV_CMD_DO_CHANGE_SPEED).

        Not abstract: a backend that cannot set it keeps the autopilot's own cruise speed.
        """
        return None

    # whether start_velocity / set_velocity / stop_velocity reach the autopilot (PX4 OFFBOARD)
    has_velocity_control = False
    # whether start_trajectory / set_trajectory do (position + velocity + acceleration)
    has_trajectory_control = False

    async def start_velocity(self, east_m_s: float, north_m_s: float, up_m_s: float) -> None:
        """Enter velocity control (PX4 OFFBOARD) flying this ENU velocity, m/s."""
        raise VehicleError(f"{self.name}: this backend takes no velocity setpoints")

    async def set_velocity(self, east_m_s: float, north_m_s: float, up_m_s: float) -> None:
        """A new ENU velocity setpoint, m/s, while in velocity control."""
        raise VehicleError(f"{self.name}: this backend takes no velocity setpoints")

    async def stop_velocity(self) -> None:
        """Leave velocity (or trajectory) control holding where the vehicle is, if it is
        still in it (never overriding a mode the autopilot or a failsafe has chosen since)."""
        raise VehicleError(f"{self.name}: this backend takes no velocity setpoints")

    async def start_trajectory(
        self,
        position_enu: tuple[float, float, float],
        velocity_enu: tuple[float, float, float],
        accel_enu: tuple[float, float, float],
        here_enu: tuple[float, float, float],
    ) -> None:
        """Enter offboard control (PX4 OFFBOARD) flying this setpoint: a position (m)
        with its velocity (m/s) and acceleration (m/s^2) fed forward, ENU, in the frame
        where the vehicle is now at ``here_enu`` (east, north, height above home)."""
        raise VehicleError(f"{self.name}: this backend takes no trajectory setpoints")

    async def set_trajectory(
        self,
        position_enu: tuple[float, float, float],
        velocity_enu: tuple[float, float, float],
        accel_enu: tuple[float, float, float],
    ) -> None:
        """A new trajectory setpoint, in the frame ``start_trajectory`` fixed."""
        raise VehicleError(f"{self.name}: this backend takes no trajectory setpoints")

    has_mission = False  # whether upload_mission / start_mission reach an autopilot's mission

    async def upload_mission(self, waypoints: list[Waypoint]) -> None:
        """Replace the autopilot's mission with ``waypoints`` (the mission protocol)."""
        raise VehicleError(f"{self.name}: this backend flies no autopilot missions")

    async def start_mission(self) -> None:
        """Fly the uploaded mission from its first waypoint (PX4 AUTO.MISSION)."""
        raise VehicleError(f"{self.name}: this backend flies no autopilot missions")

    def mission_progress(self) -> AsyncIterator[int]:
        """The uploaded mission's progress as it is reported: how many of its waypoints
        are done (reached, and held where they hold); the count of them at the end."""
        return _no_values()

    has_fence_upload = False  # whether upload_fence reaches an autopilot's geofence

    async def upload_fence(self, polygon: list[tuple[float, float]]) -> None:
        """Give the autopilot ``polygon`` ([(lat, lon), ...] deg) as its inclusion fence."""
        raise VehicleError(f"{self.name}: this backend keeps no autopilot geofence")

    has_params = False  # whether get_param / set_param reach an autopilot (PX4 names)

    async def get_param(self, name: str, integer: bool) -> float:
        """An autopilot parameter's value (INT32 when ``integer``, else REAL32)."""
        raise VehicleError(f"{self.name}: this backend has no autopilot parameters")

    async def set_param(self, name: str, value: float, integer: bool) -> None:
        raise VehicleError(f"{self.name}: this backend has no autopilot parameters")

    def fix_camera(self, pitch_deg: float) -> None:
        """The camera is fixed to the frame at ``pitch_deg`` (no gimbal): frames carry it."""
        raise VehicleError(f"{self.name}: this backend cannot model a fixed camera")

    def library_log(self) -> list[dict]:
        """The flight library's own log lines, counted by kind (``mavsdk_log``); none here."""
        return []

    @abc.abstractmethod
    async def set_gimbal_pitch(self, pitch_deg: float) -> None: ...

    @abc.abstractmethod
    async def capture_frame(self) -> CapturedFrame: ...

    @abc.abstractmethod
    async def hold(self) -> None: ...

    @abc.abstractmethod
    async def return_to_launch(self) -> None: ...

    @abc.abstractmethod
    async def land(self) -> None: ...

    @abc.abstractmethod
    async def close(self) -> None:
        """Stop telemetry tasks and release the connection."""

    # Telemetry streams: each yields values as they arrive; consume each in its own task.
    @abc.abstractmethod
    def position_stream(self) -> AsyncIterator[PositionFix]: ...

    @abc.abstractmethod
    def velocity_stream(self) -> AsyncIterator[Velocity]: ...

    @abc.abstractmethod
    def battery_stream(self) -> AsyncIterator[BatteryState]: ...

    @abc.abstractmethod
    def state_stream(self) -> AsyncIterator[VehicleState]: ...

    @abc.abstractmethod
    def gps_stream(self) -> AsyncIterator[GpsInfo]: ...

    def attitude_stream(self) -> AsyncIterator[Attitude]:
        """Attitude as it arrives (feeds the wind estimate). Not abstract: a backend
        without it yields nothing and the wind stays unknown."""
        return _no_values()


class TelemetryStream:
    """One telemetry channel fanned out to every subscriber, each through its own queue.

    Bounded: a subscriber that falls ``maxsize`` values behind loses the oldest (the
    newest position matters, and a slow consumer must not grow memory or stall the
    publisher, which runs in the backend's receive path).
    """

    def __init__(self, maxsize: int = TELEMETRY_QUEUE) -> None:
        self.maxsize = maxsize
        self.queues: list[asyncio.Queue] = []

    def publish(self, value: Any) -> None:
        for q in self.queues:
            if q.full():
                q.get_nowait()
            q.put_nowait(value)

    async def subscribe(self) -> AsyncIterator[Any]:
        q: asyncio.Queue = asyncio.Queue(self.maxsize)
        self.queues.append(q)
        try:
            while True:
                yield await q.get()
        finally:
            self.queues.remove(q)


class StreamingVehicle(Vehicle):
    """A backend that publishes its telemetry into ``TelemetryStream`` channels.

    Subclasses set ``self._streams`` (channel name -> stream); a channel they do not
    have yields nothing, as ``Vehicle.attitude_stream`` does.
    """

    _streams: dict[str, TelemetryStream]

    def _subscribe(self, channel: str) -> AsyncIterator[Any]:
        stream = self._streams.get(channel)
        return _no_values() if stream is None else stream.subscribe()

    def position_stream(self) -> AsyncIterator[PositionFix]:
        return self._subscribe("position")

    def velocity_stream(self) -> AsyncIterator[Velocity]:
        return self._subscribe("velocity")

    def battery_stream(self) -> AsyncIterator[BatteryState]:
        return self._subscribe("battery")

    def state_stream(self) -> AsyncIterator[VehicleState]:
        return self._subscribe("state")

    def gps_stream(self) -> AsyncIterator[GpsInfo]:
        return self._subscribe("gps")

    def attitude_stream(self) -> AsyncIterator[Attitude]:
        return self._subscribe("attitude")


async def _no_values() -> AsyncIterator:
    return
    yield  # an async generator that ends at once

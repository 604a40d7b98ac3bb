"""The in-process backend: ``Vehicle`` over a ``sim_backend.world.World`` on simulated time.

One ``SimWorldRunner`` owns the world and steps it in an asyncio task as fast as the
CPU allows, yielding to the event loop after every step: every task waiting on the
simulated clock or a telemetry stream runs before the next step, so the flight is a
lock-step simulation whose outcome does not depend on the machine's speed. Each
``SimVehicle`` is one drone of that world, reached over a simulated link that fault
injection (``SimFaults``) can make reject commands, swallow them (time-out) or go
silent (link loss; the drone's own PX4-like NAV_DLL_ACT then acts).
"""

from __future__ import annotations

import asyncio
import dataclasses
import heapq
import math
from collections.abc import Awaitable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from aqr_field.errors import CommandRejected, CommandTimeout, VehicleError
from aqr_field.field.camera import Camera, camera_extrinsics, project_plants
from aqr_field.vehicles.base import (
    Attitude,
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
)
from sim_backend.multirotor import CommandDenied, Multirotor
from sim_backend.renderer import render, visible_fractions
from sim_backend.world import World

COMMAND_LATENCY_S = 0.05  # simulated round trip of a COMMAND_LONG and its ACK
COMMAND_TIMEOUT_S = 1.5  # MAVSDK: 0.5 s per try, three tries
VELOCITY_PERIOD_S = 0.2  # velocity and attitude at 5 Hz, with the GPS
SLOW_PERIOD_S = 1.0  # battery, GPS info and the state heartbeat
BARO_SIGMA_M = 0.2
MAX_SIM_S = 6 * 3600.0  # a runaway guard: no mission flies six simulated hours
# A plant is labelled when at least this share of its silhouette is in sight (not covered
# by a nearer plant): a quarter of a bush is still a clear patch of canopy a detector
# can be asked to find, less is a sliver behind the target, and labelling it would teach
# the detector to fire on the plant in front (YOLO sets label what is visible).
MIN_VISIBLE_FRAC = 0.25
# Visibility is measured on a grid this wide (the camera's aspect), whatever the image
# size, so labels do not change with --image-size: a box over the 0.5 % area floor
# covers at least ~1,400 cells, so the share is good to well under 1 %.
VISIBILITY_WIDTH_PX = 960


def view_reach_m(camera: Camera, pose: CameraPoseStamp) -> float:
    """Ground distance (m) from below the camera beyond which no plant can be in the frame."""
    half_diag = math.degrees(
        math.atan(math.hypot(camera.width_px, camera.height_px) / 2 / camera.focal_px)
    )
    off_vertical = min(89.0, 90.0 - abs(pose.pitch_deg) + half_diag)
    return min(60.0, max(6.0, pose.up_m * math.tan(math.radians(off_vertical)) + 1.5))


def label_view(
    camera: Camera, pose: CameraPoseStamp, plants: Any, min_area_frac: float = 0.005
) -> tuple[list, list[int]]:
    """The simulator's labels of one view: boxes of the plants in sight, and the hidden ones.

    A plant is labelled when its box is over ``min_area_frac`` of the frame and at least
    ``MIN_VISIBLE_FRAC`` of its silhouette is not covered by nearer plants (measured at
    ``VISIBILITY_WIDTH_PX``, so labels do not change with the image size). The boxes'
    ``plant_id`` and the hidden ids index ``plants``.
    """
    R, t = camera_extrinsics(pose)
    scale = VISIBILITY_WIDTH_PX / camera.width_px
    K_vis = camera.intrinsics()
    K_vis[:2] *= scale
    share = visible_fractions(
        K_vis, R, t, VISIBILITY_WIDTH_PX, max(1, round(camera.height_px * scale)), plants
    )
    boxes, hidden = [], []
    for b in project_plants(camera, pose, plants, min_area_frac):
        (boxes if share[b.plant_id] >= MIN_VISIBLE_FRAC else hidden).append(b)
    return boxes, [b.plant_id for b in hidden]


@dataclass
class SimFaults:
    """What the simulated link does wrong.

    ``reject`` / ``time_out`` map a command name (``arm``, ``takeoff``, ``goto``,
    ``hold``, ``rtl``, ``land``, ``gimbal``, ``capture``) to how many of its next
    calls fail that way; ``link_loss`` lists ``(start_s, duration_s)`` windows of
    simulated time in which no telemetry arrives and no command is answered.
    """

    reject: dict[str, int] = field(default_factory=dict)
    time_out: dict[str, int] = field(default_factory=dict)
    link_loss: list[tuple[float, float]] = field(default_factory=list)

    def link_down(self, t_s: float) -> bool:
        return any(a <= t_s < a + d for a, d in self.link_loss)


class SimTimeClock(Clock):
    """The world's simulated clock; ``sleep`` returns when the world has stepped that far."""

    def __init__(self, world: World):
        self.world = world
        self._sleepers: list[tuple[float, int, asyncio.Future]] = []
        self._n = 0
        self.pauses: set[asyncio.Future] = set()

    def now(self) -> float:
        return self.world.clock.now()

    def at_monotonic(self, t_mono: float) -> float:
        return self.now()  # off-loop work is awaited with the world paused

    async def sleep(self, seconds: float) -> None:
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        self._n += 1
        heapq.heappush(self._sleepers, (self.now() + max(0.0, seconds), self._n, fut))
        await fut

    async def pause_while(self, work: Awaitable[Any]) -> Any:
        """Await wall-clock work (frames being written) with simulated time
        standing still, so what the flight does next does not depend on the machine's speed."""
        fut = asyncio.ensure_future(work)
        self.pauses.add(fut)
        try:
            return await fut
        finally:
            self.pauses.discard(fut)

    def wake_due(self) -> None:
        t = self.now() + 1e-9
        while self._sleepers and self._sleepers[0][0] <= t:
            fut = heapq.heappop(self._sleepers)[2]
            if not fut.done():
                fut.set_result(None)


class SimWorldRunner:
    """Steps one world on the event loop and feeds every ``SimVehicle`` of it."""

    def __init__(self, world: World, realtime_factor: float | None = None):
        self.world = world
        self.clock = SimTimeClock(world)
        self.vehicles: dict[str, SimVehicle] = {}
        self.realtime_factor = realtime_factor
        self._task: asyncio.Task | None = None
        self.steps = 0

    def vehicle(self, name: str, faults: SimFaults | None = None, **kwargs: Any) -> SimVehicle:
        v = SimVehicle(self, self.world.vehicles[name], faults or SimFaults(), **kwargs)
        self.vehicles[name] = v
        return v

    def start(self) -> None:
        if self._task is None:
            self._task = asyncio.get_running_loop().create_task(self._run(), name="sim-world")

    async def _run(self) -> None:
        dt = self.world.dt_s
        while self.world.clock.now() < MAX_SIM_S:
            paused = {f for f in self.clock.pauses if not f.done()}
            if paused:  # the flight waits on wall-clock work: the world waits with it
                await asyncio.wait(paused)
                continue
            t = self.world.step()
            self.steps += 1
            for v in self.vehicles.values():
                v._feed(t)
            self.clock.wake_due()
            # yield: every task the step woke runs before the next step
            await asyncio.sleep(0 if self.realtime_factor is None else dt / self.realtime_factor)

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None


class SimVehicle(StreamingVehicle):
    """One simulated drone behind the common vehicle interface.

    Its frames carry true labels: the camera's boxes of the plants in view, less those
    mostly hidden behind nearer plants (``MIN_VISIBLE_FRAC``; their ids are in
    ``meta["hidden_plants"]``), identical with or without pixels. With
    ``render_images`` the frame is drawn at the camera's size (``image_scale`` of it, or
    ``set_image_size``).
    """

    def __init__(
        self,
        runner: SimWorldRunner,
        drone: Multirotor,
        faults: SimFaults,
        camera: Any = None,
        render_images: bool = False,
        row_heading_deg: float = 0.0,
        image_scale: float = 1.0,
    ):
        self.runner = runner
        self.world = runner.world
        self.drone = drone
        self.name = drone.name
        self.clock = runner.clock
        self.faults = faults
        self.camera = camera
        self.render_images = render_images
        self.row_heading_deg = row_heading_deg
        if camera is not None and image_scale != 1.0:
            self.set_image_size(
                round(camera.width_px * image_scale), round(camera.height_px * image_scale)
            )
        self._connected = False
        self._streams = {
            k: TelemetryStream()
            for k in ("position", "velocity", "battery", "state", "gps", "attitude")
        }
        self._last_seq = -1
        self._next_velocity = 0.0
        self._next_slow = 0.0
        self._fixed_camera = False
        self._last_state: tuple | None = None
        self._rng = self.world.rng(200 + len(runner.vehicles))
        self._speed: float | None = None
        home = self.world.to_geodetic(*drone.home)
        self.home = Home(*home)

    # ------------------------------------------------------------- link
    def _link_down(self) -> bool:
        return self.faults.link_down(self.clock.now())

    def _feed(self, t: float) -> None:
        """Called by the runner after each step: heartbeat the drone and publish telemetry."""
        if not self._connected or self._link_down():
            return
        d = self.drone
        d.gcs_heartbeat(t)
        fix = d.last_gps
        if fix is not None and fix.seq != self._last_seq:
            self._last_seq = fix.seq
            if fix.fix_type >= 3:
                # horizontal: the raw receiver fix; vertical: the barometer-aided estimate,
                # as PX4's GLOBAL_POSITION_INT reports it (GPS altitude is the worst axis)
                up = d.pos[2] + float(self._rng.normal(0.0, BARO_SIGMA_M))
                lat, lon, alt = self.world.to_geodetic(fix.east_m, fix.north_m, up)
                self._streams["position"].publish(PositionFix(t, lat, lon, alt, up - d.home[2]))
        if t >= self._next_velocity:
            self._next_velocity = t + VELOCITY_PERIOD_S
            ve, vn, vu = d.velocity_estimate()
            noise = self._rng.normal(0.0, 0.03, 3)
            self._streams["velocity"].publish(
                Velocity(t, ve + noise[0], vn + noise[1], vu + noise[2])
            )
            roll, pitch = d.attitude_deg()
            self._streams["attitude"].publish(Attitude(t, roll, pitch, d.yaw_deg))
        state = (d.armed, d.in_air, d.mode)
        if t >= self._next_slow or state != self._last_state:
            self._last_state = state
            self._streams["state"].publish(VehicleState(t, *state))
        if t >= self._next_slow:
            self._next_slow = t + SLOW_PERIOD_S
            b = d.battery
            self._streams["battery"].publish(BatteryState(t, b.remaining_frac, b.voltage_v))
            g = d.last_gps
            self._streams["gps"].publish(
                GpsInfo(t, g.fix_type, g.num_satellites, g.hdop) if g else GpsInfo(t, 0, 0)
            )

    async def _command(self, name: str, action: Any) -> None:
        """Send one command over the simulated link: latency, then ACK, refusal or silence."""
        if not self._connected:
            raise VehicleError(f"{self.name}: not connected")
        await self.clock.sleep(COMMAND_LATENCY_S)
        if self._link_down() or self.faults.time_out.get(name, 0) > 0:
            if not self._link_down():
                self.faults.time_out[name] -= 1
            await self.clock.sleep(COMMAND_TIMEOUT_S - COMMAND_LATENCY_S)
            raise CommandTimeout(f"{self.name}: {name}: no answer within {COMMAND_TIMEOUT_S:g} s")
        if self.faults.reject.get(name, 0) > 0:
            self.faults.reject[name] -= 1
            raise CommandRejected(f"{self.name}: {name}: denied (injected fault)")
        try:
            action()
        except CommandDenied as err:
            raise CommandRejected(f"{self.name}: {err}") from None

    # ------------------------------------------------------------- Vehicle
    async def connect(self, timeout_s: float) -> None:
        self.runner.start()
        self._connected = True

    async def wait_ready(self, timeout_s: float) -> Home:
        deadline = self.clock.now() + timeout_s
        while True:
            g = self.drone.last_gps
            if not self._link_down() and g is not None and g.fix_type >= 3:
                return self.home
            if self.clock.now() >= deadline:
                raise VehicleError(f"{self.name}: no 3-D GPS fix within {timeout_s:g} s")
            await self.clock.sleep(0.2)

    async def arm(self) -> None:
        await self._command("arm", self.drone.arm)

    async def disarm(self) -> None:
        await self._command("disarm", self.drone.disarm)

    async def takeoff(self, alt_rel_m: float) -> None:
        await self._command("takeoff", lambda: self.drone.takeoff(alt_rel_m))

    async def goto(self, lat_deg: float, lon_deg: float, alt_rel_m: float, yaw_deg: float) -> None:
        e, n, _ = self.world.to_enu(lat_deg, lon_deg)
        up = self.drone.home[2] + alt_rel_m
        await self._command("goto", lambda: self.drone.goto(e, n, up, yaw_deg, self._speed))

    async def set_speed(self, ground_speed_m_s: float) -> None:
        def apply() -> None:
            self._speed = float(ground_speed_m_s)
            self.drone.speed_limit_m_s = min(self._speed, self.drone.limits.max_speed_m_s)

        await self._command("speed", apply)

    async def set_gimbal_pitch(self, pitch_deg: float) -> None:
        if self._fixed_camera:
            raise CommandRejected(f"{self.name}: gimbal: this vehicle has none (fixed camera)")
        await self._command("gimbal", lambda: self.drone.set_gimbal_pitch(pitch_deg))

    def fix_camera(self, pitch_deg: float) -> None:
        """A gimbal-less drone: the camera stays at ``pitch_deg``; gimbal commands are refused."""
        self.drone.set_gimbal_pitch(pitch_deg)
        self._fixed_camera = True

    async def hold(self) -> None:
        await self._command("hold", self.drone.hold)

    async def return_to_launch(self) -> None:
        await self._command("rtl", self.drone.return_to_launch)

    async def land(self) -> None:
        await self._command("land", self.drone.land)

    async def capture_frame(self) -> CapturedFrame:
        await self._command("capture", lambda: None)
        d = self.drone
        e, n, u = d.true_enu()
        pose = CameraPoseStamp(e, n, u, d.yaw_deg, d.gimbal_pitch_deg)
        lat, lon, _ = self.world.to_geodetic(e, n, u)
        boxes, image, meta = None, None, {"truth": True}
        plants = self.world.plants
        if self.camera is not None and plants is not None:
            boxes, meta["hidden_plants"], image = self._label_and_render(pose, plants)
        return CapturedFrame(self.clock.now(), lat, lon, u - d.home[2], pose, image, boxes, meta)

    def set_image_size(self, width_px: int, height_px: int) -> None:
        """Render at this size: a camera of the same horizontal FoV, square pixels.

        At the camera's 16:9 the labels are the same at every size (they are normalised);
        another aspect ratio is another vertical FoV, and the labels follow the image.
        """

        self.camera = Camera(int(width_px), int(height_px), self.camera.hfov_deg)

    def _label_and_render(self, pose: CameraPoseStamp, plants: Any):
        """Labels of the plants in sight, ids of those hidden, and the image (or None)."""

        near = self._plants_in_view(pose)
        view = plants.subset(near)
        boxes, hidden = label_view(self.camera, pose, view)
        boxes = [dataclasses.replace(b, plant_id=int(near[b.plant_id])) for b in boxes]
        hidden = [int(near[i]) for i in hidden]
        # one draw from the vehicle's stream per frame, drawn or not: the same flight
        # (telemetry noise) with or without images
        seed = int(self._rng.integers(2**63))
        if not self.render_images:
            return boxes, hidden, None
        R, t = camera_extrinsics(pose)
        cam = self.camera
        image = render(
            cam.intrinsics(), R, t, cam.width_px, cam.height_px, view, seed,
            row_heading_deg=self.row_heading_deg,
        )
        return boxes, hidden, image

    def _plants_in_view(self, pose: CameraPoseStamp) -> np.ndarray:
        """Plants close enough to appear in the frame (a cull before projection)."""
        reach = view_reach_m(self.camera, pose)
        return np.asarray(
            self.world.plants.query_radius(pose.east_m, pose.north_m, reach), dtype=int
        )

    async def close(self) -> None:
        self._connected = False

    # ------------------------------------------------------------- sim-only truth
    def truth(self) -> dict:
        """Ground truth for tests and the run summary; a real vehicle has none."""
        d = self.drone
        return {
            "enu": d.true_enu(),
            "distance_m": d.distance_m,
            "on_ground": d.on_ground,
            "armed": d.armed,
            "mode": d.mode,
            "battery": d.battery.remaining_frac,
        }

    def true_enu(self) -> tuple[float, float, float]:
        """Ground truth, for tests and the run summary; a real vehicle has none."""
        return self.drone.true_enu()

    def detect_positives(self, radius_m: float) -> np.ndarray:
        """The simulated scout sensor: indices of positive plants within ``radius_m`` (ground)."""
        idx = self.world.plants_within(self.name, radius_m)
        if idx.size == 0:
            return idx
        return idx[np.asarray(self.world.plants.positive)[idx]]

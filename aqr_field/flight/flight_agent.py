"""One vehicle under the executor's control: telemetry tasks, the filter, commands, failsafes.

Every telemetry stream is consumed in its own task and feeds the agent's view of its
vehicle: the Kalman filter (position from GPS, velocity from the autopilot), the
cell tracker, battery, mode and the link watch. Every command is retried
``command_retries`` times when refused or unanswered, then the agent aborts safely.
Every wait is bounded in the vehicle's own clock (simulated seconds in the sim).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import functools
import itertools
import math
import statistics
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any

from aqr_field.errors import CommandRejected, CommandTimeout, VehicleError
from aqr_field.field.geo import Geofence, GridMap
from aqr_field.flight.estimation import CellTracker, DragWindEstimator, PositionFilter
from aqr_field.flight.failsafe import (
    COM_LOW_BAT_ACT,
    GF_ACTION,
    NAV_DLL_ACT,
    SAFE_ABORT_SEQUENCE,
    LinkWatch,
    low_battery,
    return_energy_frac,
)
from aqr_field.flight.journal import Journal, TelemetryCsv
from aqr_field.mission import Mission
from aqr_field.perception.pose_history import PoseHistory
from aqr_field.planning.energy import FlightModel
from aqr_field.planning.path_follow import PathFollower
from aqr_field.planning.trajectory import PathTrajectory, TrajectorySetpoint
from aqr_field.vehicles.base import (
    BatteryState,
    GpsInfo,
    PositionFix,
    Vehicle,
    VehicleState,
    Velocity,
    Waypoint,
)

__all__ = ["CommandFailed", "FlightAgent", "FlightStuck", "MissionRefused"]

MONITOR_PERIOD_S = 0.5
FAILSAFE_PHASES = {"rtl": "return", "autopilot": "return (autopilot)"}
TELEMETRY_ROW_PERIOD_S = 1.0
WAIT_TICK_S = 0.1  # how often a wait for the vehicle (fly_to, follow_path) looks
SETTLE_SPEED_M_S = 0.3  # above the autopilot velocity's own error (about 0.1 m/s per axis)
SETTLE_FOR_S = 1.0
ALT_TOLERANCE_M = 1.0
# a return that has not come PROGRESS_M closer to home for NO_PROGRESS_S lands in place
NO_PROGRESS_S = 30.0
PROGRESS_M = 1.0
HOME_RADIUS_M = 3.0  # over home: the landing, not the return
LAND_BOUND_S = 60.0  # beyond the descent at the landing speed
LINK_SILENCE_S = 2.0  # wall seconds without telemetry before the link counts as lost
RESTING_FIXES = 20  # fixes at rest the ground's height above home is the median of
LAND_SPEED_M_S = 0.7  # PX4's MPC_LAND_SPEED
# after an outage, how long to wait for a state sent since (MAVSDK republishes it each
# wall second: 10 s of a 10x sim)
FRESH_STATE_WAIT_S = 15.0
# modes an autopilot enters on its own failsafes (NAV_DLL_ACT, COM_LOW_BAT_ACT, GF_ACTION)
AUTOPILOT_FAILSAFE_MODES = ("RTL", "LAND")
# aqr-fly's failsafes that leave the vehicle to the autopilot (or a pilot) to land
AUTOPILOT_OWNED_FAILSAFES = ("link_loss", "autopilot_failsafe", "pilot_takeover")
# modes a pilot (RC or another ground station) takes a vehicle into: never commanded from
# here, and any command of ours (a reposition) would take the vehicle back from the pilot
PILOT_MODES = ("POSCTL", "ALTCTL", "MANUAL", "STABILIZED", "ACRO", "RATTITUDE")
# velocity control left for a hold: watched this long for the autopilot's failsafe action
# (PX4 holds COM_FAIL_ACT_T, 5 s by default, before it) before the scout goes on
FAILSAFE_HOLD_WATCH_S = 8.0
# a mission waypoint that holds is held from this close to its point (its acceptance
# radius): the hold is a hover over the point, not the braking into it
HOLD_ACCEPT_M = 1.0


class CommandFailed(VehicleError):
    """A command failed every retry."""


class FlightStuck(VehicleError):
    """A wait passed its bound with nothing else ending it; the vehicle returns and lands."""


class MissionRefused(VehicleError):
    """The autopilot took no mission (upload or start refused or unanswered): nothing
    was flown, so the caller flies the route another way."""


class FlightAgent:
    """The executor's handle on one vehicle.

    Parameters
    ----------
    vehicle : Vehicle
    role : str
        ``scout``, ``capture`` or ``both``.
    mission : Mission
    grid : GridMap
    fence : Geofence
    journal : Journal
    telemetry : TelemetryCsv or None
    """

    def __init__(
        self,
        vehicle: Vehicle,
        role: str,
        mission: Mission,
        grid: GridMap,
        fence: Geofence,
        journal: Journal,
        telemetry: TelemetryCsv | None = None,
    ):
        self.vehicle = vehicle
        self.name = vehicle.name
        self.role = role
        self.mission = mission
        self.grid = grid
        self.fence = fence
        self.journal = journal
        self.telemetry = telemetry
        self.clock = vehicle.clock
        gps = mission.gps  # the mission's receiver, never the simulator's (sim:)
        self.filter = PositionFilter(gps.sigma_m or 1.0, gps.bias_sigma_m, gps.bias_tau_s)
        self.cells = CellTracker(grid)
        self.wind = DragWindEstimator()
        # telemetry gaps are wall-clock events (a loaded CPU, a radio): in a sim running
        # K x real time, 2 s of silence means 2 wall seconds, K x 2 of the vehicle's
        self.link = LinkWatch(
            lost_after_s=LINK_SILENCE_S * getattr(vehicle.clock, "speed", 1.0),
            timeout_s=mission.safety.link_loss_timeout_s,
        )
        self.retries = mission.safety.command_retries
        self.model = FlightModel.for_mission(mission)
        self.home_enu = (0.0, 0.0)
        self.last_fix: PositionFix | None = None
        self.last_gps_enu: tuple[float, float] | None = None
        self.alt_rel_m = 0.0
        self.velocity: Velocity | None = None
        self.battery: BatteryState | None = None
        self.battery_start: float | None = None  # at take-off
        self._battery_lowest = math.inf
        self.state: VehicleState | None = None
        self.gps_info: GpsInfo | None = None
        self.phase = "preflight"
        self.failsafe: str | None = None
        self.faults: list[dict] = []
        self.distance_m = 0.0
        self.mission_task: asyncio.Task | None = None
        self._safe_task: asyncio.Task | None = None
        self._reclaim_task: asyncio.Task | None = None
        self._tasks: list[asyncio.Task] = []
        self._link_lost = False
        self._slow_since: float | None = None
        self._speed: float | None = None
        self.attitude: Any = None
        self.poses = PoseHistory()  # filtered pose per fix, for pairing camera frames
        self._next_row = 0.0
        self.returning = False  # an RTL was accepted: the return watch runs
        self.escalation: str | None = None
        self._progress: tuple[float, float] | None = None  # (best distance home, since)
        self._left_fence_from_inside = False
        self.notify: Callable[[str], None] = print  # the executor's operator channel
        # relative altitude the vehicle reports resting on the ground (home can sit below it)
        self._resting_alts: collections.deque[float] = collections.deque(maxlen=RESTING_FIXES)
        self.ground_rel_m = 0.0
        self.landing_attempted = False
        self.fixed_pitch_deg: float | None = None  # a camera fixed to the frame (no gimbal)
        # armed by this run, then disarmed: the vehicle's flight is over; nothing in this
        # run arms it again (an autopilot's failsafe landing ends the mission, SPEC)
        self._armed_by_us = False
        self._seen_armed = False
        self.flight_over: str | None = None
        # preflight found the vehicle free (not flying, not armed by another program):
        # until then nothing is commanded or written to it, not even a last landing
        self.owned = False

    # ------------------------------------------------------------- lifecycle
    async def start(self, timeout_s: float = 30.0) -> None:
        """Connect, wait for a fix and home, and start consuming telemetry."""
        await self.vehicle.connect(timeout_s)
        home = await self.vehicle.wait_ready(timeout_s)
        e, n, _ = self.grid.geodetic_to_enu(home.lat_deg, home.lon_deg)
        self.home_enu = (float(e), float(n))
        self.journal.write(
            "ready",
            vehicle=self.name,
            time_s=self.clock.now(),
            home={"lat": home.lat_deg, "lon": home.lon_deg, "enu": self.home_enu},
        )
        if self.vehicle.mode_reset_from is not None:
            self.journal.write("mode_reset", vehicle=self.name, time_s=self.clock.now(),
                               mode=self.vehicle.mode_reset_from, to="HOLD")
            self.notify(f"{self.name}: was in {self.vehicle.mode_reset_from} on the ground "
                        "(an earlier flight's); commanded HOLD so that it can arm")
        v = self.vehicle
        for name, stream, handler in (
            ("position", v.position_stream, self._on_fix),
            ("velocity", v.velocity_stream, self._on_velocity),
            ("battery", v.battery_stream, self._on_battery),
            ("state", v.state_stream, self._on_state),
            ("gps", v.gps_stream, self._on_gps),
        ):
            self._tasks.append(
                asyncio.create_task(self._consume(stream, handler), name=f"{self.name}-{name}")
            )
        attitude = getattr(v, "attitude_stream", None)
        if attitude is not None:
            self._tasks.append(
                asyncio.create_task(
                    self._consume(attitude, self._on_attitude), name=f"{self.name}-attitude"
                )
            )
        self._tasks.append(asyncio.create_task(self._monitor(), name=f"{self.name}-monitor"))
        # the first fix, battery reading and armed / in-air / mode state, bounded: no
        # command goes out before the vehicle has said whether it is already flying
        deadline = self.clock.now() + timeout_s
        while self._missing_telemetry() and self.clock.now() < deadline:
            await self.clock.sleep(0.1)
        if missing := self._missing_telemetry():
            raise VehicleError(
                f"{self.name}: no {' or '.join(missing)} telemetry within {timeout_s:g} s"
            )

    def _missing_telemetry(self) -> list[str]:
        wanted = {
            "position": self.last_fix,
            "battery": self.battery,
            "armed/in-air/mode": self.state,
        }
        return [name for name, value in wanted.items() if value is None]

    async def stop(self) -> None:
        tasks = self._tasks + [t for t in (self._reclaim_task,) if t is not None]
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        self._tasks.clear()
        await self.vehicle.close()

    # ------------------------------------------------------------- telemetry
    async def _consume(self, stream: Callable[[], Any], handler: Callable[[Any], None]) -> None:
        async for value in stream():
            try:
                handler(value)
            except Exception as err:  # one bad sample must not end the stream's task
                self.journal.write(
                    "telemetry_error",
                    vehicle=self.name,
                    handler=handler.__name__,
                    error=f"{type(err).__name__}: {err}",
                    time_s=self.clock.now(),
                )

    def _heard(self, t_s: float) -> None:
        """Telemetry arrived: whichever stream is first after an outage ends it.

        (Position and velocity arrive in their own tasks, in no fixed order; an outage
        ended by a velocity sample once left the agent believing the link was still
        down, frozen in a link-loss hold that nothing ended.)
        """
        if self.link.heard(t_s) or self._link_lost:
            self.journal.write("link_restored", vehicle=self.name, time_s=t_s)
            self._link_lost = False

    def _on_fix(self, fix: PositionFix) -> None:
        self._heard(fix.time_s)
        e, n, _ = self.grid.geodetic_to_enu(fix.lat_deg, fix.lon_deg)
        e, n = float(e), float(n)
        before = self.filter.position()
        result = self.filter.update_gps(fix.time_s, e, n)
        if not result.accepted:
            self.journal.write(
                "gps_rejected",
                vehicle=self.name,
                time_s=fix.time_s,
                mahalanobis=round(result.mahalanobis, 2),
                raw_enu=[e, n],
            )
        elif result.reset and self.filter.resets:
            self.journal.write(
                "filter_reset",
                vehicle=self.name,
                time_s=fix.time_s,
                reason=f"no fix for {result.gap_s:.0f} s: reset to the autopilot's fix"
                if result.gap_s else "GPS rejected for too long (EKF2-style reset to GPS)",
            )
        after = self.filter.position()
        if self.last_fix is not None and self.state is not None and self.state.in_air:
            self.distance_m += math.hypot(after[0] - before[0], after[1] - before[1])
        # altitude: a short low-pass of the GPS relative altitude
        k = 0.3 if self.last_fix is not None else 1.0
        self.alt_rel_m += k * (fix.alt_rel_m - self.alt_rel_m)
        if self.state is not None and not self.state.in_air:
            self._resting_alts.append(fix.alt_rel_m)
        self.last_fix = fix
        self.last_gps_enu = (e, n)
        self.cells.update(*after)
        self.poses.add(fix.time_s, after[0], after[1], self.alt_rel_m, self.yaw_deg)

    def _on_velocity(self, vel: Velocity) -> None:
        self._heard(vel.time_s)
        self.velocity = vel
        self.filter.update_velocity(vel.time_s, vel.east_m_s, vel.north_m_s)

    def _on_battery(self, b: BatteryState) -> None:
        self.battery = b
        if self.battery_start is not None and math.isfinite(b.remaining_frac) and self.airborne:
            self._battery_lowest = min(self._battery_lowest, b.remaining_frac)

    def _start_battery_count(self) -> None:
        """Battery used counts from take-off (PX4 SITL refills its battery on disarm)."""
        b = self.battery
        if self.battery_start is None and b is not None and math.isfinite(b.remaining_frac):
            self.battery_start = self._battery_lowest = b.remaining_frac

    @property
    def battery_used_frac(self) -> float | None:
        """Charge used since take-off: start minus the lowest reading while up, never < 0."""
        if self.battery_start is None:
            return None
        return max(0.0, self.battery_start - self._battery_lowest)

    def _on_state(self, s: VehicleState) -> None:
        before = self.state
        if before is None or (s.armed, s.in_air, s.flight_mode) != (
            before.armed,
            before.in_air,
            before.flight_mode,
        ):
            self.journal.write(
                "vehicle_state",
                vehicle=self.name,
                time_s=s.time_s,
                armed=s.armed,
                in_air=s.in_air,
                mode=s.flight_mode,
            )
        self.state = s
        # (a state sent before the arm was acknowledged still says disarmed: not a landing)
        self._seen_armed = self._seen_armed or (self._armed_by_us and s.armed)
        if self._seen_armed and not s.armed and not s.in_air and self.flight_over is None:
            self._disarmed(s)

    def _disarmed(self, s: VehicleState) -> None:
        """The vehicle this run armed is down and disarmed: its flight is over for this run.

        Where aqr-fly did not land it (no return, landing or failsafe of its own under
        way), the autopilot did, on a failsafe it owns (PX4 then shows the mode it had
        before, OFFBOARD after an offboard flight, as if nothing happened): the mission
        task stops here, and the vehicle is never armed again in this run.
        """
        ours = self.phase in ("return", "landed") or self.landing_attempted or (
            self.failsafe not in (None, *AUTOPILOT_OWNED_FAILSAFES))
        self.flight_over = "landed by aqr-fly" if ours else "landed by the autopilot"
        if ours:
            return
        self.journal.write(
            "autopilot_landed", vehicle=self.name, time_s=s.time_s, mode=s.flight_mode,
            phase=self.phase, failsafe=self.failsafe, enu=list(self.position),
        )
        self.notify(
            f"{self.name}: the autopilot landed and disarmed the vehicle on its own during "
            f"the {self.phase} phase (it reports {s.flight_mode}): its mission is over, "
            "it is not armed again in this run"
        )
        if self.failsafe is None:
            self.trigger(
                "autopilot_landed",
                "follow",
                f"landed and disarmed by the autopilot during the {self.phase} phase "
                f"(mode {s.flight_mode}); never armed again in this run",
            )

    def _on_gps(self, g: GpsInfo) -> None:
        if g.fix_type < 3 and (self.gps_info is None or self.gps_info.fix_type >= 3):
            self.journal.write(
                "gps_fix_lost", vehicle=self.name, time_s=g.time_s, fix_type=g.fix_type
            )
        self.gps_info = g

    def _on_attitude(self, att: Any) -> None:
        self.attitude = att
        if self.velocity is not None:
            self.wind.update(
                att.time_s,
                self.velocity.east_m_s,
                self.velocity.north_m_s,
                att.roll_deg,
                att.pitch_deg,
                att.yaw_deg,
            )

    # ------------------------------------------------------------- views
    @property
    def position(self) -> tuple[float, float]:
        """Filtered ENU (east, north), metres, now."""
        return self.filter.position(self.clock.now())

    @property
    def yaw_deg(self) -> float:
        """The vehicle's heading (deg, 0 north, clockwise), or NaN before any report."""
        if self.attitude is not None:
            return float(self.attitude.yaw_deg)
        return float(getattr(self.vehicle, "yaw_deg", math.nan))

    @property
    def cell(self) -> tuple[int, int] | None:
        return self.cells.cell

    @property
    def in_air(self) -> bool:
        return bool(self.state and self.state.in_air)

    @property
    def airborne(self) -> bool:
        """Armed, or in the air: not yet safely down and disarmed."""
        return bool(self.state and (self.state.in_air or self.state.armed))

    @property
    def link_lost(self) -> bool:
        return self._link_lost

    def distance_home_m(self) -> float:
        e, n = self.position
        return math.hypot(e - self.home_enu[0], n - self.home_enu[1])

    # ------------------------------------------------------------- commands
    async def command(self, name: str, call: Callable[[], Awaitable[None]]) -> None:
        """Send a command, retrying ``command_retries`` times; ``CommandFailed`` after that."""
        last: Exception | None = None
        for attempt in range(self.retries + 1):
            try:
                await call()
                if attempt:
                    self.journal.write(
                        "command_ok",
                        vehicle=self.name,
                        command=name,
                        attempt=attempt + 1,
                        time_s=self.clock.now(),
                    )
                return
            except (CommandRejected, CommandTimeout) as err:
                last = err
                kind = "rejected" if isinstance(err, CommandRejected) else "timeout"
                self.journal.write(
                    "command_failed",
                    vehicle=self.name,
                    command=name,
                    attempt=attempt + 1,
                    kind=kind,
                    error=str(err),
                    time_s=self.clock.now(),
                )
                self._fault(f"command_{kind}", command=name)
                await self.clock.sleep(0.5)
        raise CommandFailed(f"{self.name}: {name} failed after {self.retries + 1} tries: {last}")

    async def command_value(self, name: str, call: Callable[[], Awaitable[Any]]) -> Any:
        """``command`` for a call that answers with a value (a captured frame)."""
        box: list[Any] = []

        async def run() -> None:
            box.append(await call())

        await self.command(name, run)
        return box[-1]

    async def goto_enu(self, e: float, n: float, alt_rel_m: float, yaw_deg: float) -> None:
        lat, lon, _ = self.grid.enu_to_geodetic(e, n, 0.0)
        await self.command(
            "goto", lambda: self.vehicle.goto(float(lat), float(lon), alt_rel_m, yaw_deg)
        )

    async def fly_to(
        self,
        e: float,
        n: float,
        alt_rel_m: float,
        yaw_deg: float = float("nan"),
        tol_m: float = 1.5,
        speed_m_s: float | None = None,
        stop: bool = True,
        aim_beyond_m: float = 0.0,
    ) -> bool:
        """Go to an ENU point and wait (bounded) until there; False if the wait timed out.

        Arrival: the filtered position within ``tol_m`` and the altitude close, or the
        vehicle settled (speed under 0.3 m/s for 1 s) after the least time the leg
        can take: GPS bias can hold the filtered position a metre or two off a point
        the autopilot has reached, and the autopilot knows when it is there. With
        ``stop=False`` (the scout passing through cells) being close is enough.

        ``aim_beyond_m`` (with ``stop=False``): command a point that far beyond this one
        along the leg, and arrive on passing it. An autopilot decelerates into every
        reposition target (PX4 SITL averaged 2.4 m/s of a 5 m/s cruise over cell
        centres 8-10 m apart); aiming past the point by the braking distance keeps it
        at cruise speed through the point.
        """
        if not self.fence.contains_enu(e, n, alt_rel_m):
            raise VehicleError(
                f"{self.name}: refusing a goto outside the geofence "
                f"({e:.1f}, {n:.1f}, {alt_rel_m:.1f} m)"
            )
        speed = speed_m_s or self.mission.speeds.cruise_m_s
        if speed != self._speed:
            await self.command("speed", lambda: self.vehicle.set_speed(speed))
            self._speed = speed
        pe, pn = self.position
        d = math.hypot(e - pe, n - pn)
        ue, un = ((e - pe) / d, (n - pn) / d) if d > 1e-6 else (0.0, 0.0)
        ae, an = e + ue * aim_beyond_m, n + un * aim_beyond_m
        aiming = aim_beyond_m > 0 and not stop and d > 1e-6
        if not aiming or not self.fence.contains_enu(ae, an, alt_rel_m):
            ae, an, aiming = e, n, False  # a point to stop at, or no room beyond it
        await self.goto_enu(ae, an, alt_rel_m, yaw_deg)
        dz = abs(alt_rel_m - self.alt_rel_m)
        climb = self.mission.speeds.climb_m_s
        min_time = max(d / speed, dz / climb) * 0.8
        timeout = max(d / speed, dz / climb) * 2.5 + 20.0
        t0 = self.clock.now()
        outage = 0.0
        self._slow_since = None
        while True:
            await self.clock.sleep(WAIT_TICK_S)
            now = self.clock.now()
            if self._link_lost:
                outage = self._held_for_link(
                    outage, [e, n, alt_rel_m], f"on the way to ({e:.1f}, {n:.1f}) m"
                )
                continue
            pe, pn = self.position
            passed = (
                aiming
                and (pe - e) * ue + (pn - n) * un >= 0.0
                and abs((pe - e) * un - (pn - n) * ue) < tol_m
            )
            close = (
                (math.hypot(e - pe, n - pn) < tol_m or passed)
                and abs(alt_rel_m - self.alt_rel_m) < ALT_TOLERANCE_M
            )
            v = self.velocity
            speed_now = math.sqrt(v.east_m_s**2 + v.north_m_s**2 + v.up_m_s**2) if v else 1.0
            if speed_now < SETTLE_SPEED_M_S:
                self._slow_since = self._slow_since if self._slow_since is not None else now
            else:
                self._slow_since = None
            settled = self._slow_since is not None and now - self._slow_since >= SETTLE_FOR_S
            if (close and (not stop or speed_now < 0.5)) or (settled and now - t0 >= min_time):
                return True
            if now - t0 - outage > timeout:
                self.journal.write(
                    "arrival_timeout", vehicle=self.name, target=[e, n, alt_rel_m], time_s=now
                )
                self._fault("arrival_timeout")
                return False

    async def follow_path(
        self,
        points: list[tuple[float, float]],
        alt_rel_m: float,
        speed_m_s: float,
        trajectory: bool = False,
        dwell_s: list[float] | None = None,
    ) -> AsyncIterator[int]:
        """Fly ``points`` (ENU; the first is where the vehicle is) as velocity setpoints
        (``planning.path_follow``), or with ``trajectory`` as position + velocity +
        acceleration setpoints along the time-parametrised path
        (``planning.trajectory``; ``dwell_s``, one per point, the time it holds stopped
        at each, staying in OFFBOARD), stopping at the last; yields each vertex index as it
        is passed (a dwell's once held). The vehicle holds at the end. Bounded as
        ``fly_to``: a path not done in 2.5 x its planned time + 20 s ends (journalled
        ``arrival_timeout``) with the vertices left unyielded; so does the autopilot
        leaving velocity control for a hold (PX4's offboard-loss failsafe) that it does
        not turn into an RTL or LAND within ``FAILSAFE_HOLD_WATCH_S``. An RTL or LAND the
        autopilot chose is waited out here (the agent's monitor follows it and cancels
        the mission task)."""
        for e, n in points[1:]:
            if not self.fence.contains_enu(e, n, alt_rel_m):
                raise VehicleError(
                    f"{self.name}: refusing a path outside the geofence "
                    f"({e:.1f}, {n:.1f}, {alt_rel_m:.1f} m)"
                )
        follower: PathFollower | PathTrajectory
        if trajectory:
            follower = PathTrajectory(points, speed_m_s, alt_rel_m, dwell_s=dwell_s)
            timeout = follower.duration_s * 2.5 + 20.0
            sp = follower.setpoint(0.0)
            # where the vehicle is by the autopilot's own estimate (its fix), the frame
            # its local position shares; the filtered position can sit a metre off it
            here = (*(self.last_gps_enu or self.position), self.alt_rel_m)
            await self.command(
                "offboard",
                lambda: self.vehicle.start_trajectory(*_trajectory_args(sp), here_enu=here),
            )
        else:
            follower = PathFollower(points, speed_m_s, alt_rel_m, self.mission.speeds.climb_m_s)
            timeout = follower.total_m / speed_m_s * 2.5 + 20.0
            c = follower.command(*self.position, self.alt_rel_m)
            await self.command(
                "offboard", lambda: self.vehicle.start_velocity(c.east_m_s, c.north_m_s, c.up_m_s)
            )
        t0, outage, yielded, entered = self.clock.now(), 0.0, 1, False
        left_at: float | None = None
        last = t0
        try:
            while True:
                await self.clock.sleep(WAIT_TICK_S)
                now = self.clock.now()
                # the reference time waits out a link outage, a hold and a late loop
                dt, last = now - last, now
                if self._link_lost:
                    outage = self._held_for_link(
                        outage, [*points[-1], alt_rel_m], "on the scout's path"
                    )
                    continue
                mode = self.state.flight_mode if self.state is not None else ""
                entered = entered or mode == "OFFBOARD"
                # an RTL or LAND of the autopilot's own: the monitor follows it. A hold is
                # watched a while first: PX4 holds COM_FAIL_ACT_T before a failsafe's action
                own_failsafe = entered and mode in AUTOPILOT_FAILSAFE_MODES
                held = entered and mode != "OFFBOARD" and not own_failsafe
                left_at = (left_at or now) if held else None
                left = left_at is not None and now - left_at > FAILSAFE_HOLD_WATCH_S
                if held and not left:
                    continue
                if left or now - t0 - outage > timeout:
                    self.journal.write("arrival_timeout", vehicle=self.name, mode=mode,
                                       target=[*points[-1], alt_rel_m], path=True, time_s=now)
                    self._fault("arrival_timeout")
                    return
                if own_failsafe:
                    continue
                if isinstance(follower, PathTrajectory):
                    v = self.velocity
                    speed = math.hypot(v.east_m_s, v.north_m_s) if v else math.inf
                    c = follower.command(*self.position, dt, speed, self.last_gps_enu)
                    kind = "trajectory"
                    send = functools.partial(self.vehicle.set_trajectory, *_trajectory_args(c))
                else:
                    c = follower.command(*self.position, self.alt_rel_m)
                    kind = "velocity"
                    send = functools.partial(
                        self.vehicle.set_velocity, c.east_m_s, c.north_m_s, c.up_m_s
                    )
                while yielded < c.passed:
                    yield yielded
                    yielded += 1
                if c.done:
                    return
                await self.command(kind, send)  # the setpoint's kind names it in the journal
        finally:
            if self.failsafe is None:
                await self.command("hold", self.vehicle.stop_velocity)
            else:  # a failsafe's commands own the vehicle: no mode change, a zero setpoint
                # only, so that no stale velocity is streamed if OFFBOARD came back
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(self.vehicle.set_velocity(0.0, 0.0, 0.0), 2.0)

    async def fly_mission(
        self,
        points: list[tuple[float, float]],
        holds_s: list[float],
        alt_rel_m: float,
        speed_m_s: float,
        acceptance_m: float,
    ) -> AsyncIterator[int]:
        """Fly ``points`` (ENU; the first is where the vehicle is) as the autopilot's own
        mission (PX4 AUTO.MISSION): a waypoint per point after the first, fly-through
        where its ``holds_s`` is 0 (turning within ``acceptance_m``), else stopping to hold
        that long (held from ``HOLD_ACCEPT_M`` of it); yields each vertex
        index as the autopilot reports its waypoint done. ``MissionRefused`` (before
        anything flew) when the upload or the start is refused or unanswered, tried once:
        a PX4 whose mission storage is dead refuses every retry too. Bounded as
        ``follow_path``: a mission not done in 2.5 x its cruise time and holds + 20 s
        ends (``arrival_timeout``), as does a hold that no RTL or LAND of the autopilot's
        own follows within ``FAILSAFE_HOLD_WATCH_S``; an RTL or LAND the autopilot chose
        is waited out here (the monitor follows it and cancels the mission task). The
        vehicle holds at the end, unless a failsafe owns it."""
        for e, n in points[1:]:
            if not self.fence.contains_enu(e, n, alt_rel_m):
                raise VehicleError(
                    f"{self.name}: refusing a mission outside the geofence "
                    f"({e:.1f}, {n:.1f}, {alt_rel_m:.1f} m)"
                )
        waypoints = []
        for (e, n), hold in zip(points[1:], holds_s, strict=True):
            lat, lon, _ = self.grid.enu_to_geodetic(e, n, 0.0)
            radius = min(acceptance_m, HOLD_ACCEPT_M) if hold > 0 else acceptance_m
            waypoints.append(Waypoint(float(lat), float(lon), alt_rel_m, speed_m_s, hold, radius))
        length = sum(math.dist(a, b) for a, b in itertools.pairwise(points))
        timeout = (length / speed_m_s + sum(holds_s)) * 2.5 + 20.0
        done = [0]  # waypoints the autopilot reports done

        async def progress() -> None:
            async for n in self.vehicle.mission_progress():
                done[0] = max(done[0], min(n, len(waypoints)))

        watch = asyncio.create_task(progress(), name=f"{self.name}-mission-progress")
        started = False
        try:
            try:
                t_up = self.clock.now()
                await self.vehicle.upload_mission(waypoints)
                self.journal.write("mission_uploaded", vehicle=self.name,
                                   waypoints=len(waypoints), upload_s=round(
                                       self.clock.now() - t_up, 2), time_s=self.clock.now())
                await self.vehicle.start_mission()
            except (CommandRejected, CommandTimeout, VehicleError) as err:
                raise MissionRefused(str(err)) from None
            started = True
            self._speed = speed_m_s  # the mission's speed item set the autopilot's cruise
            hold_limit = self.link_hold_limit_s()
            t0, outage, yielded, entered = self.clock.now(), 0.0, 1, False
            left_at: float | None = None
            while True:
                await self.clock.sleep(0.1)
                now = self.clock.now()
                if self._link_lost:
                    # the autopilot flies its mission on without us; the link watch decides
                    outage += 0.1
                    if outage > hold_limit:
                        raise FlightStuck(
                            f"{self.name}: link lost for {outage:.0f} s in the scout's "
                            "mission and no failsafe ended it; aborting"
                        )
                    continue
                mode = self.state.flight_mode if self.state is not None else ""
                entered = entered or mode == "MISSION"
                if entered:
                    while yielded <= done[0]:
                        yield yielded
                        yielded += 1
                    if yielded > len(waypoints):
                        return
                own_failsafe = entered and mode in AUTOPILOT_FAILSAFE_MODES
                held = entered and mode != "MISSION" and not own_failsafe
                left_at = (left_at or now) if held else None
                left = left_at is not None and now - left_at > FAILSAFE_HOLD_WATCH_S
                if left or now - t0 - outage > timeout:
                    self.journal.write("arrival_timeout", vehicle=self.name, mode=mode,
                                       target=[*points[-1], alt_rel_m], mission=True,
                                       waypoints_done=done[0], time_s=now)
                    self._fault("arrival_timeout")
                    return
        finally:
            watch.cancel()
            await asyncio.gather(watch, return_exceptions=True)
            if started and self.failsafe is None and self.state is not None and self.state.in_air:
                await self.command("hold", self.vehicle.hold)

    async def takeoff(self, alt_rel_m: float) -> None:
        self.phase = "takeoff"
        self._start_battery_count()
        if self.in_air:  # a resumed run meets a vehicle still flying (loitering or returning)
            self.journal.write(
                "already_airborne",
                vehicle=self.name,
                time_s=self.clock.now(),
                mode=self.state.flight_mode,
                alt_rel_m=round(self.alt_rel_m, 2),
            )
            self._armed_by_us = True  # this run flies it from here: its disarm ends it
            return
        if self.flight_over is not None:
            raise VehicleError(
                f"{self.name}: {self.flight_over} earlier in this run: not arming it again "
                "(start a new run, or --resume, to fly it again)"
            )
        await self.command("arm", self.vehicle.arm)
        self._armed_by_us = True
        self.journal.write("armed", vehicle=self.name, time_s=self.clock.now())
        self._measure_ground()
        await self.command("takeoff", lambda: self.vehicle.takeoff(alt_rel_m))
        bound_s = alt_rel_m / self.mission.speeds.climb_m_s * 3 + 20.0
        deadline = self.clock.now() + bound_s
        while True:
            await self.clock.sleep(0.2)
            s = self.state
            if (
                s is not None
                and s.in_air
                and s.flight_mode != "TAKEOFF"
                and (self.alt_rel_m > alt_rel_m - ALT_TOLERANCE_M)
            ):
                break
            if self.clock.now() >= deadline:
                # e.g. PX4 climbing only to its own MIS_TAKEOFF_ALT: never start a mission
                # below the altitude it was planned for
                raise FlightStuck(
                    f"{self.name}: takeoff did not reach {alt_rel_m:g} m within {bound_s:.0f} s "
                    f"(at {self.alt_rel_m:.1f} m, mode {s.flight_mode if s else 'unknown'})"
                )
        self.journal.write(
            "takeoff_done",
            vehicle=self.name,
            time_s=self.clock.now(),
            alt_rel_m=round(self.alt_rel_m, 2),
        )

    def _measure_ground(self) -> None:
        """The ground's height above home, from the fixes at rest just before take-off.

        Never below 0: a home above the ground only makes every pass higher, and GPS
        height noise must not lower one.
        """
        samples = list(self._resting_alts)
        self.ground_rel_m = max(0.0, statistics.median(samples)) if samples else 0.0
        self.journal.write(
            "ground_offset",
            vehicle=self.name,
            time_s=self.clock.now(),
            ground_rel_m=round(self.ground_rel_m, 3),
            samples=len(samples),
        )

    def rel_alt_for_agl(self, agl_m: float) -> float:
        """The relative (above-home) altitude to command for ``agl_m`` above the ground."""
        return self.ground_rel_m + agl_m

    async def wait_landed(self, timeout_s: float) -> bool:
        """Wait until disarmed on the ground (or ``timeout_s``); True if it landed."""
        deadline = self.clock.now() + timeout_s
        while self.clock.now() < deadline:
            s = self.state
            if s is not None and not s.in_air and not s.armed and not self._link_lost:
                return True
            await self.clock.sleep(0.5)
        return False

    def _held_for_link(self, held_s: float, target: list[float], where: str) -> float:
        """One tick more of a wait (``fly_to``, ``follow_path``) held for a lost link: the
        vehicle holds, and the link watch decides (its failsafe cancels the wait after the
        mission's link-loss timeout); past ``link_hold_limit_s`` nothing did, and the wait
        is journalled ``wait_stuck`` and ends in ``FlightStuck``. Returns the time held."""
        held_s += WAIT_TICK_S
        if held_s > self.link_hold_limit_s():
            self.journal.write("wait_stuck", vehicle=self.name, wait="link-loss hold",
                               target=target, held_s=round(held_s, 1), time_s=self.clock.now())
            raise FlightStuck(f"{self.name}: link lost for {held_s:.0f} s {where} and no "
                              "failsafe ended the hold; aborting")
        return held_s

    def link_hold_limit_s(self) -> float:
        """Longest a wait may hold for a lost link: the mission's link-loss timeout, the
        watch's own detection delay and two monitor periods (then something is stuck)."""
        return self.link.timeout_s + self.link.lost_after_s + 2 * MONITOR_PERIOD_S

    def _returning(self) -> None:
        """An RTL was accepted: from here the return watch decides (``_watch_return``)."""
        self.returning = True
        self._progress = None
        self._left_fence_from_inside = self.fence.contains_enu(*self.position)

    async def _land_after_timeout(self) -> bool:
        """The return outlasted its bound: land in place (GF_ACTION land), bounded."""
        self.escalate("return_timeout", f"not landed after {self.return_timeout_s():.0f} s")
        return await self.wait_landed(self.alt_rel_m / LAND_SPEED_M_S + LAND_BOUND_S)

    def return_timeout_s(self) -> float:
        sp = self.mission.speeds
        return 2.5 * (self.distance_home_m() / sp.cruise_m_s + 30.0 / 0.7) + 60.0

    async def return_and_land(self) -> bool:
        self.phase = "return"
        self.journal.write("phase", vehicle=self.name, phase="return", time_s=self.clock.now())
        await self.command("rtl", self.vehicle.return_to_launch)
        self._returning()
        landed = await self.wait_landed(self.return_timeout_s())
        if not landed:
            landed = await self._land_after_timeout()
        self.phase = "landed" if landed else "return"
        self.journal.write(
            "landed" if landed else "landing_timeout",
            vehicle=self.name,
            time_s=self.clock.now(),
            enu=list(self.position),
        )
        return landed

    # ------------------------------------------------------------- failsafes
    def _fault(self, kind: str, **data: Any) -> None:
        self.faults.append({"kind": kind, "time_s": self.clock.now(), **data})

    def trigger(self, name: str, action: str, detail: str) -> None:
        """Raise failsafe ``name``: stop the mission task and run ``action`` (bounded)."""
        if self.failsafe is not None:
            return
        self.failsafe = name
        self.journal.write(
            "failsafe",
            vehicle=self.name,
            failsafe=name,
            action=action,
            detail=detail,
            time_s=self.clock.now(),
            phase=self.phase,
        )
        if name != "link_loss":  # a link loss was recorded when the link went
            self._fault(name, action=action)
        # what the vehicle does now, for the live view and the telemetry's phase column
        self.phase = FAILSAFE_PHASES.get(action, action)
        if self.mission_task is not None and not self.mission_task.done():
            self.mission_task.cancel()
        self._safe_task = asyncio.create_task(self._safe_action(action), name=f"{self.name}-safe")

    async def _safe_action(self, action: str) -> None:
        """Run a failsafe's action. Link lost (``autopilot``): the vehicle acts on its own
        (NAV_DLL_ACT, set at preflight) until the link is back, then the return is
        commanded from here (a frozen or misconfigured autopilot may have done nothing).
        An action whose every command failed (the link down meanwhile, most often) is
        tried once more when the link is up."""
        if action == "autopilot":
            if not await self._recommand_after_outage():
                return
            action = "rtl"
        if action == "follow":  # the autopilot's own failsafe (RTL or LAND) is under way
            return
        order = list(SAFE_ABORT_SEQUENCE)
        if action in order:
            order = order[order.index(action) :]
        elif action == "disarm":  # still on the ground; if it lifted meanwhile, land
            order = ["disarm", "land"]
        # none obeyed, or only the hold (most often the link dropped meanwhile): a
        # hovering vehicle is not safe yet, so the return once more when the link is up
        if await self._first_obeyed(order) in (None, "hold") and action != "disarm":
            if await self._recommand_after_outage():
                await self._first_obeyed(order)

    async def _recommand_after_outage(self) -> bool:
        """Wait for the link; True (journalled) if the vehicle is still up and not landing."""
        if not await self._link_back(self.return_timeout_s() + self.link.timeout_s):
            return False
        s = self.state
        if not s.in_air or s.flight_mode == "LAND":
            return False  # down already, or landing: nothing to add
        self.journal.write(
            "failsafe_recommand",
            vehicle=self.name,
            failsafe=self.failsafe,
            action="rtl",
            mode=s.flight_mode,
            alt_rel_m=round(self.alt_rel_m, 2),
            time_s=self.clock.now(),
        )
        return True

    async def _first_obeyed(self, order: list[str]) -> str | None:
        """Command each action of ``order`` in turn until one is accepted; its name, or
        None if none was (``landed``: nothing to command, the vehicle is down)."""
        for name in order:
            if name != "disarm" and self.state is not None and not self.state.in_air:
                self.journal.write(
                    "safe_action_skipped",
                    vehicle=self.name,
                    action=name,
                    detail="the vehicle is on the ground",
                    time_s=self.clock.now(),
                )
                return "landed"
            call = {
                "rtl": self.vehicle.return_to_launch,
                "land": self.vehicle.land,
                "hold": self.vehicle.hold,
                "disarm": self.vehicle.disarm,
            }[name]
            try:
                await self.command(name, call)
                self.journal.write(
                    "safe_action", vehicle=self.name, action=name, time_s=self.clock.now()
                )
                if name == "rtl":
                    self._returning()
                return name
            except Exception as err:  # noqa: BLE001 - the next, gentler action still runs
                self.journal.write(
                    "safe_action_failed",
                    vehicle=self.name,
                    action=name,
                    error=f"{type(err).__name__}: {err}",
                    time_s=self.clock.now(),
                )
        return None

    async def _link_back(self, bound_s: float) -> bool:
        """Wait (bounded) for the link, then for a vehicle state sent after it came back."""
        deadline = self.clock.now() + bound_s
        while self._link_lost and self.clock.now() < deadline:
            await self.clock.sleep(0.5)
        if self._link_lost:
            return False
        back = self.clock.now()
        fresh_by = back + FRESH_STATE_WAIT_S
        while self.state.time_s <= back and self.clock.now() < fresh_by:
            await self.clock.sleep(0.2)
        return True

    async def last_landing_attempt(self) -> bool:
        """The flight is over but the vehicle is still up: land it where it is, and if even
        that fails, say so loudly (journal and operator), never silently."""
        self.landing_attempted = True
        s = self.state
        self.journal.write(
            "last_landing_attempt",
            vehicle=self.name,
            time_s=self.clock.now(),
            mode=s.flight_mode if s else None,
            in_air=bool(s and s.in_air),
            alt_rel_m=round(self.alt_rel_m, 2),
        )
        in_air = bool(s and s.in_air)
        name, call = ("land", self.vehicle.land) if in_air else ("disarm", self.vehicle.disarm)
        try:
            await self.command(name, call)
        except CommandFailed as err:
            self.journal.write(
                "safe_action_failed",
                vehicle=self.name,
                action=name,
                error=str(err),
                time_s=self.clock.now(),
            )
        if await self.wait_landed(max(self.alt_rel_m, 0.0) / LAND_SPEED_M_S + 30.0):
            self.phase = "landed"
            self.journal.write(
                "landed",
                vehicle=self.name,
                time_s=self.clock.now(),
                enu=list(self.position),
                after="last landing attempt",
            )
            return True
        s = self.state
        where = (
            f"{'IN THE AIR' if s and s.in_air else 'ARMED'} at {self.alt_rel_m:.1f} m, "
            f"mode {s.flight_mode if s else 'unknown'}"
            + (", link lost" if self._link_lost else "")
        )
        self.journal.write(
            "left_airborne",
            vehicle=self.name,
            time_s=self.clock.now(),
            detail=where,
            enu=list(self.position),
        )
        self.notify(
            f"!!! {self.name} is STILL {where}: aqr-fly could not land it. "
            "Take control now (RC or QGroundControl) !!!"
        )
        return False

    async def finish_failsafe(self) -> bool:
        """After a failsafe: wait for its action, then for the landing (bounded)."""
        if self._safe_task is not None:
            await self._safe_task
        landed = await self.wait_landed(self.return_timeout_s() + self.link.timeout_s)
        if not landed and not self._link_lost:
            landed = await self._land_after_timeout()
        self.phase = "landed" if landed else f"failsafe:{self.failsafe}"
        self.journal.write(
            "landed" if landed else "landing_timeout",
            vehicle=self.name,
            time_s=self.clock.now(),
            enu=list(self.position),
            after_failsafe=self.failsafe,
        )
        return landed

    async def _monitor(self) -> None:
        """Failsafe checks every 0.5 s; a check that raises is journalled, never fatal."""
        while True:
            await self.clock.sleep(MONITOR_PERIOD_S)
            try:
                self._check(self.clock.now())
            except Exception as err:  # the watchdog must outlive any one bad sample
                self.journal.write(
                    "monitor_error",
                    vehicle=self.name,
                    time_s=self.clock.now(),
                    error=f"{type(err).__name__}: {err}",
                )

    def _check(self, now: float) -> None:
        safety, battery = self.mission.safety, self.mission.battery
        verdict = self.link.check(now)
        if verdict == "lost" and not self._link_lost:
            self._link_lost = True
            self.journal.write(
                "link_lost",
                vehicle=self.name,
                time_s=now,
                last_heard_s=self.link.last_heard_s,
                timeout_s=safety.link_loss_timeout_s,
            )
            self._fault("link_loss")  # the failsafe that may follow is the same fault
        elif verdict == "timeout" and self.in_air and self.failsafe is None:
            self.trigger(
                "link_loss",
                "autopilot",
                f"no telemetry for {safety.link_loss_timeout_s:g} s: the vehicle "
                f"returns on its own (NAV_DLL_ACT = {NAV_DLL_ACT}, set at preflight); "
                "the return is commanded again when the link is back",
            )
        if self.telemetry is not None and now >= self._next_row:
            self._next_row = now + TELEMETRY_ROW_PERIOD_S
            self._telemetry_row(now)
        if self._link_lost or not self.in_air:
            return
        if self.failsafe is not None and self.state.flight_mode == "OFFBOARD":
            self._out_of_offboard(now)
        if self.returning:
            self._watch_return(now)
            return
        if self.failsafe is not None or self.phase in ("return", "landed"):
            return  # (from arming on, the take-off climb included)
        mode = self.state.flight_mode
        if mode in AUTOPILOT_FAILSAFE_MODES:
            # not commanded by us (our own returns set a failsafe or the return phase first):
            # the autopilot's own failsafe; follow it to the ground, do not fight it
            self.trigger(
                "autopilot_failsafe",
                "follow",
                f"the autopilot switched to {mode} on its own during the {self.phase} phase",
            )
            return
        if mode in PILOT_MODES:
            self.trigger(
                "pilot_takeover",
                "follow",
                f"switched to {mode} during the {self.phase} phase (a pilot or another "
                "ground station): no more commands from aqr-fly; the pilot lands it",
            )
            return
        e, n = self.position
        if not self.fence.contains_enu(e, n, self.alt_rel_m):
            self.trigger(
                "geofence",
                GF_ACTION.lower(),
                f"filtered position ({e:.1f}, {n:.1f}) m, {self.alt_rel_m:.1f} m "
                f"is outside the fence (GF_ACTION = {GF_ACTION})",
            )
            return
        if self.battery is not None:
            need = return_energy_frac(
                self.model, self.distance_home_m(), self.alt_rel_m, self.mission.altitudes.scout_m
            )
            if low_battery(self.battery.remaining_frac, battery.reserve_frac, need):
                self.trigger(
                    "low_battery",
                    COM_LOW_BAT_ACT.lower(),
                    f"{self.battery.remaining_frac:.0%} left, the return needs "
                    f"{need:.0%} and the reserve is {battery.reserve_frac:.0%} "
                    f"(COM_LOW_BAT_ACT = {COM_LOW_BAT_ACT})",
                )

    def _out_of_offboard(self, now: float) -> None:
        """A failsafe is under way, yet the vehicle flies velocity setpoints (an offboard
        start still in MAVSDK's hands when the failsafe cancelled the scout): the return
        is commanded again, and again while OFFBOARD persists."""
        if self._reclaim_task is not None and not self._reclaim_task.done():
            return
        self.journal.write("failsafe_recommand", vehicle=self.name, failsafe=self.failsafe,
                           action="rtl", mode="OFFBOARD", alt_rel_m=round(self.alt_rel_m, 2),
                           time_s=now)
        self._reclaim_task = asyncio.create_task(
            self._first_obeyed(["rtl", "land"]), name=f"{self.name}-out-of-offboard"
        )

    def _watch_return(self, now: float) -> None:
        """GF_ACTION land: a return that cannot make progress home, or that leaves the
        fence it started inside, lands where it is (the wind is beyond the airframe)."""
        if self.escalation is not None:
            return
        d = self.distance_home_m()
        v = self.velocity
        if d < HOME_RADIUS_M or self._progress is None or d < self._progress[0] - PROGRESS_M:
            self._progress = (d, now)
            return
        if v is not None and abs(v.up_m_s) > 0.3:  # the RTL climb (or a descent) is progress
            self._progress = (self._progress[0], now)
            return
        e, n = self.position
        if self._left_fence_from_inside and not self.fence.contains_enu(e, n):
            self.escalate(
                "left_fence", f"left the fence at ({e:.1f}, {n:.1f}) m on the way home"
            )
        elif now - self._progress[1] > NO_PROGRESS_S:
            self.escalate(
                "no_progress",
                f"{d:.0f} m from home, no closer by {PROGRESS_M:g} m in {NO_PROGRESS_S:g} s",
            )

    def escalate(self, reason: str, detail: str) -> None:
        """From return to landing in place (PX4 ``GF_ACTION`` = land), journalled, once."""
        if self.escalation is not None:
            return
        self.escalation = reason
        self.journal.write(
            "failsafe_escalation",
            vehicle=self.name,
            reason=reason,
            action="land",
            detail=f"{detail}: landing in place (GF_ACTION = land)",
            enu=list(self.position),
            time_s=self.clock.now(),
        )
        self._fault(f"escalation_{reason}", action="land")
        self._tasks.append(
            asyncio.create_task(self._safe_action("land"), name=f"{self.name}-land")
        )

    def _telemetry_row(self, now: float) -> None:
        fix = self.last_fix
        e, n = self.position
        truth = getattr(self.vehicle, "true_enu", None)
        te, tn = truth()[:2] if truth is not None else (float("nan"), float("nan"))
        ge, gn = self.last_gps_enu or (float("nan"), float("nan"))
        w = self.wind.wind or (float("nan"), float("nan"))
        s = self.state
        self.telemetry.row(
            time_s=now,
            vehicle=self.name,
            mode=s.flight_mode if s else "",
            armed=s.armed if s else "",
            in_air=s.in_air if s else "",
            lat=fix.lat_deg if fix else float("nan"),
            lon=fix.lon_deg if fix else float("nan"),
            alt_rel_m=self.alt_rel_m,
            gps_e_m=ge,
            gps_n_m=gn,
            filt_e_m=e,
            filt_n_m=n,
            filt_sigma_m=self.filter.position_sigma_m,
            true_e_m=te,
            true_n_m=tn,
            cell="" if self.cell is None else f"{self.cell[0]},{self.cell[1]}",
            battery_frac=self.battery.remaining_frac if self.battery else float("nan"),
            wind_e_m_s=w[0],
            wind_n_m_s=w[1],
            phase=self.phase,
        )


def _trajectory_args(
    sp: TrajectorySetpoint,
) -> tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]:
    """A trajectory setpoint as the vehicle API's (position, velocity, acceleration)."""
    return (
        (sp.east_m, sp.north_m, sp.up_m),
        (sp.east_m_s, sp.north_m_s, sp.up_m_s),
        (sp.east_m_s2, sp.north_m_s2, 0.0),
    )

"""One battery and time model for the capture planner, ``aqr-fly check`` and the failsafes.

Battery: a fraction of a full charge drained per second aloft,

    rate = (1 / capacity_s) * (1 + K_AIR * (v_air / 10 m/s)^2 + K_CLIMB * max(v_up, 0) / 2 m/s)

(``capacity_s`` is the mission's hover endurance, ``battery.capacity_min``), with the air
speed from the ground speed and the mission's wind (mean and gusts); on the ground,
armed, a tenth of the hover rate. Time: straight legs at the commanded speed plus a fixed
cost per waypoint for braking and settling (``STOP_S`` where the flight stops,
``PASS_S`` where it passes through, as the scout does), ``FRAME_S`` per frame (gimbal,
yaw settle, trigger) and the vertical legs at the climb / descent / landing speeds.

The drain's form is the simulator's battery (``sim_backend.battery``); every constant
below was fitted by least squares to what the built-in simulator flies, by
``benchmarks/fit_flight_model.py`` (4 missions on the demo's field at seeds 300-306,
winds 0-6 m/s, gusts 0.5-2.5 m/s, 12- and 15-min batteries: 2,658 one-second windows
aloft, 486 stopped legs, 240 legs flown through, 237 frames, 8 take-offs and landings).
The battery terms come out as the simulator's own (0.300, 0.302); the wind's share of the
air speed's mean square as 1.0 for the mean wind and 1.8 for the gust sigma (the gusts
blow in two axes: 2 in theory). The time constants are what a piece takes beyond its
motion at the commanded speed (residual RMS: 1.7 s per stopped leg, 0.6 s per leg flown
through and per frame, 0.06 s per take-off, 3.1 s per landing); the landing's is
negative: the autopilot descends faster than its landing speed until the last metres.
The README's ``check`` table compares the estimate with flown missions. On a real drone
refit them from its own logs: the form stays, the numbers are the airframe's.

``Px4FlightModel`` (missions whose vehicles fly ``backend: mavsdk``) keeps this time form
and replaces the costs PX4 SITL (SIH quad, PX4 5b6e441) showed to differ: the take-off, a
cell passed (flown as a trajectory, as velocity setpoints, as PX4's own mission or as
repositions, ``scout.flight``), a trajectory scout's INSPECT stop (its planned braking
and acceleration, ``PX4_DWELL_STOP_S``, flown on PX4 SITL to +0.4 %) and a frame,
fitted on the journals of 60-step PX4 flights of one route (the trajectory's: armed to
the last scout step, 145.2 s, against the estimate's 176.5 s at the velocity cost, over
60 cells passed: the corners it cuts pay for its turns).
Its battery is PX4 SITL's simulated one, which `--backend sitl` sets to drain over the
mission's capacity (``SIM_BAT_DRAIN``) whatever the vehicle does: a drain linear in armed
time, ``PX4_DRAIN / capacity_s`` a second aloft or armed on the ground (``PX4_DRAIN``:
the charge PX4 reported used over armed wall-clock time in the demo-sized PX4
flights). On a real drone both would be refitted from its logs. The runs,
the commands and the estimate against flights not fitted on are in ``docs/vehicles.md``.
``aqr-fly check`` budgets each planner visit on PX4 at ``PX4_VISIT_S``, the mean of the
visits PX4 SITL flew (start to start, 6 visits of a 60-step flight) rather than the sum of
a full 12-waypoint orbit's pieces (98 s): on that field the clearance rules kept 2 to 6 of
an orbit's 12 waypoints, each slower than the pieces' sum.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

__all__ = [
    "Cost", "FlightModel", "FRAME_S", "GUST_GAIN", "K_AIR", "K_CLIMB", "PASS_S", "Px4FlightModel",
    "PX4_DWELL_STOP_S", "PX4_FIXED_VISIT_S", "PX4_VISIT_S", "RETURN_MARGIN", "STOP_S", "WIND_GAIN",
]

# fitted by benchmarks/fit_flight_model.py (least squares); see the module docstring
K_AIR = 0.300  # drain per (air speed / 10 m/s)^2, in hover drains
K_CLIMB = 0.302  # drain per (climb rate / 2 m/s), in hover drains
WIND_GAIN = 1.013  # the mean wind's share of the air speed's mean square
GUST_GAIN = 1.843  # the gusts' (sigma^2) share of it
STOP_S = 2.55  # a leg that ends stopped: braking, the settle check, the next command
PASS_S = 0.28  # a waypoint flown through (the scout's cells): the slow-down and turn
FRAME_S = 0.37  # one frame: gimbal command, yaw settle, trigger
TAKEOFF_S = 1.34  # arming, the take-off command and the climb's last metre
LAND_S = -3.40  # the landing beyond its height at LAND_M_S (faster until the last metres)
DESCEND_M_S = 1.5  # PX4 MPC_Z_VEL_MAX_DN
LAND_M_S = 0.7  # PX4 MPC_LAND_SPEED
GROUND_RATE = 0.1  # armed on the ground, in hover drains
RETURN_MARGIN = 1.3  # the return leg budgeted with headroom: headwind, detours, the landing
# PX4 SITL's costs where they differ (fitted on its journals; see the module docstring)
PX4_TAKEOFF_S = 10.7
PX4_TRAJECTORY_PASS_S = 0.01  # a cell passed, the route flown as a trajectory (scout.flight)
PX4_PASS_S = 0.53  # a cell passed, the route flown as velocity setpoints
PX4_REPOSITION_PASS_S = 0.95  # a cell passed as a reposition aimed beyond it
# a cell passed as a fly-through waypoint of PX4's own mission (scout.flight: mission):
# the trajectory's cost plus the mission's extra time over the same 60-step route in one
# PX4 session, per cell (169.7 s against 120.8 s, 59 legs; docs/vehicles.md)
PX4_MISSION_PASS_S = 0.84
# a stop of the trajectory scout at an INSPECT cell, beyond the cell's PX4_TRAJECTORY_PASS_S:
# the braking and the acceleration the trajectory plans (cruise / (2 ACCEL) + cruise /
# (2 BRAKE), 1.25 s at 5 m/s and 4 m/s^2), flown in OFFBOARD with the hover as a dwell
# (PX4 SITL's demo route: 397.9 s against the plan's 396.5 s; docs/vehicles.md). The
# dwell itself is the INSPECT hover, counted apart. Other flights stop as any leg
PX4_DWELL_STOP_S = 1.25
PX4_FRAME_S = 3.84
# PX4 SITL's reported charge per armed wall second, in 1 / capacity_s: SIM_BAT_DRAIN's own
# rate, as the two demo-sized flights of issue 22 showed it (0.993 and 1.004; the earlier
# 0.934 fit came from flights on a less loaded host: the budget errs on the safe side there)
PX4_DRAIN = 1.0
PX4_VISIT_S = 78.8  # a planner visit (hop, capture frame, orbit) as PX4 SITL flew them
# the same with a camera fixed at -45 deg (one orbit pass; PX4 SITL has no gimbal): the
# mean of the 9 visits (start to start) of issue 22's demo-sized flight
PX4_FIXED_VISIT_S = 38.5
_PX4_PASS = {"trajectory": PX4_TRAJECTORY_PASS_S, "velocity": PX4_PASS_S,
             "mission": PX4_MISSION_PASS_S, "reposition": PX4_REPOSITION_PASS_S}


@dataclass(frozen=True)
class Cost:
    """Time (s) and battery (fraction of a full charge) of a piece of flight."""

    time_s: float = 0.0
    frac: float = 0.0

    def __add__(self, other: Cost) -> Cost:
        return Cost(self.time_s + other.time_s, self.frac + other.frac)

    def __mul__(self, k: float) -> Cost:
        return Cost(self.time_s * k, self.frac * k)


@dataclass(frozen=True)
class FlightModel:
    """Time and battery of legs, hovers, frames, orbits and the return, for one mission."""

    capacity_s: float
    climb_m_s: float = 2.0
    cruise_m_s: float = 5.0
    wind_m_s: float = 0.0
    gust_m_s: float = 0.0

    @classmethod
    def for_mission(cls, mission) -> FlightModel:
        """The model for ``mission``'s battery, speeds and (simulated or expected) wind."""
        w = mission.sim.wind
        if cls is FlightModel and any(v.backend == "mavsdk" for v in mission.vehicles):
            cls = Px4FlightModel  # the vehicles are PX4s: its costs (module docstring)
        model = cls(
            capacity_s=mission.battery.capacity_min * 60.0,
            climb_m_s=mission.speeds.climb_m_s,
            cruise_m_s=mission.speeds.cruise_m_s,
            wind_m_s=w.mean_m_s,
            gust_m_s=w.gust_sigma_m_s,
        )
        if isinstance(model, Px4FlightModel):
            flight = mission.scout.flight
            model = dataclasses.replace(
                model, pass_s=_PX4_PASS[flight],
                scout_stop_s=PX4_DWELL_STOP_S if flight == "trajectory" else None)
        return model

    # ---------------------------------------------------------------- rates
    def rate(self, ground_speed_m_s: float = 0.0, up_m_s: float = 0.0) -> float:
        """Battery fraction per second aloft; the air speed averaged over the wind's bearing
        (``E|v - w|^2 = v^2 + w^2 + 2 gust^2`` in theory; the gains are fitted)."""
        air2 = ground_speed_m_s**2 + WIND_GAIN * self.wind_m_s**2 + GUST_GAIN * self.gust_m_s**2
        return (1.0 + K_AIR * air2 / 100.0 + K_CLIMB * max(up_m_s, 0.0) / 2.0) / self.capacity_s

    def hover(self, time_s: float) -> Cost:
        return Cost(time_s, time_s * self.rate())

    def ground(self, time_s: float) -> Cost:
        """Armed on the ground (waiting for a handover after arming)."""
        return Cost(time_s, time_s * GROUND_RATE / self.capacity_s)

    # ---------------------------------------------------------------- pieces
    def leg(self, distance_m: float, speed_m_s: float, stop: bool = True) -> Cost:
        """A straight horizontal leg; braking and settling at its end."""
        t = distance_m / speed_m_s
        extra = STOP_S if stop else PASS_S
        return Cost(t + extra, t * self.rate(speed_m_s) + extra * self.rate())

    def scout_leg(self, distance_m: float, speed_m_s: float, stop: bool) -> Cost:
        """A leg of the scout's route: through a cell, or stopping at one it inspects."""
        return self.leg(distance_m, speed_m_s, stop)

    def vertical(self, dz_m: float) -> Cost:
        """A climb (``dz > 0``) or descent, stopped at its end."""
        if dz_m >= 0:
            t = dz_m / self.climb_m_s
            return Cost(t + STOP_S, t * self.rate(0.0, self.climb_m_s) + STOP_S * self.rate())
        t = -dz_m / DESCEND_M_S
        return self.hover(t + STOP_S)

    def move(self, dxy_m: float, dz_m: float, speed_m_s: float) -> Cost:
        """A leg that changes height too: the slower of the two motions, stopped at its end."""
        t_xy, t_z = dxy_m / speed_m_s, abs(dz_m) / (self.climb_m_s if dz_m > 0 else DESCEND_M_S)
        t = max(t_xy, t_z)
        up = dz_m / t if dz_m > 0 and t > 0 else 0.0
        v = dxy_m / t if t > 0 else 0.0
        return Cost(t + STOP_S, t * self.rate(v, up) + STOP_S * self.rate())

    def frame(self) -> Cost:
        return self.hover(FRAME_S)

    def takeoff(self, alt_m: float) -> Cost:
        t = alt_m / self.climb_m_s + TAKEOFF_S
        return Cost(t, t * self.rate(0.0, self.climb_m_s))

    def land(self, alt_m: float) -> Cost:
        return self.hover(alt_m / LAND_M_S + LAND_S)

    def return_home(self, distance_m: float, alt_m: float, rtl_alt_m: float) -> Cost:
        """Return to launch from here: climb to the RTL altitude, fly home, land."""
        up = self.vertical(max(rtl_alt_m - alt_m, 0.0)) if rtl_alt_m > alt_m else Cost()
        return up + self.leg(distance_m, self.cruise_m_s) + self.land(max(alt_m, rtl_alt_m))

    def waypoints(self, points: list[tuple[float, float, float]], speed_m_s: float) -> Cost:
        """Flying a chain of 3-D points, stopping at each."""
        total = Cost()
        for a, b in zip(points, points[1:], strict=False):
            total += self.move(math.hypot(b[0] - a[0], b[1] - a[1]), b[2] - a[2], speed_m_s)
        return total

    def orbit(self, waypoints: list[tuple[float, float, float]], speed_m_s: float) -> Cost:
        """An orbit's legs between its frame waypoints and one frame at each."""
        return self.waypoints(waypoints, speed_m_s) + self.frame() * len(waypoints)


@dataclass(frozen=True)
class Px4FlightModel(FlightModel):
    """``FlightModel`` with PX4's fitted costs (take-off, a cell passed, a frame) and PX4
    SITL's battery: drained linearly in armed time, flying or not."""

    pass_s: float = PX4_TRAJECTORY_PASS_S
    scout_stop_s: float | None = PX4_DWELL_STOP_S  # None: the scout stops as any leg

    def rate(self, ground_speed_m_s: float = 0.0, up_m_s: float = 0.0) -> float:
        return PX4_DRAIN / self.capacity_s

    def ground(self, time_s: float) -> Cost:
        return self.hover(time_s)

    def leg(self, distance_m: float, speed_m_s: float, stop: bool = True) -> Cost:
        return super().leg(distance_m, speed_m_s, stop) + (
            Cost() if stop else self.hover(self.pass_s - PASS_S)
        )

    def scout_leg(self, distance_m: float, speed_m_s: float, stop: bool) -> Cost:
        # a stop in the trajectory is its braking and acceleration, flown in OFFBOARD
        if not stop or self.scout_stop_s is None:
            return self.leg(distance_m, speed_m_s, stop)
        return self.hover(distance_m / speed_m_s + self.pass_s + self.scout_stop_s)

    def frame(self) -> Cost:
        return super().frame() + self.hover(PX4_FRAME_S - FRAME_S)

    def takeoff(self, alt_m: float) -> Cost:
        return super().takeoff(alt_m) + self.hover(PX4_TAKEOFF_S - TAKEOFF_S)

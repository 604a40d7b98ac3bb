"""A point-mass multirotor with PX4-like modes and a cascaded position controller.

Dynamics (ENU, per horizontal axis, ``w`` the wind, ``c`` the drag coefficient):

    a = sat(a_cmd, g tan(tilt_max)) + c * (w - v)   # thrust tilt + aerodynamic drag
    a_cmd = k_v (v_sp - v) + k_i * integral(v_sp - v)

with the position loop ``v_sp -> sat(k_p (p_sp - p), min(v_max, sqrt(2 a_brake d)))``,
``v_sp`` changing at most at ``MPC_ACC_HOR_MAX``: manoeuvres are gentle, and the full
tilt is there to fight the wind (35 deg holds against about 20 m/s).
The integral term learns the steady wind, so the mean wind is rejected and gusts
faster than the integrator show up as tracking error, growing with the gust (as a
real PX4 velocity loop behaves). Vertical: ``v_sp,z = sat(k_pz (z_sp - z), -v_down,
v_up)`` and a P velocity loop; no vertical wind.

Modes carry PX4's names: ``HOLD`` (also the mode of a goto, as PX4's DO_REPOSITION
is a loiter at the new point), ``TAKEOFF``, ``LAND``, ``RTL`` and ``OFFBOARD`` (a
velocity setpoint from outside replaces the position loop's, still changing at most at
``MPC_ACC_HOR_MAX``, as PX4 tracks offboard velocity setpoints; or a position setpoint
with velocity and acceleration fed forward: ``v_sp = k_p (p_sp - p) + v_ff`` unsmoothed
and ``a_ff`` added to the velocity loop's output, as PX4's position controller takes a
trajectory); the autopilot navigates
on its true state (an ideal onboard EKF), while the GPS it carries reports fixes
with noise, bias and glitches to whoever listens.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sim_backend.battery import Battery
from sim_backend.gps import GpsModel, GpsSample

GRAVITY = 9.81


@dataclass(frozen=True)
class OffboardSetpoint:
    """What OFFBOARD flies: a velocity (ENU m/s), or with ``position_enu`` (world ENU m)
    a position with the velocity (and ``accel_enu``, m/s^2) fed forward."""

    velocity_enu: tuple[float, float, float]
    yaw_deg: float | None = None
    position_enu: tuple[float, float, float] | None = None
    accel_enu: tuple[float, float, float] | None = None


class CommandDenied(Exception):
    """The simulated autopilot refuses a command (the MAVLink COMMAND_ACK would say DENIED)."""


@dataclass
class MultirotorLimits:
    """Performance limits and controller gains, close to PX4 multicopter defaults."""

    max_speed_m_s: float = 12.0  # MPC_XY_VEL_MAX
    climb_m_s: float = 2.0  # MPC_Z_VEL_MAX_UP
    descend_m_s: float = 1.5  # MPC_Z_VEL_MAX_DN
    land_m_s: float = 0.7  # MPC_LAND_SPEED
    accel_m_s2: float = 4.0  # MPC_ACC_HOR_MAX: how fast the velocity setpoint may change
    tilt_max_deg: float = 35.0  # MPC_TILTMAX_AIR: the thrust against disturbances
    accel_z_m_s2: float = 3.0
    yaw_rate_deg_s: float = 45.0  # MPC_YAWRAUTO_MAX
    drag_per_s: float = 0.35
    k_p: float = 1.0
    k_v: float = 2.0
    k_i: float = 0.6
    k_pz: float = 1.0
    k_vz: float = 3.0
    disarm_after_land_s: float = 2.0  # COM_DISARM_LAND
    rtl_alt_m: float = 20.0  # RTL_RETURN_ALT (kept under the geofence ceiling)
    datalink_loss_s: float | None = None  # COM_DL_LOSS_T; None = NAV_DLL_ACT disabled
    datalink_action: str = "RTL"  # NAV_DLL_ACT: "HOLD", "RTL" or "LAND"

    @property
    def max_airspeed_m_s(self) -> float:
        """The steady airspeed the full tilt holds against the drag (about 19.6 m/s): in a
        wind this strong the vehicle can hold its ground at best, never fly upwind."""
        return GRAVITY * math.tan(math.radians(self.tilt_max_deg)) / self.drag_per_s


def _sat(x: float, y: float, limit: float) -> tuple[float, float]:
    n = math.hypot(x, y)
    if n <= limit or n == 0.0:
        return x, y
    return x * limit / n, y * limit / n


def _wrap180(deg: float) -> float:
    return (deg + 180.0) % 360.0 - 180.0


class Multirotor:
    """One simulated drone: true state, modes, battery and GPS receiver."""

    def __init__(
        self,
        name: str,
        home_enu: tuple[float, float, float] = (0.0, 0.0, 0.0),
        limits: MultirotorLimits | None = None,
        battery: Battery | None = None,
        gps: GpsModel | None = None,
    ):
        self.name = name
        self.limits = limits or MultirotorLimits()
        self.battery = battery or Battery()
        self.gps = gps or GpsModel()
        self.home = tuple(float(v) for v in home_enu)
        self.pos = list(self.home)
        self.vel = [0.0, 0.0, 0.0]
        self.acc = [0.0, 0.0, 0.0]
        self.thrust_acc = [0.0, 0.0]  # horizontal, what the tilt produces
        self.yaw_deg = 0.0
        self.armed = False
        self.on_ground = True
        self.mode = "HOLD"
        self.gimbal_pitch_deg = -90.0
        self.target = list(self.home)
        self.target_yaw_deg: float | None = None
        self.speed_limit_m_s = self.limits.max_speed_m_s
        self.pass_speed_m_s: float | None = None  # flying through the target at this speed
        self.pass_within_m = 0.0  # reached this far from the target
        self.distance_m = 0.0
        self.last_gps: GpsSample | None = None
        self._integral = [0.0, 0.0]
        self._v_sp = [0.0, 0.0]
        self.offboard_sp = OffboardSetpoint((0.0, 0.0, 0.0))  # flown in OFFBOARD
        self._landed_for_s = 0.0
        self._rtl_phase = ""
        self._last_gcs_s = 0.0
        self.datalink_failsafe = False

    # ----------------------------------------------------------------- commands
    def arm(self) -> None:
        if self.armed:
            return
        if not self.on_ground:
            raise CommandDenied("arm: already in the air")
        if self.last_gps is None or self.last_gps.fix_type < 3:
            raise CommandDenied("arm: no 3-D GPS fix")
        if self.battery.remaining_frac < 0.15:
            raise CommandDenied("arm: battery below 15 %")
        self.armed = True
        self._landed_for_s = 0.0

    def disarm(self) -> None:
        if self.armed and not self.on_ground:
            raise CommandDenied("disarm: vehicle is in the air")
        self.armed = False

    def takeoff(self, alt_rel_m: float) -> None:
        if not self.armed:
            raise CommandDenied("takeoff: not armed")
        if not self.on_ground:
            raise CommandDenied("takeoff: already in the air")
        self.mode = "TAKEOFF"
        self.pass_speed_m_s = None
        self.target = [self.pos[0], self.pos[1], self.home[2] + alt_rel_m]
        self.speed_limit_m_s = self.limits.max_speed_m_s

    def goto(
        self,
        east: float,
        north: float,
        up: float,
        yaw_deg: float | None = None,
        speed_m_s: float | None = None,
        pass_speed_m_s: float | None = None,
        pass_within_m: float = 0.0,
    ) -> None:
        """Reposition to an ENU point (metres; ``up`` relative to the ENU origin); with
        ``pass_speed_m_s``, fly through it instead, braking only down to that speed by
        ``pass_within_m`` of it (a mission's fly-through waypoint: the autopilot turns
        onto the next leg there)."""
        if not self.armed or self.on_ground:
            raise CommandDenied("goto: not flying")
        self.mode = "HOLD"
        self.pass_speed_m_s = pass_speed_m_s
        self.pass_within_m = float(pass_within_m)
        self.target = [float(east), float(north), float(up)]
        self.target_yaw_deg = None if yaw_deg is None or math.isnan(yaw_deg) else float(yaw_deg)
        limit = self.limits.max_speed_m_s if speed_m_s is None else speed_m_s
        self.speed_limit_m_s = min(max(limit, 0.1), self.limits.max_speed_m_s)

    def offboard(self, sp: OffboardSetpoint) -> None:
        """Fly ``sp`` until another command: PX4's OFFBOARD control."""
        if not self.armed or self.on_ground:
            raise CommandDenied("offboard: not flying")
        self.mode = "OFFBOARD"
        self.pass_speed_m_s = None
        self.offboard_sp = sp
        yaw = sp.yaw_deg
        self.target_yaw_deg = None if yaw is None or math.isnan(yaw) else float(yaw)

    def hold(self) -> None:
        if not self.armed and self.on_ground:  # PX4 takes Hold on the ground, disarmed
            self.mode = "HOLD"
            return
        if not self.armed or self.on_ground:
            raise CommandDenied("hold: not flying")
        self.mode = "HOLD"
        self.pass_speed_m_s = None
        # stop where braking ends, as PX4's loiter does
        self.target = list(self.pos)

    def land(self) -> None:
        if not self.armed or self.on_ground:
            raise CommandDenied("land: not flying")
        self.mode = "LAND"
        self.pass_speed_m_s = None
        self.target = [self.pos[0], self.pos[1], self.home[2]]

    def return_to_launch(self) -> None:
        if not self.armed or self.on_ground:
            raise CommandDenied("rtl: not flying")
        self.mode = "RTL"
        self.pass_speed_m_s = None
        self._rtl_phase = "climb"
        rtl_alt = max(self.pos[2], self.home[2] + self.limits.rtl_alt_m)
        self.target = [self.pos[0], self.pos[1], rtl_alt]
        self.speed_limit_m_s = self.limits.max_speed_m_s

    def set_gimbal_pitch(self, pitch_deg: float) -> None:
        self.gimbal_pitch_deg = max(-90.0, min(30.0, float(pitch_deg)))

    def gcs_heartbeat(self, t_s: float) -> None:
        """The ground station was heard at ``t_s``; resets the datalink-loss timer."""
        self._last_gcs_s = t_s
        self.datalink_failsafe = False

    # ----------------------------------------------------------------- state
    @property
    def in_air(self) -> bool:
        return not self.on_ground

    @property
    def landed_state(self) -> str:
        """MAV_LANDED_STATE name: ON_GROUND, TAKEOFF, IN_AIR or LANDING."""
        if self.on_ground:
            return "ON_GROUND"
        if self.mode == "TAKEOFF":
            return "TAKEOFF"
        if self.mode == "LAND" or self._rtl_phase == "land":
            return "LANDING"
        return "IN_AIR"

    def attitude_deg(self) -> tuple[float, float]:
        """(roll, pitch), degrees, of the tilt producing the horizontal thrust, given the yaw.

        Pitch is negative nose-down (forward thrust), roll positive right-wing-down.
        """
        yaw = math.radians(self.yaw_deg)
        ax, ay = self.thrust_acc
        fwd = ax * math.sin(yaw) + ay * math.cos(yaw)
        right = ax * math.cos(yaw) - ay * math.sin(yaw)
        return (math.degrees(math.atan2(right, GRAVITY)), -math.degrees(math.atan2(fwd, GRAVITY)))

    def velocity_estimate(self) -> tuple[float, float, float]:
        """The autopilot's ENU velocity, m/s: truth + the receiver's Doppler error."""
        ve, vn = self.gps.velocity_error
        return (self.vel[0] + float(ve), self.vel[1] + float(vn), self.vel[2])

    def true_enu(self) -> tuple[float, float, float]:
        return (self.pos[0], self.pos[1], self.pos[2])

    # ----------------------------------------------------------------- dynamics
    def _rtl_update(self) -> None:
        lim = self.limits
        if self._rtl_phase == "climb" and abs(self.pos[2] - self.target[2]) < 0.3:
            self._rtl_phase = "return"
            self.target = [self.home[0], self.home[1], self.target[2]]
        elif (
            self._rtl_phase == "return"
            and math.hypot(self.pos[0] - self.home[0], self.pos[1] - self.home[1]) < 0.5
        ):
            self._rtl_phase = "land"
            self.target = [self.home[0], self.home[1], self.home[2]]
        if self._rtl_phase == "return":
            self.speed_limit_m_s = lim.max_speed_m_s

    def step(self, t_s: float, dt_s: float, wind_en: tuple[float, float]) -> None:
        """Advance by ``dt_s`` in wind ``wind_en`` (m/s); sample the GPS if due at ``t_s``."""
        lim = self.limits
        if (
            lim.datalink_loss_s is not None
            and not self.datalink_failsafe
            and self.armed
            and not self.on_ground
            and t_s - self._last_gcs_s > lim.datalink_loss_s
        ):
            # PX4 NAV_DLL_ACT after COM_DL_LOSS_T without a GCS heartbeat
            self.datalink_failsafe = True
            if self.mode not in ("RTL", "LAND"):
                {"HOLD": self.hold, "LAND": self.land}.get(
                    lim.datalink_action, self.return_to_launch
                )()
        if self.mode == "RTL":
            self._rtl_update()
        flying = self.armed and (not self.on_ground or self.mode == "TAKEOFF")
        if flying:
            # position loop -> velocity setpoint, its rate of change held to MPC_ACC_HOR_MAX
            dx, dy = self.target[0] - self.pos[0], self.target[1] - self.pos[1]
            dist = math.hypot(dx, dy)
            vmax = min(self.speed_limit_m_s, math.sqrt(2.0 * 0.5 * lim.accel_m_s2 * dist) + 0.05)
            wx, wy = _sat(lim.k_p * dx, lim.k_p * dy, vmax)
            through = self.pass_speed_m_s
            if through is not None and self.mode == "HOLD" and dist > 1e-6:
                # through the target: towards it at the speed that brakes to ``through`` there
                ahead = max(dist - self.pass_within_m, 0.0)
                v = min(self.speed_limit_m_s,
                        math.sqrt(through**2 + 2.0 * 0.5 * lim.accel_m_s2 * ahead))
                wx, wy = dx / dist * v, dy / dist * v
            sp = self.offboard_sp if self.mode == "OFFBOARD" else None
            ff = (0.0, 0.0)
            if sp is not None and sp.position_enu is not None:  # a trajectory: unsmoothed
                px, py = sp.position_enu[0] - self.pos[0], sp.position_enu[1] - self.pos[1]
                wx, wy = _sat(lim.k_p * px + sp.velocity_enu[0], lim.k_p * py + sp.velocity_enu[1],
                              lim.max_speed_m_s)
                self._v_sp = [wx, wy]
                ff = sp.accel_enu[:2] if sp.accel_enu is not None else ff
            else:
                if sp is not None:
                    wx, wy = _sat(*sp.velocity_enu[:2], lim.max_speed_m_s)
                sx, sy = _sat(wx - self._v_sp[0], wy - self._v_sp[1], lim.accel_m_s2 * dt_s)
                self._v_sp = [self._v_sp[0] + sx, self._v_sp[1] + sy]
            vsx, vsy = self._v_sp
            # velocity PI loop -> thrust acceleration, saturated at the tilt limit
            a_tilt = GRAVITY * math.tan(math.radians(lim.tilt_max_deg))
            ex, ey = vsx - self.vel[0], vsy - self.vel[1]
            # conditional integration (anti-windup): only while the thrust is not saturated
            if (
                math.hypot(
                    lim.k_v * ex + lim.k_i * self._integral[0],
                    lim.k_v * ey + lim.k_i * self._integral[1],
                )
                < a_tilt
            ):
                self._integral[0] += ex * dt_s
                self._integral[1] += ey * dt_s
            ax, ay = _sat(
                lim.k_v * ex + lim.k_i * self._integral[0] + ff[0],
                lim.k_v * ey + lim.k_i * self._integral[1] + ff[1],
                a_tilt,
            )
            self.thrust_acc = [ax, ay]
            ax += lim.drag_per_s * (wind_en[0] - self.vel[0])
            ay += lim.drag_per_s * (wind_en[1] - self.vel[1])
            # vertical
            if self.mode == "LAND" or self._rtl_phase == "land":
                vz_sp = -lim.land_m_s if self.pos[2] - self.home[2] > 0.5 else -0.5 * lim.land_m_s
            else:
                if sp is None:
                    want_z = lim.k_pz * (self.target[2] - self.pos[2])
                elif sp.position_enu is None:
                    want_z = sp.velocity_enu[2]
                else:
                    want_z = lim.k_pz * (sp.position_enu[2] - self.pos[2]) + sp.velocity_enu[2]
                vz_sp = max(-lim.descend_m_s, min(lim.climb_m_s, want_z))
            az = max(-lim.accel_z_m_s2, min(lim.accel_z_m_s2, lim.k_vz * (vz_sp - self.vel[2])))
        else:
            ax = ay = az = 0.0
            self.thrust_acc = [0.0, 0.0]
            self._integral = [0.0, 0.0]
            self._v_sp = [0.0, 0.0]
        self.acc = [ax, ay, az]
        # semi-implicit Euler
        for i, a in enumerate((ax, ay, az)):
            self.vel[i] += a * dt_s
        old = (self.pos[0], self.pos[1])
        for i in range(3):
            self.pos[i] += self.vel[i] * dt_s
        self.distance_m += math.hypot(self.pos[0] - old[0], self.pos[1] - old[1])
        ground = self.home[2]
        if self.pos[2] <= ground and (not flying or self.vel[2] <= 0.0):
            self.pos[2] = ground
            if not self.on_ground and self.mode not in ("TAKEOFF",):
                self.on_ground = True
                self._landed_for_s = 0.0
            self.vel = [0.0, 0.0, 0.0]
            self._integral = [0.0, 0.0]
        elif self.pos[2] > ground + 0.05:
            self.on_ground = False
        if self.mode == "TAKEOFF" and abs(self.pos[2] - self.target[2]) < 0.2:
            self.mode = "HOLD"
        if self.on_ground and self.armed and self.mode in ("LAND", "RTL"):
            self._landed_for_s += dt_s
            if self._landed_for_s >= lim.disarm_after_land_s:
                self.armed = False
                self.mode = "HOLD"
                self._rtl_phase = ""
        # yaw towards the commanded heading (or the direction of travel)
        want = self.target_yaw_deg
        if want is not None and flying:
            err = _wrap180(want - self.yaw_deg)
            step = lim.yaw_rate_deg_s * dt_s
            self.yaw_deg = (self.yaw_deg + max(-step, min(step, err))) % 360.0
        air = math.hypot(self.vel[0] - wind_en[0], self.vel[1] - wind_en[1])
        self.battery.step(
            dt_s,
            airborne=not self.on_ground,
            armed=self.armed,
            air_speed_m_s=air,
            up_m_s=self.vel[2],
        )
        if self.gps.due(t_s):
            self.last_gps = self.gps.sample(t_s, self.true_enu())

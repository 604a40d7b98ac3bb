"""Where the drone is: a Kalman filter over GPS fixes, a wind estimate, and cell hysteresis.

The executor maps positions to grid cells and plans orbits from this filter's
estimate, never from the raw fix: a single 50 m GPS glitch would otherwise send the
scout's cell bookkeeping, the geofence check and an orbit's centre off by 50 m.

``PositionFilter`` is a filterpy ``KalmanFilter`` in ENU metres with state

    x = [e, n, v_e, v_n, b_e, b_n, c_e, c_n]

a constant-velocity model driven by white acceleration noise (``accel_sigma``), plus
the receiver's Gauss-Markov position bias ``b`` (sigma ``bias_sigma``, correlation
time ``bias_tau``) and the Gauss-Markov error ``c`` of the autopilot's velocity
(sigma ``vel_bias_sigma``, ``vel_bias_tau``: it comes from the same receiver's
Doppler). Neither is observable from these measurements alone; modelling them keeps
the covariance honest (NEES inside its chi-square bounds) instead of claiming the
white noise's averaging as accuracy. Measurements: a GPS fix ``z = [e, n] + b + w``
and, when the autopilot streams it, its velocity ``z_v = [v_e, v_n] + c + w_v``.

GPS fixes pass a Mahalanobis gate before they are fused, mirroring PX4's
``EKF2_GPS_P_GATE`` (5 sigma): a fix whose innovation ``y`` has
``d^2 = y' S^-1 y > gate^2`` is rejected and counted. After ``reset_after``
consecutive rejections (5 s of 5 Hz fixes by default) the filter resets its position
to GPS, as PX4's EKF2 resets to GPS after its no-aiding timeout: by then the filter,
not the receiver, is the likelier one to be wrong (a real jump of the vehicle, a long
dropout), and a filter that refuses the truth forever is worse than one glitch.

Without fixes (a link loss) the estimate coasts at most ``EXTRAPOLATE_MAX_S`` on its
velocity and then holds: a constant-velocity model run for a minute's outage put a
drone that sat at home 300 m out. The first fix after more than ``MAX_COAST_S``
without one resets the filter to it (EKF2's no-aiding timeout, ``EKF2_NOAID_TOUT``),
rather than gating it against a prediction nobody measured.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

__all__ = [
    "PX4_GPS_P_GATE",
    "PositionFilter",
    "GateResult",
    "DragWindEstimator",
    "CellTracker",
    "CELL_MARGIN_M",
    "EXTRAPOLATE_MAX_S",
    "MAX_COAST_S",
]

PX4_GPS_P_GATE = 5.0  # EKF2_GPS_P_GATE, standard deviations
GRAVITY = 9.81
# cell hysteresis: above the filtered position's jitter (about 0.1-0.4 m), small enough that
# the lag at a border stays short (bench_estimation: flicker 0.99 changes per true change)
CELL_MARGIN_M = 0.3
EXTRAPOLATE_MAX_S = 1.0  # the estimate runs on its velocity this far past the last fix
MAX_COAST_S = 5.0  # a fix after a longer gap resets the filter (PX4 EKF2_NOAID_TOUT: 5 s)


@dataclass(frozen=True)
class GateResult:
    """What became of one GPS fix: fused, rejected by the gate, or used to reset."""

    accepted: bool
    mahalanobis: float
    reset: bool = False
    gap_s: float = 0.0  # a reset after this long without a fix (0: not a gap's reset)


class PositionFilter:
    """Constant-velocity Kalman filter with a GPS bias state and innovation gating.

    Parameters
    ----------
    gps_sigma_m : float
        White noise of a fix per horizontal axis, metres.
    bias_sigma_m, bias_tau_s : float
        Stationary standard deviation (metres) and correlation time (s) of the
        receiver's slowly wandering bias.
    accel_sigma_m_s2 : float
        Process noise: unmodelled acceleration of the vehicle, m/s^2.
    velocity_sigma_m_s : float
        White noise of the autopilot's velocity estimate, m/s.
    vel_bias_sigma_m_s, vel_bias_tau_s : float
        Its slowly wandering error, m/s and s.
    gate_sigma : float
        Mahalanobis gate on GPS innovations, standard deviations (PX4: 5).
    reset_after : int
        Consecutive rejected fixes after which the filter resets to GPS.
    """

    def __init__(
        self,
        gps_sigma_m: float = 1.0,
        bias_sigma_m: float = 1.5,
        bias_tau_s: float = 30.0,
        accel_sigma_m_s2: float = 2.0,
        velocity_sigma_m_s: float = 0.05,
        vel_bias_sigma_m_s: float = 0.1,
        vel_bias_tau_s: float = 20.0,
        gate_sigma: float = PX4_GPS_P_GATE,
        reset_after: int = 25,
    ):
        self.gps_sigma_m = float(gps_sigma_m)
        self.bias_sigma_m = max(float(bias_sigma_m), 1e-3)
        self.bias_tau_s = float(bias_tau_s)
        self.accel_sigma = float(accel_sigma_m_s2)
        self.gate_sigma = float(gate_sigma)
        self.reset_after = int(reset_after)
        self.vel_bias_sigma = max(float(vel_bias_sigma_m_s), 1e-4)
        self.vel_bias_tau_s = float(vel_bias_tau_s)
        self._models: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        kf = KalmanFilter(dim_x=8, dim_z=2)
        kf.H = np.array(
            [[1, 0, 0, 0, 1, 0, 0, 0], [0, 1, 0, 0, 0, 1, 0, 0]], dtype=float
        )  # z = p + b
        kf.R = np.eye(2) * self.gps_sigma_m**2
        self.kf = kf
        # z_v = v + c
        self.H_vel = np.array([[0, 0, 1, 0, 0, 0, 1, 0], [0, 0, 0, 1, 0, 0, 0, 1]], dtype=float)
        self.R_vel = np.eye(2) * velocity_sigma_m_s**2
        self.initialised = False
        self.time_s: float | None = None
        self.accepted = 0
        self.rejected = 0
        self.resets = 0
        self.consecutive_rejects = 0

    # ------------------------------------------------------------- model
    def _model(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """F and Q for a step of ``dt`` seconds (cached: fixes come at a steady rate)."""
        key = round(dt, 6)
        cached = self._models.get(key)
        if cached is not None:
            return cached
        a = math.exp(-dt / self.bias_tau_s)
        ac = math.exp(-dt / self.vel_bias_tau_s)
        F = np.eye(8)
        F[0, 2] = F[1, 3] = dt  # p' = p + v dt
        F[4, 4] = F[5, 5] = a  # b' = b exp(-dt/tau_b)
        F[6, 6] = F[7, 7] = ac  # c' = c exp(-dt/tau_c)
        Q = np.zeros((8, 8))
        # white-acceleration CV block, state order [e, n, ve, vn] (filterpy, interleaved)
        Q[:4, :4] = Q_discrete_white_noise(
            2, dt=dt, var=self.accel_sigma**2, block_size=2, order_by_dim=False
        )
        Q[4, 4] = Q[5, 5] = self.bias_sigma_m**2 * (1.0 - a * a)  # keeps var(b) stationary
        Q[6, 6] = Q[7, 7] = self.vel_bias_sigma**2 * (1.0 - ac * ac)
        if len(self._models) < 64:
            self._models[key] = (F, Q)
        return F, Q

    def _predict_to(self, t_s: float) -> None:
        dt = 0.0 if self.time_s is None else t_s - self.time_s
        if dt <= 0.0:
            return
        F, Q = self._model(dt)
        self.kf.predict(F=F, Q=Q)  # x = F x;  P = F P F' + Q
        self.time_s = t_s

    def _reset(self, t_s: float, e: float, n: float) -> None:
        kf = self.kf
        kf.x = np.array([e, n, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]).reshape(8, 1)
        b2, c2 = self.bias_sigma_m**2, self.vel_bias_sigma**2
        kf.P = np.diag([self.gps_sigma_m**2, self.gps_sigma_m**2, 4.0, 4.0, b2, b2, c2, c2])
        # z = p + b + w and b is unknown: p's error is -(b + w), anti-correlated with b's
        kf.P[0, 0] = kf.P[1, 1] = self.gps_sigma_m**2 + self.bias_sigma_m**2
        kf.P[0, 4] = kf.P[4, 0] = kf.P[1, 5] = kf.P[5, 1] = -(self.bias_sigma_m**2)
        self.time_s = t_s
        self.initialised = True
        self.consecutive_rejects = 0

    # ------------------------------------------------------------- measurements
    def update_gps(self, t_s: float, e: float, n: float) -> GateResult:
        """Fuse a GPS fix at ``t_s`` (ENU metres) unless the gate rejects it."""
        if not self.initialised:
            self._reset(t_s, e, n)
            self.accepted += 1
            return GateResult(True, 0.0, reset=True)
        if (gap := self._gap_s(t_s)) > MAX_COAST_S:  # an outage: the fix is the best there is
            self._reset(t_s, e, n)
            self.resets += 1
            return GateResult(True, 0.0, reset=True, gap_s=gap)
        self._predict_to(t_s)
        kf = self.kf
        z = np.array([[e], [n]])
        y = z - kf.H @ kf.x  # innovation  y = z - H x
        S = kf.H @ kf.P @ kf.H.T + kf.R  # innovation covariance  S = H P H' + R
        d2 = (y.T @ np.linalg.solve(S, y)).item()  # Mahalanobis  d^2 = y' S^-1 y
        d = math.sqrt(max(d2, 0.0))
        if d > self.gate_sigma:
            self.consecutive_rejects += 1
            if self.consecutive_rejects >= self.reset_after:
                self._reset(t_s, e, n)
                self.resets += 1
                return GateResult(True, d, reset=True)
            self.rejected += 1
            return GateResult(False, d)
        kf.update(z)  # K = P H' S^-1;  x = x + K y;  P = (I - K H) P
        self.accepted += 1
        self.consecutive_rejects = 0
        return GateResult(True, d)

    def update_velocity(self, t_s: float, v_e: float, v_n: float) -> None:
        """Fuse the autopilot's velocity estimate (m/s); ignored before the first fix."""
        if not self.initialised or self._gap_s(t_s) > MAX_COAST_S:  # the next fix resets
            return
        self._predict_to(t_s)
        self.kf.update(np.array([[v_e], [v_n]]), R=self.R_vel, H=self.H_vel)

    def _gap_s(self, t_s: float) -> float:
        """Seconds since the filter's last measurement."""
        return 0.0 if self.time_s is None else t_s - self.time_s

    # ------------------------------------------------------------- outputs
    def position(self, t_s: float | None = None) -> tuple[float, float]:
        """Filtered (east, north) in metres, propagated to ``t_s`` if given (no update),
        by at most ``EXTRAPOLATE_MAX_S``: during an outage the estimate holds."""
        x = self.kf.x[:, 0]
        if t_s is not None and self.time_s is not None and t_s > self.time_s:
            dt = min(t_s - self.time_s, EXTRAPOLATE_MAX_S)
            return float(x[0] + x[2] * dt), float(x[1] + x[3] * dt)
        return float(x[0]), float(x[1])

    def velocity(self) -> tuple[float, float]:
        return float(self.kf.x[2, 0]), float(self.kf.x[3, 0])

    @property
    def position_cov(self) -> np.ndarray:
        """2x2 covariance of the (east, north) estimate, m^2."""
        return self.kf.P[:2, :2].copy()

    @property
    def position_sigma_m(self) -> float:
        """Root of the mean positional variance, metres (a one-number uncertainty)."""
        return math.sqrt(0.5 * float(np.trace(self.kf.P[:2, :2])))


class DragWindEstimator:
    """Wind from the tilt a multirotor needs against air drag (as PX4's drag fusion does).

    In steady flight the thrust's horizontal part balances the drag,
    ``a_thrust = c (v - w)``, so ``w = v - a_thrust / c`` with ``a_thrust`` from roll,
    pitch and yaw (``g tan`` of the tilt) and ``c`` the vehicle's drag coefficient
    (1/s; PX4 calls its inverse-mass form ``EKF2_BCOEF_X/Y``). Samples taken while the
    vehicle accelerates are skipped and the rest are low-passed over ``tau_s``.
    """

    def __init__(self, drag_per_s: float = 0.35, tau_s: float = 5.0, max_accel_m_s2: float = 0.5):
        self.drag_per_s = drag_per_s
        self.tau_s = tau_s
        self.max_accel = max_accel_m_s2
        self.wind: tuple[float, float] | None = None
        self._last: tuple[float, float, float] | None = None

    def update(
        self, t_s: float, v_e: float, v_n: float, roll_deg: float, pitch_deg: float, yaw_deg: float
    ) -> tuple[float, float] | None:
        """Feed one attitude + velocity sample; return the current estimate (east, north) m/s."""
        last, self._last = self._last, (t_s, v_e, v_n)
        if last is None or t_s <= last[0]:
            return self.wind
        dt = t_s - last[0]
        if math.hypot(v_e - last[1], v_n - last[2]) / dt > self.max_accel:
            return self.wind
        # body forward / right thrust accelerations -> ENU
        fwd = -GRAVITY * math.tan(math.radians(pitch_deg))
        right = GRAVITY * math.tan(math.radians(roll_deg))
        yaw = math.radians(yaw_deg)
        a_e = fwd * math.sin(yaw) + right * math.cos(yaw)
        a_n = fwd * math.cos(yaw) - right * math.sin(yaw)
        w = (v_e - a_e / self.drag_per_s, v_n - a_n / self.drag_per_s)
        if self.wind is None:
            self.wind = w
        else:
            k = 1.0 - math.exp(-dt / self.tau_s)
            self.wind = (
                self.wind[0] + k * (w[0] - self.wind[0]),
                self.wind[1] + k * (w[1] - self.wind[1]),
            )
        return self.wind


class CellTracker:
    """The scout's grid cell, with hysteresis so a drone on a border does not flicker.

    The cell changes only when the filtered position lies more than ``margin_m``
    inside the new cell (measured in the field frame); outside the field by more
    than the margin the cell is ``None``.
    """

    def __init__(self, grid, margin_m: float = CELL_MARGIN_M):
        self.grid = grid
        self.margin_m = float(margin_m)
        self.cell: tuple[int, int] | None = None
        self.changes = 0

    def _inside(self, u: float, v: float, col: int, row: int) -> float:
        cw, cl = self.grid.cell_width_m, self.grid.cell_length_m
        return min(u - col * cw, (col + 1) * cw - u, v - row * cl, (row + 1) * cl - v)

    def update(self, e: float, n: float) -> tuple[int, int] | None:
        """Feed a filtered ENU position (metres); return the (possibly unchanged) cell."""
        u, v = self.grid.enu_to_field(e, n)
        u, v = float(u), float(v)
        col = math.floor(u / self.grid.cell_width_m)
        row = math.floor(v / self.grid.cell_length_m)
        inside = 0 <= col < self.grid.cols and 0 <= row < self.grid.rows
        candidate = (col, row) if inside else None
        if candidate == self.cell:
            return self.cell
        if candidate is None:
            # outside: leave only once clearly past the field's edge
            w, ln = self.grid.width_m, self.grid.length_m
            past = max(-u, u - w, -v, v - ln)
            if past > self.margin_m or self.cell is None:
                self.cell = None
                self.changes += 1
            return self.cell
        if self.cell is None or self._inside(u, v, col, row) > self.margin_m:
            self.cell = candidate
            self.changes += 1
        return self.cell

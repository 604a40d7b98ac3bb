"""GPS receiver model: truth + white noise + Gauss-Markov bias, with glitches and dropouts.

Per axis the reported position is ``p_gps = p_true + b + w`` with white noise
``w ~ N(0, sigma^2)`` and a first-order Gauss-Markov bias

    b[k+1] = b[k] * exp(-dt/tau) + bias_sigma * sqrt(1 - exp(-2 dt/tau)) * N(0, 1)

(stationary standard deviation ``bias_sigma``, correlation time ``tau``). SPEC defaults
(sigma 1 m, bias 1.5 m over 30 s) give roughly a u-blox M8's 2.5 m CEP. The vertical
axis gets 1.5x the horizontal figures, as receivers do. A glitch adds a fixed ENU jump
for its duration; a dropout reports no fix (``fix_type`` 0).

The receiver's Doppler velocity, which an autopilot's EKF leans on, carries its own
Gauss-Markov error (``vel_sigma`` 0.1 m/s over ``vel_tau`` 20 s per horizontal axis):
without it a filter could integrate a perfect velocity and average the position
bias away, which no real vehicle can.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

VERTICAL_FACTOR = 1.5


@dataclass(frozen=True)
class GpsGlitch:
    """A jump of ``offset_enu_m`` added to every fix in ``[start_s, start_s + duration_s)``."""

    start_s: float
    duration_s: float
    offset_enu_m: tuple[float, float, float]


@dataclass(frozen=True)
class GpsDropout:
    """No fix in ``[start_s, start_s + duration_s)``."""

    start_s: float
    duration_s: float


@dataclass(frozen=True)
class GpsSample:
    """One receiver output in ENU metres; ``fix_type`` as MAVLink GPS_FIX_TYPE (3 = 3-D)."""

    time_s: float
    east_m: float
    north_m: float
    up_m: float
    fix_type: int
    num_satellites: int
    hdop: float
    seq: int


class GpsModel:
    """A receiver sampling the true position at ``rate_hz``."""

    def __init__(
        self,
        sigma_m: float = 1.0,
        bias_sigma_m: float = 1.5,
        bias_tau_s: float = 30.0,
        rate_hz: float = 5.0,
        rng: np.random.Generator | int | None = None,
        vel_sigma_m_s: float = 0.1,
        vel_tau_s: float = 20.0,
        fix_type: int = 3,
    ):
        if bias_tau_s <= 0 or rate_hz <= 0:
            raise ValueError("bias_tau_s and rate_hz must be positive")
        self.sigma_m = float(sigma_m)
        self.fix_type = int(fix_type)  # reported with every fix: 3 a 3-D fix, 6 RTK fixed
        self.bias_sigma_m = float(bias_sigma_m)
        self.bias_tau_s = float(bias_tau_s)
        self.period_s = 1.0 / rate_hz
        self.rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self._axis_scale = np.array([1.0, 1.0, VERTICAL_FACTOR])
        self.bias = self.rng.normal(0.0, 1.0, 3) * self.bias_sigma_m * self._axis_scale
        self.vel_sigma_m_s = float(vel_sigma_m_s)
        self.vel_tau_s = float(vel_tau_s)
        self.velocity_error = self.rng.normal(0.0, 1.0, 2) * self.vel_sigma_m_s
        self.glitches: list[GpsGlitch] = []
        self.dropouts: list[GpsDropout] = []
        self._last_t: float | None = None
        self._seq = 0

    def add_glitch(
        self, start_s: float, duration_s: float, offset_enu_m: tuple[float, float, float]
    ) -> None:
        self.glitches.append(GpsGlitch(start_s, duration_s, tuple(float(v) for v in offset_enu_m)))

    def add_dropout(self, start_s: float, duration_s: float) -> None:
        self.dropouts.append(GpsDropout(start_s, duration_s))

    def due(self, t_s: float) -> bool:
        """Whether a new fix is due at simulated time ``t_s``."""
        return self._last_t is None or t_s - self._last_t >= self.period_s - 1e-9

    def sample(self, t_s: float, true_enu: tuple[float, float, float]) -> GpsSample:
        """Draw the fix at ``t_s`` for the true ENU position (metres)."""
        dt = 0.0 if self._last_t is None else t_s - self._last_t
        self._last_t = t_s
        if dt > 0 and self.bias_sigma_m > 0:
            a = math.exp(-dt / self.bias_tau_s)
            self.bias = (
                self.bias * a
                + self.bias_sigma_m
                * math.sqrt(1 - a * a)
                * self.rng.normal(0.0, 1.0, 3)
                * self._axis_scale
            )
        if dt > 0 and self.vel_sigma_m_s > 0:
            a = math.exp(-dt / self.vel_tau_s)
            self.velocity_error = self.velocity_error * a + self.vel_sigma_m_s * math.sqrt(
                1 - a * a
            ) * self.rng.normal(0.0, 1.0, 2)
        noise = self.rng.normal(0.0, 1.0, 3) * self.sigma_m * self._axis_scale
        self._seq += 1
        if any(d.start_s <= t_s < d.start_s + d.duration_s for d in self.dropouts):
            return GpsSample(t_s, math.nan, math.nan, math.nan, 0, 3, 99.0, self._seq)
        pos = np.asarray(true_enu, dtype=float) + self.bias + noise
        for g in self.glitches:
            if g.start_s <= t_s < g.start_s + g.duration_s:
                pos = pos + np.asarray(g.offset_enu_m)
        hdop = 0.8 * max(self.sigma_m, 0.3)
        return GpsSample(t_s, float(pos[0]), float(pos[1]), float(pos[2]), self.fix_type, 14, hdop,
                         self._seq)

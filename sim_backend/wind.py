"""Wind at the drones: a mean vector plus Ornstein-Uhlenbeck gusts, plus scheduled gust events.

The OU gust ``g`` per horizontal axis obeys ``dg = -g/tau dt + sigma*sqrt(2/tau) dW``,
stationary with standard deviation ``sigma`` and correlation time ``tau`` (SPEC: tau
about 5 s, sigma about 1 m/s). It is stepped with the exact discretisation

    g[k+1] = g[k] * exp(-dt/tau) + sigma * sqrt(1 - exp(-2 dt/tau)) * N(0, 1)

so the statistics do not depend on the step size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def wind_vector(speed_m_s: float, from_deg: float) -> tuple[float, float]:
    """ENU velocity (east, north) of air blowing *from* compass bearing ``from_deg``.

    Parameters
    ----------
    speed_m_s : float
        Wind speed, m/s.
    from_deg : float
        Meteorological direction the wind comes from, degrees clockwise from north
        (270 = a westerly, blowing towards the east).
    """
    rad = math.radians(from_deg)
    return (-speed_m_s * math.sin(rad), -speed_m_s * math.cos(rad))


@dataclass(frozen=True)
class GustEvent:
    """A gust of ``speed_m_s`` from ``from_deg`` during ``[start_s, start_s + duration_s)``."""

    start_s: float
    duration_s: float
    speed_m_s: float
    from_deg: float


class Wind:
    """Horizontal wind field, uniform over the plantation (a few hundred metres)."""

    def __init__(
        self,
        mean_m_s: float = 0.0,
        from_deg: float = 270.0,
        gust_sigma_m_s: float = 1.0,
        gust_tau_s: float = 5.0,
        rng: np.random.Generator | int | None = None,
    ):
        if gust_tau_s <= 0:
            raise ValueError(f"gust_tau_s must be positive, got {gust_tau_s}")
        self.mean = wind_vector(mean_m_s, from_deg)
        self.gust_sigma_m_s = float(gust_sigma_m_s)
        self.gust_tau_s = float(gust_tau_s)
        self.rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        # start the gust in its stationary distribution
        self._gust = (
            self.rng.normal(0.0, self.gust_sigma_m_s, 2) if gust_sigma_m_s > 0 else np.zeros(2)
        )
        self.events: list[GustEvent] = []
        self._t = 0.0

    def add_gust(
        self, start_s: float, duration_s: float, speed_m_s: float, from_deg: float
    ) -> None:
        """Schedule a gust event (fault injection: e.g. a 10 m/s gust for 8 s)."""
        self.events.append(GustEvent(start_s, duration_s, speed_m_s, from_deg))

    def step(self, dt_s: float) -> None:
        """Advance the OU gusts by ``dt_s`` seconds."""
        self._t += dt_s
        if self.gust_sigma_m_s > 0:
            a = math.exp(-dt_s / self.gust_tau_s)
            self._gust = self._gust * a + self.gust_sigma_m_s * math.sqrt(
                1.0 - a * a
            ) * self.rng.normal(0.0, 1.0, 2)

    def velocity(self) -> tuple[float, float]:
        """Current air velocity (east, north), m/s."""
        e = self.mean[0] + float(self._gust[0])
        n = self.mean[1] + float(self._gust[1])
        for ev in self.events:
            if ev.start_s <= self._t < ev.start_s + ev.duration_s:
                ge, gn = wind_vector(ev.speed_m_s, ev.from_deg)
                e += ge
                n += gn
        return (e, n)

"""Simulated time, advanced only by the world's step: a mission runs as fast as the CPU allows."""

from __future__ import annotations


class SimClock:
    """Seconds of simulated time since the world was created.

    The clock knows nothing of asyncio: the vehicle backend that drives the world
    wakes its sleepers after each step (``aqr_field.vehicles.sim``).
    """

    def __init__(self, start_s: float = 0.0):
        self._t = float(start_s)

    def now(self) -> float:
        """Current simulated time, s."""
        return self._t

    def advance(self, dt_s: float) -> float:
        """Move time forward by ``dt_s`` seconds and return the new time."""
        if dt_s < 0:
            raise ValueError(f"time cannot run backwards (dt_s={dt_s})")
        self._t += dt_s
        return self._t

"""Battery: charge drained by time aloft and by speed through the air, with a low-battery fault.

The drain rate, in fractions of capacity per second, is

    r = (1 / capacity_s) * (1 + k_air * (v_air / 10 m/s)^2 + k_climb * max(v_up, 0) / 2 m/s)

when armed and airborne (``capacity_s`` = the mission's hover endurance), a tenth
of the hover rate when armed on the ground, and nothing disarmed. Voltage follows a
linear 4S LiPo curve, 3.5 V to 4.2 V per cell.
"""

from __future__ import annotations


class Battery:
    def __init__(
        self,
        capacity_min: float = 20.0,
        remaining_frac: float = 1.0,
        k_air: float = 0.3,
        k_climb: float = 0.3,
        cells: int = 4,
    ):
        if capacity_min <= 0:
            raise ValueError(f"capacity_min must be positive, got {capacity_min}")
        self.capacity_s = capacity_min * 60.0
        self.remaining_frac = float(remaining_frac)
        self.k_air = k_air
        self.k_climb = k_climb
        self.cells = cells
        self.used_frac = 0.0

    def drain_rate(self, airborne: bool, armed: bool, air_speed_m_s: float, up_m_s: float) -> float:
        """Fraction of capacity per second at this flight condition."""
        if not armed:
            return 0.0
        hover = 1.0 / self.capacity_s
        if not airborne:
            return 0.1 * hover
        return hover * (
            1.0 + self.k_air * (air_speed_m_s / 10.0) ** 2 + self.k_climb * max(up_m_s, 0.0) / 2.0
        )

    def step(
        self, dt_s: float, airborne: bool, armed: bool, air_speed_m_s: float, up_m_s: float
    ) -> None:
        used = self.drain_rate(airborne, armed, air_speed_m_s, up_m_s) * dt_s
        used = min(used, self.remaining_frac)
        self.remaining_frac -= used
        self.used_frac += used

    def inject_drop(self, to_frac: float) -> None:
        """Fault switch: the charge falls to ``to_frac`` at once (a failing cell, a cold pack)."""
        self.remaining_frac = min(self.remaining_frac, max(0.0, to_frac))

    @property
    def voltage_v(self) -> float:
        return self.cells * (3.5 + 0.7 * self.remaining_frac)

"""Failsafe decisions, named and meant as PX4's own, evaluated by the executor per vehicle.

| ours        | PX4 parameter               | trigger                                   | action |
|-------------|-----------------------------|-------------------------------------------|--------|
| geofence    | GF_ACTION (= 3, Return)     | filtered position outside the fence, or   | RTL    |
|             | GF_MAX_VER_DIST             | above its ceiling                         |        |
| low battery | COM_LOW_BAT_ACT (= 3)       | charge left after flying home would fall  | RTL    |
|             | BAT_LOW_THR                 | below the mission's reserve               |        |
| link loss   | NAV_DLL_ACT, COM_DL_LOSS_T  | no telemetry: hold (the vehicle loiters   | hold,  |
|             |                             | at its last setpoint); after the mission's| then   |
|             |                             | timeout the autopilot returns on its own  | RTL    |
| GPS glitch  | EKF2_GPS_P_GATE             | fix outside the 5-sigma innovation gate   | reject |
| command     | (MAVSDK retries)            | refused / unanswered ``command_retries``  | hold,  |
|             |                             | times                                     | RTL,   |
|             |                             |                                           | land   |
| interrupt   | -                           | Ctrl-C / SIGINT                           | RTL    |

Everything here is synchronous arithmetic; the executor acts on the verdicts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from aqr_field.planning.energy import RETURN_MARGIN, FlightModel

__all__ = [
    "GF_ACTION",
    "COM_LOW_BAT_ACT",
    "NAV_DLL_ACT",
    "SAFE_ABORT_SEQUENCE",
    "return_energy_frac",
    "low_battery",
    "LinkWatch",
]

GF_ACTION = "RTL"
COM_LOW_BAT_ACT = "RTL"
NAV_DLL_ACT = "RTL"
# after a command has failed every retry: the gentlest action the vehicle still obeys
SAFE_ABORT_SEQUENCE = ("rtl", "land", "hold")


def return_energy_frac(
    model: FlightModel, distance_home_m: float, alt_rel_m: float, rtl_alt_m: float
) -> float:
    """Fraction of a full battery needed to fly home and land from here: the planner's own
    battery model (``planning.energy``), with its ``RETURN_MARGIN`` for headwind and detours."""
    return RETURN_MARGIN * model.return_home(distance_home_m, alt_rel_m, rtl_alt_m).frac


def low_battery(remaining_frac: float, reserve_frac: float, return_frac: float) -> bool:
    """COM_LOW_BAT_ACT: return now if the charge left after flying home is under the reserve."""
    return remaining_frac - return_frac < reserve_frac


@dataclass
class LinkWatch:
    """Link state from telemetry age: lost after ``lost_after_s`` of silence.

    ``timeout_s`` is the mission's ``link_loss_timeout_s`` (PX4 COM_DL_LOSS_T): the
    autopilot holds until then and returns on its own (NAV_DLL_ACT) after it.
    """

    lost_after_s: float = 2.0
    timeout_s: float = 10.0
    last_heard_s: float = -math.inf
    lost_since_s: float | None = None

    def heard(self, t_s: float) -> bool:
        """Telemetry arrived at ``t_s``; True if that ends an outage."""
        self.last_heard_s = t_s
        if self.lost_since_s is not None:
            self.lost_since_s = None
            return True
        return False

    def check(self, t_s: float) -> str | None:
        """``"lost"`` when an outage starts now, ``"timeout"`` once it passes the timeout."""
        if self.lost_since_s is None:
            if t_s - self.last_heard_s > self.lost_after_s:
                self.lost_since_s = self.last_heard_s
                return "lost"
            return None
        return "timeout" if t_s - self.lost_since_s > self.timeout_s else None

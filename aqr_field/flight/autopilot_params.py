"""The PX4 parameters a mission relies on: what they must be, read, set where asked, journalled.

The executor's failsafes assume the autopilot acts on its own when it must (the link
is gone, the battery is critical, the fence is crossed), so preflight reads PX4's
failsafe parameters and, with ``safety.autopilot_failsafes: set`` (the default),
sets those that differ; with ``check`` it refuses a vehicle whose values differ.
PX4's defaults are not what a mission needs: ``NAV_DLL_ACT = 0`` (link loss: no
action) and ``COM_LOW_BAT_ACT = 0`` (warn only), ``RTL_RETURN_ALT = 60`` m (above
most fences), ``COM_OBL_RC_ACT = 0`` (offboard setpoints lost: Position mode, which
with no RC sank at 0.6 m/s on PX4 SITL). Under ``--backend sitl`` PX4's battery
simulation is also set to drain over the mission's capacity (``SIM_BAT_DRAIN``) down
to empty (``SIM_BAT_MIN_PCT``), so a rehearsal meets the low-battery failsafe where
the flight would. With the mission fence given to the autopilot
(``safety.autopilot_fence: upload``) PX4's parameter fence, a cylinder around home
(``GF_MAX_HOR_DIST``, ``GF_MAX_VER_DIST``), is set around the mission's fence as a
backstop: it needs no mission storage, so it holds on an autopilot
that refuses the polygon upload, and with the link gone.

A read or set that goes unanswered (MAVSDK's param plugin times out now and then on a
loaded link) is tried ``PARAM_TRIES`` times, ``PARAM_RETRY_S`` apart, before preflight
fails with one line naming the parameter; a refusal is not retried.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

from aqr_field.errors import CommandTimeout, VehicleError

__all__ = [
    "AutopilotParam",
    "apply_params",
    "describe_params",
    "failsafe_params",
    "fence_cylinder_params",
    "sitl_battery_params",
]

PARAM_TRIES = 3
PARAM_RETRY_S = 1.0  # wall seconds between tries
MIN_LINK_LOSS_T_S = 3  # PX4 counts GCS heartbeats (1 Hz): fewer than three is a hair trigger
# PX4 measures the cylinder from its home (which can sit below the resting vehicle) on
# its own estimate: this much wider and higher than the mission's fence, so aqr-fly's
# own fence is met first and the cylinder only acts when that one did not
FENCE_CYLINDER_MARGIN_M = 2.0
OFFBOARD_LOSS_ACT = {"hold": 5, "return": 3}  # safety.offboard_loss -> PX4 COM_OBL_RC_ACT


@dataclass(frozen=True)
class AutopilotParam:
    """One parameter the run needs: PX4 name, INT32 or REAL32, value, and why.

    A ``limit`` is a bound the mission needs at most: the autopilot's own tighter value
    (above 0, PX4's "off") is kept, never loosened to the mission's.
    """

    name: str
    value: float
    integer: bool
    meaning: str
    limit: bool = False


def failsafe_params(mission: Any, time_scale: float = 1.0) -> list[AutopilotParam]:
    """PX4's failsafes as the mission's own: return on link loss, low battery and fence breach.

    ``time_scale`` is the vehicle's sim seconds per wall second (a sped-up MAVLink sim):
    PX4 times the link loss on the wall clock, so the mission's timeout is divided by it.
    """
    link_s = max(MIN_LINK_LOSS_T_S, round(mission.safety.link_loss_timeout_s / time_scale))
    return [
        AutopilotParam("NAV_DLL_ACT", 2, True, "link loss: return (PX4 default 0: no action)"),
        AutopilotParam("COM_DL_LOSS_T", link_s, True, "link-loss timeout, s"),
        AutopilotParam("GF_ACTION", 3, True, "geofence breach: return"),
        AutopilotParam("COM_LOW_BAT_ACT", 3, True, "battery: return when critical, land at empty"),
        AutopilotParam(
            "RTL_RETURN_ALT", mission.altitudes.scout_m, False, "return altitude: the scout's, m"
        ),
        AutopilotParam(
            "COM_OBL_RC_ACT", OFFBOARD_LOSS_ACT[mission.safety.offboard_loss], True,
            f"offboard setpoints lost: {mission.safety.offboard_loss} "
            "(PX4 default 0: Position mode, which sinks with no RC)",
        ),
    ]


def fence_cylinder_params(fence: Any, home_enu: tuple[float, float]) -> list[AutopilotParam]:
    """PX4's cylinder fence around home just enclosing the mission's ``fence`` (a
    ``field.geo.Geofence``): its farthest vertex from ``home_enu`` and its ceiling, each
    ``FENCE_CYLINDER_MARGIN_M`` out, rounded up to a whole metre."""
    reach = max(math.hypot(e - home_enu[0], n - home_enu[1]) for e, n in fence.polygon_enu)
    return [
        AutopilotParam("GF_MAX_HOR_DIST", math.ceil(reach + FENCE_CYLINDER_MARGIN_M), False,
                       "fence backstop: distance from home, m", limit=True),
        AutopilotParam("GF_MAX_VER_DIST", math.ceil(fence.max_alt_m + FENCE_CYLINDER_MARGIN_M),
                       False, "fence backstop: height above home, m", limit=True),
    ]


def sitl_battery_params(mission: Any) -> list[AutopilotParam]:
    """PX4 SITL's simulated battery drained over the mission's capacity, down to empty."""
    return [
        AutopilotParam(
            "SIM_BAT_DRAIN", mission.battery.capacity_min * 60.0, False, "full to empty armed, s"
        ),
        AutopilotParam("SIM_BAT_MIN_PCT", 0.0, False, "lowest simulated charge, %"),
    ]


def _holds(param: AutopilotParam, value: float) -> bool:
    """``value`` serves the mission: the one it needs, or a limit's own tighter one."""
    if param.limit and 0.0 < value <= param.value:
        return True
    if param.integer:
        return int(round(value)) == int(round(param.value))
    return math.isclose(value, param.value, rel_tol=1e-4, abs_tol=1e-3)


async def _patiently(what: str, vehicle: Any, call: Callable[[], Awaitable[Any]]) -> Any:
    """``call()``, tried again after a timeout; ``VehicleError`` naming ``what`` at the end."""
    for attempt in range(1, PARAM_TRIES + 1):
        try:
            return await call()
        except CommandTimeout as err:
            if attempt == PARAM_TRIES:
                raise VehicleError(
                    f"{vehicle.name}: {what}: no answer in {PARAM_TRIES} tries ({err})"
                ) from None
            await asyncio.sleep(PARAM_RETRY_S)


async def apply_params(vehicle: Any, params: list[AutopilotParam], set_them: bool) -> list[dict]:
    """Read each of ``params`` on ``vehicle``; set those that differ when ``set_them``.

    Returns one record per parameter (``name, was, now, want, set``) for the journal;
    ``VehicleError`` lists every parameter that does not hold the value it needs.
    """
    records, wrong = [], []
    for p in params:
        def read(p: AutopilotParam = p) -> Awaitable[float]:
            return vehicle.get_param(p.name, p.integer)

        was = await _patiently(f"reading PX4 parameter {p.name}", vehicle, read)
        now, changed = was, False
        if not _holds(p, was) and set_them:
            await _patiently(f"setting PX4 parameter {p.name} to {p.value:g}", vehicle,
                             lambda p=p: vehicle.set_param(p.name, p.value, p.integer))
            now = await _patiently(f"reading PX4 parameter {p.name}", vehicle, read)
            changed = True
        records.append(
            {"name": p.name, "was": was, "now": now, "want": p.value, "set": changed,
             "kept_tighter": p.limit and 0.0 < now < p.value, "meaning": p.meaning}
        )
        if not _holds(p, now):
            wrong.append(f"{p.name} = {now:g}, needs {p.value:g} ({p.meaning})")
    if wrong:
        how = "could not be set" if set_them else "differ (safety.autopilot_failsafes: check)"
        raise VehicleError(f"{vehicle.name}: autopilot parameters {how}: " + "; ".join(wrong))
    return records


def describe_params(records: list[dict]) -> str:
    """``apply_params``' records in one line: ``NAME was -> now`` where set, else ``NAME now``."""
    return ", ".join(
        f"{r['name']} {r['was']:g} -> {r['now']:g}" if r["set"]
        else f"{r['name']} {r['now']:g}" + (
            f" (kept: tighter than the mission's {r['want']:g})" if r["kept_tighter"] else "")
        for r in records
    )

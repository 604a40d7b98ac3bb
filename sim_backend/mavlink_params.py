"""The PX4 parameters the MAVLink sim autopilot serves, with PX4's names, types and meanings.

Only parameters the simulator acts on (or MAVSDK reads) are listed: a client that
sets ``MIS_TAKEOFF_ALT`` or ``NAV_DLL_ACT`` sees the sim behave as PX4 would.
INT32 values travel byte-wise inside PARAM_VALUE's float field, as PX4 sends
them (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

INT32 = mavlink2.MAV_PARAM_TYPE_INT32
REAL32 = mavlink2.MAV_PARAM_TYPE_REAL32


@dataclass(frozen=True)
class ParamSpec:
    name: str
    kind: int  # MAV_PARAM_TYPE_INT32 or MAV_PARAM_TYPE_REAL32
    default: float
    meaning: str
    low: float = -math.inf  # PX4's own min / max: a value outside is refused
    high: float = math.inf


PX4_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("MAV_SYS_ID", INT32, 1, "MAVLink system ID", 1, 250),
    ParamSpec("MAV_TYPE", INT32, mavlink2.MAV_TYPE_QUADROTOR, "vehicle type"),
    ParamSpec("MIS_TAKEOFF_ALT", REAL32, 2.5, "takeoff altitude above home, m", 0.0, 80.0),
    ParamSpec("MPC_XY_CRUISE", REAL32, 5.0, "reposition (goto) speed, m/s", 0.0, 25.0),
    ParamSpec("MPC_XY_VEL_MAX", REAL32, 12.0, "maximum horizontal speed, m/s", 0.0, 25.0),
    # how a mission's fly-through waypoint is turned (PX4's defaults): at most
    # sqrt(MPC_XY_TRAJ_P * MPC_ACC_HOR * r * tan(alpha / 2)) through it, r its acceptance
    # radius (NAV_ACC_RAD's 2 m multicopter share where it has none), alpha between the legs
    ParamSpec("MPC_ACC_HOR", REAL32, 3.0, "auto modes' horizontal acceleration, m/s^2", 2.0, 15.0),
    ParamSpec("MPC_XY_TRAJ_P", REAL32, 0.5, "share of MPC_ACC_HOR used in turns", 0.1, 1.0),
    ParamSpec("MPC_Z_VEL_MAX_UP", REAL32, 2.0, "maximum climb rate, m/s", 0.5, 10.0),
    ParamSpec("MPC_Z_VEL_MAX_DN", REAL32, 1.5, "maximum descent rate, m/s", 0.5, 4.0),
    ParamSpec("MPC_LAND_SPEED", REAL32, 0.7, "landing descent rate, m/s", 0.6, 4.0),
    ParamSpec("RTL_RETURN_ALT", REAL32, 20.0, "return altitude above home, m", 0.0, 150.0),
    ParamSpec("COM_DISARM_LAND", REAL32, 2.0, "auto-disarm this long after landing, s", -1.0, 20.0),
    # PX4's default, as PX4 SITL showed: no link-loss action until a client sets one
    ParamSpec("NAV_DLL_ACT", INT32, 0, "link-loss action: 0 off, 1 hold, 2 return, 3 land", 0, 6),
    ParamSpec("COM_DL_LOSS_T", INT32, 10, "link-loss timeout (no GCS heartbeat), s", 1, 300),
    ParamSpec(
        "COM_FAIL_ACT_T", REAL32, 5.0, "hold this long before a failsafe action, s", 0.0, 25.0
    ),
    ParamSpec(
        "COM_OF_LOSS_T", REAL32, 1.0, "offboard setpoints silent this long: lost, s", 0.0, 60.0
    ),
    # PX4's default 0 (Position mode): with no RC, PX4 SITL sank at about 0.6 m/s in it
    ParamSpec(
        "COM_OBL_RC_ACT", INT32, 0,
        "offboard-loss mode: 0 position, 1 altitude, 2 stabilized, 3 return, 4 land, 5 hold",
        0, 7,
    ),
    ParamSpec(
        "COM_LOW_BAT_ACT", INT32, 3, "battery action: 0 warn, 2 land, 3 return then land", 0, 3
    ),
    ParamSpec("BAT_LOW_THR", REAL32, 0.15, "low battery level, fraction", 0.12, 0.5),
    ParamSpec("BAT_CRIT_THR", REAL32, 0.07, "critical battery level, fraction", 0.05, 0.5),
    ParamSpec("BAT_EMERGEN_THR", REAL32, 0.05, "emergency battery level, fraction", 0.03, 0.5),
    ParamSpec(
        "GF_ACTION", INT32, 2, "geofence action: 0 none, 1 warn, 2 hold, 3 return, 5 land", 0, 5
    ),
    ParamSpec(
        "GF_MAX_HOR_DIST", REAL32, 0.0, "maximum distance from home, m (0 = off)", 0.0, 10000.0
    ),
    ParamSpec(
        "GF_MAX_VER_DIST", REAL32, 0.0, "maximum height above home, m (0 = off)", 0.0, 10000.0
    ),
    ParamSpec(
        "EKF2_GPS_P_GATE",
        REAL32,
        5.0,
        "GPS position innovation gate, standard deviations",
        1.0,
        10.0,
    ),
    ParamSpec("CAL_GYRO0_ID", INT32, 1310988, "gyro calibrated (device id)"),
    ParamSpec("CAL_ACC0_ID", INT32, 1310988, "accelerometer calibrated (device id)"),
    ParamSpec("CAL_MAG0_ID", INT32, 197388, "magnetometer calibrated (device id)"),
)


def encode(kind: int, value: float) -> float:
    """The float carried in PARAM_VALUE: INT32 bytes reinterpreted (PX4 byte-wise encoding)."""
    if kind == INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def decode(kind: int, wire: float) -> float:
    if kind == INT32:
        return float(struct.unpack("<i", struct.pack("<f", wire))[0])
    return float(wire)


class ParamStore:
    """Parameter values by name, in ``PX4_PARAMS`` order (the order PARAM_VALUE indices use)."""

    def __init__(self, overrides: dict[str, float] | None = None):
        self.specs = {spec.name: spec for spec in PX4_PARAMS}
        self.names = [spec.name for spec in PX4_PARAMS]
        self.values = {spec.name: float(spec.default) for spec in PX4_PARAMS}
        for name, value in (overrides or {}).items():
            self.set(name, value)

    def __getitem__(self, name: str) -> float:
        return self.values[name]

    def set(self, name: str, value: float) -> float:
        """Store ``value`` (rounded for INT32); raise ``KeyError`` for an unknown name."""
        spec = self.specs[name]
        if not math.isfinite(value):
            raise ValueError(f"{name}: value must be finite")
        if not spec.low <= value <= spec.high:
            raise ValueError(f"{name}: {value:g} is outside {spec.low:g}..{spec.high:g}")
        self.values[name] = float(round(value)) if spec.kind == INT32 else float(value)
        return self.values[name]

    def index(self, name: str) -> int:
        return self.names.index(name)

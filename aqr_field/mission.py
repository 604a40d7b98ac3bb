"""The mission file: a pydantic schema of the YAML and ``load_mission(path) -> Mission``.

Every section rejects unknown keys, so a typo (``scout_alt`` for ``scout_m``) is an
error, not a silently ignored setting. ``load_mission`` collects every problem in the
file and raises one ``MissionError`` holding one line per problem, each naming the file
and the field path (``missions/x.yaml: vehicles[1].connection: ...``).
"""

from __future__ import annotations

import difflib
import ipaddress
import math
import re
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from aqr_field.bounded_read import FileRefused, read_bounded
from aqr_field.errors import MissionError
from aqr_field.field.geo import Geofence, GridMap, fence_polygon_problem, lat_lon_wrap_problem
from aqr_field.yaml_depth import load_yaml

__all__ = [
    "Altitudes",
    "Bounds",
    "Mission",
    "VehicleSpec",
    "load_mission",
    "parse_connection_url",
]

# a field this big is almost certainly a typo in the bounds (beyond visual line of sight
# many times over for the small drones the toolkit is for)
MAX_FIELD_SIZE_M = 20_000.0
MAX_CAPTURE_VEHICLES = 2
# the closest spacing in a coffee block (plants 1.5 m apart along a row; SPEC): a smaller
# scout cell holds no whole plant, and the scout, whose GPS errs by metres, cannot tell
# it from its neighbours (an 8 m x 6 m field cut 10 x 10 flew 1,683 m to a low battery)
MIN_CELL_M = 1.5
MAX_FILE_BYTES = 1 << 20  # a mission is a few KB; refuse to parse anything absurd

PositiveFloat = Annotated[float, Field(gt=0)]
NonNegativeFloat = Annotated[float, Field(ge=0)]


def _problem(field: str | None, message: str) -> PydanticCustomError:
    """A validation error about sub-field ``field`` of the model being validated."""
    return PydanticCustomError("mission", "{message}", {"message": message, "sub_field": field})


class _Section(BaseModel):
    # strict: YAML already types its values; "15 m" or "yes" where a number belongs is an
    # error rather than a guess
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)


# ---------------------------------------------------------------------------- field
class Bounds(_Section):
    """A north-aligned lat/lon box (the paper's Eq. 7), degrees."""

    lat_min: Annotated[float, Field(ge=-90, le=90)]
    lon_min: Annotated[float, Field(ge=-180, le=180)]
    lat_max: Annotated[float, Field(ge=-90, le=90)]
    lon_max: Annotated[float, Field(ge=-180, le=180)]

    @model_validator(mode="after")
    def _ordered(self) -> Bounds:
        if self.lat_min >= self.lat_max:
            raise _problem("lat_max", f"must be greater than lat_min ({self.lat_min}), "
                                      f"got {self.lat_max}")
        if self.lon_min >= self.lon_max:
            raise _problem("lon_max", f"must be greater than lon_min ({self.lon_min}), "
                                      f"got {self.lon_max} (fields across the antimeridian "
                                      "are not supported)")
        return self


class Corner(_Section):
    """The field's origin corner (col 0, row 0), degrees."""

    lat: Annotated[float, Field(gt=-90, lt=90)]
    lon: Annotated[float, Field(ge=-180, le=180)]


class GcpSpec(_Section):
    """A ground control point: an ArUco marker (``perception.gcp.ARUCO_DICTIONARY``,
    ids 0-49) laid flat, the WGS84 lat/lon and metres AMSL of its centre."""

    id: Annotated[int, Field(ge=0, le=49)]
    lat: Annotated[float, Field(ge=-90, le=90)]
    lon: Annotated[float, Field(ge=-180, le=180)]
    alt: Annotated[float, Field(ge=-500, le=9000)]


class FieldSpec(_Section):
    """Either ``bounds``, or ``corner`` + ``heading_deg`` + ``width_m`` + ``length_m``."""

    bounds: Bounds | None = None
    corner: Corner | None = None
    heading_deg: Annotated[float, Field(ge=-360, le=360)] | None = None
    width_m: PositiveFloat | None = None
    length_m: PositiveFloat | None = None
    ground_alt_amsl_m: Annotated[float, Field(ge=-500, le=9000)] = 0.0
    # the planting geometry (SPEC "Real inputs"): rows along the field's length, this far
    # apart across it; plants this far apart along a row. Every gate of the map derives
    # from it; dense Brazilian blocks are 2.5 m x 0.7 m
    row_spacing_m: Annotated[float, Field(ge=0.5, le=20)] = 3.5
    plant_spacing_m: Annotated[float, Field(ge=0.3, le=10)] = 1.5
    # surveyed markers the map is registered to, here or in an OpenDroneMap gcp_list.txt
    gcps: list[GcpSpec] = []
    gcp_file: str | None = None
    gcp_size_m: Annotated[float, Field(ge=0.2, le=5)] = 1.0  # the marker's printed side

    @model_validator(mode="after")
    def _one_shape(self) -> FieldSpec:
        ids = [g.id for g in self.gcps]
        for i, marker in enumerate(ids):
            if marker in ids[:i]:
                raise _problem(f"gcps[{i}].id",
                               f"marker {marker} is already gcps[{ids.index(marker)}]")
        corner_keys = {"corner": self.corner, "heading_deg": self.heading_deg,
                       "width_m": self.width_m, "length_m": self.length_m}
        given = [k for k, v in corner_keys.items() if v is not None]
        if self.bounds is not None:
            if given:
                raise _problem(given[0], "give either bounds or corner + heading_deg + "
                                         "width_m + length_m, not both")
            return self
        if not given:
            raise _problem("bounds", "the field needs bounds, or corner + heading_deg + "
                                     "width_m + length_m")
        missing = [k for k in corner_keys if k not in given]
        if missing:
            raise _problem(missing[0], "required when the field is given by its corner")
        return self


class GridSpec(_Section):
    cols: Annotated[int, Field(ge=1, le=100)] = 10
    rows: Annotated[int, Field(ge=1, le=100)] = 10


class CaptureGridSpec(GridSpec):
    cols: Annotated[int, Field(ge=1, le=100)] = 5
    rows: Annotated[int, Field(ge=1, le=100)] = 5


# ---------------------------------------------------------------------------- flight
class Altitudes(_Section):
    """Flight altitudes, metres above the field's ground."""

    scout_m: PositiveFloat = 15.0
    capture_m: PositiveFloat = 4.0
    orbit_passes_m: Annotated[list[PositiveFloat], Field(min_length=1, max_length=10)] = [0.5, 2.0]

    @model_validator(mode="after")
    def _ordered(self) -> Altitudes:
        if self.capture_m >= self.scout_m:
            raise _problem("capture_m", f"must be below scout_m ({self.scout_m:g} m), "
                                        f"got {self.capture_m:g} m")
        for i, h in enumerate(self.orbit_passes_m):
            if h >= self.scout_m:
                raise _problem(f"orbit_passes_m[{i}]",
                               f"must be below scout_m ({self.scout_m:g} m), got {h:g} m")
        return self


class Speeds(_Section):
    """Horizontal cruise and capture speeds, vertical climb/descent speed, m/s."""

    cruise_m_s: Annotated[float, Field(gt=0, le=25)] = 5.0
    capture_m_s: Annotated[float, Field(gt=0, le=25)] = 2.0
    climb_m_s: Annotated[float, Field(gt=0, le=10)] = 2.0


class ScoutCameraSpec(_Section):
    """The scout's camera: where frames come from, their size and FoV, pitch and timing.

    ``source``: ``sim`` (the simulator renders the view), a device index (``0``), a
    video file, an ``rtsp://``/``udp://``/``http://`` stream URL, or a GStreamer
    pipeline ending in ``appsink``. ``latency_s`` is how long a frame takes from
    exposure to receipt (it picks the pose a frame is georeferenced from).
    """

    source: str | Annotated[int, Field(ge=0, le=99)] = "sim"
    width: Annotated[int, Field(ge=32, le=7680)] = 640
    height: Annotated[int, Field(ge=32, le=4320)] = 360
    hfov_deg: Annotated[float, Field(gt=1, lt=179)] = 60.0
    pitch_deg: Annotated[float, Field(ge=-90, le=0)] = -90.0
    period_s: Annotated[float, Field(ge=0.05, le=10)] = 1.0
    latency_s: Annotated[float, Field(ge=0, le=5)] = 0.0

    @field_validator("source")
    @classmethod
    def _source(cls, source: str | int) -> str | int:
        if isinstance(source, str) and not source.strip():
            raise _problem(None, "an empty source; use sim, a device index, a video file, "
                                 "a stream URL or a GStreamer pipeline")
        return source


class ScoutSpec(_Section):
    """``flight``: how the route is flown. ``trajectory`` (default): as position +
    velocity + acceleration setpoints along the route timed in advance (PX4 OFFBOARD),
    so the autopilot tracks a planned motion; ``velocity``: as velocity setpoints from a
    pure-pursuit guidance (PX4 OFFBOARD); ``mission``: the whole route uploaded before
    it is flown as the autopilot's own mission (PX4 AUTO.MISSION: fly-through waypoints
    at the cell centres with the cruise speed, an INSPECT a waypoint holding the hover),
    which PX4 flies on its own cornering limits; an upload the autopilot refuses falls
    back to ``trajectory``. A backend without offboard control or missions (the
    in-process sim) flies ``reposition``: each cell a reposition aimed beyond it, which
    PX4 decelerates into."""

    route: Literal["value-coverage", "greedy", "lawnmower"] = "value-coverage"
    steps: Annotated[int, Field(ge=1, le=10_000)] = 200
    flight: Literal["trajectory", "velocity", "mission", "reposition"] = "trajectory"
    # model: the package's ONNX detector on the camera's frames (flights); oracle: the
    # paper's proximity sensor, which only a simulator has (training and comparison)
    detector: Literal["model", "oracle"] = "model"
    confidence: Annotated[float, Field(gt=0, lt=1)] = 0.25  # the detector's score threshold
    iou: Annotated[float, Field(gt=0, lt=1)] = 0.5  # its class-wise NMS overlap
    camera: ScoutCameraSpec = ScoutCameraSpec()


class CaptureSpec(_Section):
    """``policy``: ``planner`` (default: detection-driven tours that fit the battery),
    ``dqn`` (the paper's policy over the top-K region, with the flight action mask);
    ``dqn-unmasked`` and ``random`` (uniform over the masked actions) are for comparison.
    ``steps`` and ``top_k`` are the DQN's."""

    policy: Literal["planner", "dqn", "dqn-unmasked", "random"] = "planner"
    steps: Annotated[int, Field(ge=1, le=10_000)] = 50
    top_k: Annotated[int, Field(ge=1)] = 5


class OrbitSpec(_Section):
    radius_m: Annotated[float, Field(gt=0, le=20)] = 1.2
    azimuths: Annotated[int, Field(ge=1, le=36)] = 6


class GeofenceSpec(_Section):
    """A margin (metres) around the field or an explicit ``polygon`` of ``[lat, lon]``."""

    margin_m: Annotated[float, Field(ge=0, le=1000)] | None = None
    polygon: Annotated[list[list[float]], Field(min_length=3)] | None = None
    max_alt_m: PositiveFloat = 40.0

    @field_validator("polygon")
    @classmethod
    def _vertices(cls, polygon: list[list[float]] | None) -> list[list[float]] | None:
        if polygon is None:
            return None
        for i, vertex in enumerate(polygon):
            if len(vertex) != 2:
                raise _problem(f"[{i}]", f"a vertex is [lat, lon], got {vertex}")
            lat, lon = vertex
            if not (-90 <= lat <= 90 and -180 <= lon <= 180):
                raise _problem(f"[{i}]", f"[lat, lon] out of range: {vertex}")
        return polygon

    @model_validator(mode="after")
    def _one_shape(self) -> GeofenceSpec:
        if self.margin_m is not None and self.polygon is not None:
            raise _problem("polygon", "give either margin_m or polygon, not both")
        return self


class BatterySpec(_Section):
    reserve_frac: Annotated[float, Field(ge=0, lt=1)] = 0.25
    capacity_min: Annotated[float, Field(gt=0, le=600)] = 20.0


class SafetySpec(_Section):
    min_clearance_m: NonNegativeFloat = 0.5
    # the highest any flight altitude may be, above the field's ground (the usual legal limit)
    ceiling_agl_m: PositiveFloat = 120.0
    # a vehicle farther than this from the field is not this mission's: never armed
    max_vehicle_distance_m: PositiveFloat = 500.0
    link_loss_timeout_s: Annotated[float, Field(gt=0, le=600)] = 10.0
    command_retries: Annotated[int, Field(ge=0, le=20)] = 3
    # the least height above the ground any orbit pass is flown at (passes below it are
    # raised to it), measured from where the vehicle rests before take-off: a real
    # autopilot's home can sit below the resting vehicle (PX4 SITL: 0.3-0.6 m)
    min_agl_m: Annotated[float, Field(ge=0, le=10)] = 0.5
    # the autopilot's own failsafe parameters (NAV_DLL_ACT, GF_ACTION, ...): ``set`` them
    # to the mission's at preflight, or only ``check`` them and refuse a vehicle that differs
    autopilot_failsafes: Literal["set", "check"] = "set"
    # what the autopilot does when aqr-fly's offboard setpoints stop (PX4 COM_OBL_RC_ACT,
    # set with the failsafes): ``hold`` where it is (the link-loss return follows if the
    # link is gone too), or ``return`` home; never PX4's default Position mode, which
    # with no RC sinks
    offboard_loss: Literal["hold", "return"] = "hold"
    # upload: the mission's fence goes to the autopilot at preflight as an inclusion
    # polygon (MAVSDK geofence plugin), and PX4's cylinder around home (GF_MAX_HOR_DIST,
    # GF_MAX_VER_DIST) is set just around it, so PX4 keeps it (GF_ACTION) with the link
    # lost; a refused upload is said and journalled, aqr-fly's own fence holds either way
    autopilot_fence: Literal["upload", "off"] = "upload"


# ---------------------------------------------------------------------------- vehicles
_NET_URL = re.compile(r"^(udpin|udpout|tcpin|tcpout)://([^:/]*):(\d+)$")
_SERIAL_URL = re.compile(r"^(serial|serial_flowcontrol)://(/?[^:]+|[A-Za-z]+\d+):(\d+)$")
_HOSTNAME = re.compile(r"^[A-Za-z0-9]([A-Za-z0-9\-.]*[A-Za-z0-9])?$")
CONNECTION_FORMS = (
    "udpin://IP:PORT, udpout://HOST:PORT, tcpin://IP:PORT, tcpout://HOST:PORT, "
    "serial:///dev/DEVICE:BAUD or serial_flowcontrol:///dev/DEVICE:BAUD"
)


def parse_connection_url(url: str) -> dict[str, Any]:
    """Split a MAVSDK connection URL into its parts; ``ValueError`` says what is wrong.

    The rules are MAVSDK 2+'s (``cli_arg.cpp``): ``udpin``/``tcpin`` listen on a local
    IPv4 address (``0.0.0.0`` for every interface), ``udpout``/``tcpout`` send to a
    remote host, serial devices take a baud rate.
    """
    m = _NET_URL.match(url)
    if m:
        scheme, host, port = m.group(1), m.group(2), int(m.group(3))
        if not 1 <= port <= 65535:
            raise ValueError(f"port {port} is out of range 1-65535")
        if scheme.endswith("in"):
            try:
                ipaddress.IPv4Address(host)
            except ValueError:
                raise ValueError(
                    f"{scheme} listens on a local IPv4 address, got '{host}' "
                    f"(use 0.0.0.0 for every interface: {scheme}://0.0.0.0:{port})"
                ) from None
        elif host in ("", "0.0.0.0") or not _HOSTNAME.match(host):
            raise ValueError(f"{scheme} needs the remote host to send to, got '{host}'")
        return {"scheme": scheme, "host": host, "port": port}
    m = _SERIAL_URL.match(url)
    if m:
        baud = int(m.group(3))
        if baud < 1200:
            raise ValueError(f"baud rate {baud} is too low (e.g. 57600 or 921600)")
        return {"scheme": m.group(1), "device": m.group(2), "baud": baud}
    hint = ""
    if url.startswith(("udp://", "tcp://")):
        hint = f" ('{url.split(':')[0]}://' is deprecated in MAVSDK 2+; use e.g. udpin://)"
    raise ValueError(f"not a MAVSDK connection URL: '{url}'{hint}; use {CONNECTION_FORMS}")


class VehicleSpec(_Section):
    """One drone: its role in the pair, how to reach it, and its name in logs."""

    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,31}$")]
    role: Literal["scout", "capture", "both"]
    backend: Literal["sim", "mavsdk"]
    connection: str | None = None
    # the camera: on a pitchable gimbal, or fixed to the frame at mount_pitch_deg (0 level,
    # -90 straight down). PX4 SITL's SIH quad has no gimbal: a nadir camera
    camera_mount: Literal["gimbal", "fixed"] = "gimbal"
    mount_pitch_deg: Annotated[float, Field(ge=-90, le=0)] = -90.0

    @model_validator(mode="after")
    def _connection(self) -> VehicleSpec:
        if self.backend == "mavsdk":
            if self.connection is None:
                raise _problem("connection", "required for backend mavsdk, e.g. "
                                             "udpin://0.0.0.0:14540 or serial:///dev/ttyACM0:57600")
            try:
                parse_connection_url(self.connection)
            except ValueError as err:
                raise _problem("connection", str(err)) from None
        elif self.connection is not None:
            raise _problem("connection", "only used with backend mavsdk (this vehicle is sim)")
        if self.camera_mount == "gimbal" and self.mount_pitch_deg != -90.0:
            raise _problem("mount_pitch_deg", "only used with camera_mount: fixed (a gimbal "
                                              "points the camera itself)")
        return self

    @property
    def fixed_pitch_deg(self) -> float | None:
        """The camera's pitch when it is fixed to the frame, None on a gimbal."""
        return self.mount_pitch_deg if self.camera_mount == "fixed" else None

    @property
    def flies_scout(self) -> bool:
        return self.role in ("scout", "both")

    @property
    def flies_capture(self) -> bool:
        return self.role in ("capture", "both")


# ---------------------------------------------------------------------------- sim
class WindSpec(_Section):
    mean_m_s: Annotated[float, Field(ge=0, le=25)] = 3.0
    direction_deg: Annotated[float, Field(ge=0, lt=360)] = 270.0  # blowing from, compass
    gust_sigma_m_s: Annotated[float, Field(ge=0, le=15)] = 1.0
    gust_tau_s: PositiveFloat = 5.0


class GpsGlitchSpec(_Section):
    """A fixed jump added to every fix for a while (the EKF innovation gate's test)."""

    start_s: NonNegativeFloat
    duration_s: PositiveFloat
    offset_enu_m: Annotated[list[float], Field(min_length=3, max_length=3)]


class GpsSpec(_Section):
    """The simulated receiver (``sim.gps``): how the simulated world errs, and the fix
    type it reports (default: what the mission's ``gps.kind`` promises)."""

    sigma_m: Annotated[float, Field(ge=0, le=50)] = 1.0
    bias_sigma_m: Annotated[float, Field(ge=0, le=50)] = 1.5
    bias_tau_s: PositiveFloat = 30.0
    glitch: GpsGlitchSpec | None = None
    fix: Literal["3d", "rtk_float", "rtk_fixed"] | None = None


# MAVLink GPS_FIX_TYPE (MAVSDK telemetry's FixType): what a receiver of each kind reports
FIX_TYPES = {"3d": 3, "dgps": 4, "rtk_float": 5, "rtk_fixed": 6}
# receiver kind: (white sigma m, bias sigma m, bias tau s) per horizontal axis, the defaults
# of the mission's ``gps:`` (docs/georeferencing.md): a u-blox M8 alone; with SBAS (WAAS,
# EGNOS: ~1 m 95 %); RTK fixed (2 cm)
GPS_RECEIVERS = {
    "standard": (1.0, 1.5, 30.0),
    "sbas": (0.5, 0.6, 60.0),
    "rtk": (0.02, 0.02, 30.0),
}


class ReceiverSpec(_Section):
    """The mission's GPS (``gps:``): the receiver the position filter and the map model,
    on real vehicles and in the simulator alike. Figures default to the kind's."""

    kind: Literal["standard", "sbas", "rtk"] = "standard"
    sigma_m: Annotated[float, Field(ge=0, le=50)]
    bias_sigma_m: Annotated[float, Field(ge=0, le=50)]
    bias_tau_s: PositiveFloat

    @model_validator(mode="before")
    @classmethod
    def _kind_defaults(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        # an unknown kind: the Literal names it; the figures are the standard's meanwhile
        sigma, bias, tau = GPS_RECEIVERS.get(data.get("kind"), GPS_RECEIVERS["standard"])
        return {"sigma_m": sigma, "bias_sigma_m": bias, "bias_tau_s": tau, **data}

    @property
    def expects_rtk(self) -> bool:
        return self.kind == "rtk"

    @property
    def fix_type(self) -> int:
        """The fix type a receiver of this kind reports (RTK fixed, or a 3-D fix)."""
        return FIX_TYPES["rtk_fixed"] if self.expects_rtk else FIX_TYPES["3d"]


class SimSpec(_Section):
    seed: Annotated[int, Field(ge=0)] = 0
    wind: WindSpec = WindSpec()
    gps: GpsSpec = GpsSpec()


# ---------------------------------------------------------------------------- mission
class Mission(_Section):
    """A whole mission file. Build it with :func:`load_mission` so paths resolve."""

    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")]
    description: str | None = None
    field: FieldSpec
    grid: GridSpec = GridSpec()
    capture_grid: CaptureGridSpec = CaptureGridSpec()
    altitudes: Altitudes = Altitudes()
    speeds: Speeds = Speeds()
    scout: ScoutSpec = ScoutSpec()
    capture: CaptureSpec = CaptureSpec()
    orbit: OrbitSpec = OrbitSpec()
    geofence: GeofenceSpec = GeofenceSpec()
    battery: BatterySpec = BatterySpec()
    safety: SafetySpec = SafetySpec()
    vehicles: Annotated[list[VehicleSpec], Field(min_length=1)]
    policy: str | None = None
    # an Ed25519 public key (the .pub of `aqr-fly keygen`): flight refuses a policy package
    # not signed by it (unsigned, or signed by another key)
    policy_public_key: str | None = None
    output: str
    gps: ReceiverSpec = ReceiverSpec()
    sim: SimSpec = SimSpec()

    _source: Path | None = PrivateAttr(default=None)

    @model_validator(mode="after")
    def _consistent(self) -> Mission:
        seen: dict[str, int] = {}
        for i, v in enumerate(self.vehicles):
            if v.name in seen:
                raise _problem(f"vehicles[{i}].name",
                               f"'{v.name}' is already the name of vehicles[{seen[v.name]}]")
            seen[v.name] = i
        for role, flies, most in (("scout", "flies_scout", 1),
                                  ("capture", "flies_capture", MAX_CAPTURE_VEHICLES)):
            holders = [i for i, v in enumerate(self.vehicles) if getattr(v, flies)]
            if not holders:
                raise _problem("vehicles", f"no vehicle flies the {role} role (role {role} "
                                           "or both)")
            if len(holders) > most:
                raise _problem(f"vehicles[{holders[most]}].role",
                               f"vehicles[{holders[0]}] already flies the {role} role; "
                               "give one scout and one or two capture vehicles, or one "
                               "'both'")
        capture = [i for i, v in enumerate(self.vehicles) if v.flies_capture]
        if len(capture) > 1 and self.capture.policy != "planner":
            raise _problem("capture.policy", f"two capture vehicles need the planner (the "
                                             f"{self.capture.policy} policy flies one region "
                                             "with one drone)")
        if any(self.vehicles[i].role == "both" for i in capture) and len(capture) > 1:
            raise _problem("vehicles", "a 'both' vehicle flies alone; give one scout and "
                                       "capture vehicles instead")
        if self.altitudes.scout_m > self.geofence.max_alt_m:
            raise _problem("altitudes.scout_m", f"{self.altitudes.scout_m:g} m is above the "
                                                f"geofence ceiling geofence.max_alt_m "
                                                f"({self.geofence.max_alt_m:g} m)")
        top = max([self.altitudes.scout_m, self.altitudes.capture_m,
                   *self.altitudes.orbit_passes_m])
        if top > self.safety.ceiling_agl_m:
            raise _problem("altitudes.scout_m", f"{top:g} m is above the ceiling "
                                                f"safety.ceiling_agl_m "
                                                f"({self.safety.ceiling_agl_m:g} m above ground)")
        if self.safety.min_agl_m >= self.altitudes.capture_m:
            raise _problem("safety.min_agl_m", f"{self.safety.min_agl_m:g} m must be below the "
                                               f"capture altitude altitudes.capture_m "
                                               f"({self.altitudes.capture_m:g} m)")
        cells = self.grid.cols * self.grid.rows
        if self.capture.top_k > cells:
            raise _problem("capture.top_k", f"{self.capture.top_k} is more than the grid's "
                                            f"{cells} cells")
        try:
            grid = self.grid_map()
        except ValueError as err:
            raise _problem("field", str(err)) from None
        if max(grid.width_m, grid.length_m) > MAX_FIELD_SIZE_M:
            raise _problem("field", f"{grid.width_m:.0f} m x {grid.length_m:.0f} m is larger "
                                    f"than {MAX_FIELD_SIZE_M / 1000:.0f} km; check the "
                                    "coordinates")
        if min(grid.cell_width_m, grid.cell_length_m) < MIN_CELL_M:
            most_cols = max(1, math.floor(grid.width_m / MIN_CELL_M))
            most_rows = max(1, math.floor(grid.length_m / MIN_CELL_M))
            raise _problem("grid", f"cells of {grid.cell_width_m:.2f} m x "
                                   f"{grid.cell_length_m:.2f} m are smaller than the "
                                   f"{MIN_CELL_M:g} m between coffee plants; this "
                                   f"{grid.width_m:.0f} m x {grid.length_m:.0f} m field takes "
                                   f"at most cols: {most_cols}, rows: {most_rows}")
        field_shape = grid.field_shape()
        problem = lat_lon_wrap_problem(grid, field_shape)
        if problem is not None:
            raise _problem("field", f"the field {problem}; such a field cannot be given as "
                                    "lat/lon (fence, plan, maps): not supported")
        fence = self._geofence_over(grid)
        if self.geofence.polygon is not None:
            problem = fence_polygon_problem(fence.polygon_enu)
            if problem is not None:
                raise _problem("geofence.polygon", problem)
            outside = fence.outside_part(field_shape)
            if outside is not None:
                p = outside.representative_point()
                raise _problem("geofence.polygon", f"does not contain the field "
                                                   f"({outside.area:.0f} m^2 of it is outside, "
                                                   f"e.g. at {p.x:.1f} m east, {p.y:.1f} m "
                                                   "north of the field's origin)")
        problem = lat_lon_wrap_problem(grid, fence.shape)
        if problem is not None:
            where = "geofence.polygon" if self.geofence.polygon is not None else "geofence.margin_m"
            raise _problem(where, f"the fence {problem}; such a fence cannot be given as "
                                  "lat/lon (PX4, QGroundControl): not supported")
        return self

    # ------------------------------------------------------------------ derived
    def grid_map(self) -> GridMap:
        """The scout grid over the field, ENU origin on the ground at the origin corner."""
        f = self.field
        kwargs = {"cols": self.grid.cols, "rows": self.grid.rows,
                  "origin_alt": f.ground_alt_amsl_m}
        if f.bounds is not None:
            b = f.bounds
            return GridMap.from_bounds(b.lat_min, b.lon_min, b.lat_max, b.lon_max, **kwargs)
        assert f.corner is not None and f.width_m is not None and f.length_m is not None
        return GridMap.from_corner(f.corner.lat, f.corner.lon, f.heading_deg or 0.0,
                                   f.width_m, f.length_m, **kwargs)

    def geofence_area(self) -> Geofence:
        """The fence: the explicit polygon, or the field grown by ``margin_m`` (default 15)."""
        return self._geofence_over(self.grid_map())

    def _geofence_over(self, grid: GridMap) -> Geofence:
        g = self.geofence
        if g.polygon is not None:
            return Geofence.from_polygon(grid, [(p[0], p[1]) for p in g.polygon], g.max_alt_m)
        return Geofence.around_field(grid, 15.0 if g.margin_m is None else g.margin_m,
                                     g.max_alt_m)

    @property
    def source(self) -> Path | None:
        """The file this mission was loaded from, if any."""
        return self._source

    def resolve(self, path: str | Path) -> Path:
        """A path from the mission file, relative to the file's folder (or the cwd)."""
        p = Path(path).expanduser()
        if p.is_absolute():
            return p
        base = self._source.parent if self._source is not None else Path.cwd()
        return (base / p).resolve()

    @property
    def policy_path(self) -> Path | None:
        return None if self.policy is None else self.resolve(self.policy)

    @property
    def policy_public_key_path(self) -> Path | None:
        return None if self.policy_public_key is None else self.resolve(self.policy_public_key)

    @property
    def output_dir(self) -> Path:
        return self.resolve(self.output)

    def simulated_gps(self) -> GpsSpec:
        """The simulator's receiver: ``sim.gps`` where the mission gives it, else the
        mission's own ``gps:`` receiver (the simulator flies RTK when the mission does)."""
        if "gps" in self.sim.model_fields_set:
            return self.sim.gps
        g = self.gps
        return GpsSpec(sigma_m=g.sigma_m, bias_sigma_m=g.bias_sigma_m, bias_tau_s=g.bias_tau_s)

    def simulated_fix_type(self) -> int:
        """The fix type the simulated receiver reports: ``sim.gps.fix``, else the kind's."""
        fix = self.simulated_gps().fix
        return self.gps.fix_type if fix is None else FIX_TYPES[fix]

    def orbit_pass_heights(self, drift_margin_m: float = 0.0) -> list[float]:
        """The orbit passes as flown, by both capture policies: each at least
        ``safety.min_agl_m`` plus ``drift_margin_m`` (the vehicle's altitude-estimate
        drift, ``vehicles.base.Vehicle.altitude_drift_m``) above the ground."""
        low = self.safety.min_agl_m + drift_margin_m
        return [max(h, low) for h in self.altitudes.orbit_passes_m]

    def vehicle_for(self, role: Literal["scout", "capture"]) -> VehicleSpec:
        """The (first) vehicle flying ``role`` (validation guarantees at least one)."""
        attr = "flies_scout" if role == "scout" else "flies_capture"
        return next(v for v in self.vehicles if getattr(v, attr))


# ---------------------------------------------------------------------------- loading
class _UniqueKeyLoader(yaml.SafeLoader):
    """Safe YAML that refuses a key given twice in one mapping (PyYAML keeps the last)."""


def _construct_unique_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep=False):
    seen: dict[Any, int] = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key '{key}' (first on line {seen[key] + 1})",
                key_node.start_mark)
        seen[key] = key_node.start_mark.line
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG,
                                 _construct_unique_mapping)


def load_mission(path: str | Path) -> Mission:
    """Read and validate a mission file; ``MissionError`` lists every problem found."""
    path = Path(path)
    text = _read_mission_text(path)
    try:
        data = load_yaml(text, _UniqueKeyLoader)  # a SafeLoader subclass
    except yaml.YAMLError as err:
        raise MissionError(f"{path}: {_yaml_problem(err)}") from None
    except RecursionError:  # [[[[... thousands deep: PyYAML's composer recurses per level
        raise MissionError(f"{path}: YAML nested too deeply; a mission is a few levels of "
                           "sections") from None
    if data is None:
        raise MissionError(f"{path}: the file is empty; a mission is a YAML mapping "
                           "(see missions/demo.yaml)")
    if not isinstance(data, dict):
        raise MissionError(f"{path}: a mission is a YAML mapping of sections (name:, field:, "
                           f"...), got a {_yaml_type(data)}")
    try:
        mission = Mission.model_validate(data)
    except ValidationError as err:
        raise MissionError([f"{path}: {line}" for line in _problem_lines(err)]) from None
    mission._source = path.resolve()
    return mission


def _read_mission_text(path: Path) -> str:
    """The file's text: a regular file of at most ``MAX_FILE_BYTES``, UTF-8."""
    try:
        raw = read_bounded(path, MAX_FILE_BYTES)
    except FileNotFoundError:
        raise MissionError(f"{path}: no such mission file") from None
    except IsADirectoryError:
        raise MissionError(f"{path}: is a folder, not a mission file") from None
    except FileRefused as err:
        raise MissionError(f"{path}: {err}; a mission file is a small YAML file (limit "
                           f"{MAX_FILE_BYTES} bytes); refusing to read it") from None
    except OSError as err:
        raise MissionError(f"{path}: cannot read the mission file: "
                           f"{err.strerror or err}") from None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise MissionError(f"{path}: cannot read the mission file: not UTF-8 text "
                           f"(byte {err.start})") from None


def _yaml_problem(err: yaml.YAMLError) -> str:
    mark = getattr(err, "problem_mark", None)
    problem = getattr(err, "problem", None) or str(err).splitlines()[0]
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
    return f"YAML syntax error: {where}{problem}"


def _yaml_type(value: Any) -> str:
    names = {dict: "mapping", list: "list", str: "string", int: "number", float: "number",
             bool: "boolean"}
    return names.get(type(value), type(value).__name__)


def _format_loc(loc: tuple[str | int, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + part
    return out or "(top level)"


def _problem_lines(err: ValidationError) -> list[str]:
    """One ``path: problem`` line per pydantic error, in YAML's words."""
    lines = []
    for e in err.errors(include_url=False):
        loc = tuple(e["loc"])
        path = _format_loc(loc)
        ctx = e.get("ctx") or {}
        if e["type"] == "mission":  # ours: the context names the sub-field
            sub = ctx.get("sub_field")
            if sub:
                path = sub if not loc else f"{path}.{sub}".replace(".[", "[")
            lines.append(f"{path}: {ctx['message']}")
        elif e["type"] == "extra_forbidden":
            lines.append(f"{path}: {_unknown_key_message(loc)}")
        elif e["type"] == "missing":
            lines.append(f"{path}: required but missing")
        elif e["type"] == "model_type":
            lines.append(f"{path}: expected a section of key: value settings, got "
                         f"{_show(e['input'])}")
        else:
            got = e.get("input")
            suffix = "" if isinstance(got, dict | list) else f" (got {_show(got)})"
            lines.append(f"{path}: {_lower_first(e['msg'])}{suffix}")
    return lines


def _show(value: Any) -> str:
    """A value as it reads in YAML."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and math.isnan(value):
        return "nan"
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, dict | list):
        return f"a {_yaml_type(value)}"
    return str(value)


def _lower_first(message: str) -> str:
    return message[:1].lower() + message[1:]


def _unknown_key_message(loc: tuple[str | int, ...]) -> str:
    allowed = _allowed_keys(loc[:-1])
    if not allowed:
        return "unknown key"
    close = difflib.get_close_matches(str(loc[-1]), allowed, n=1)
    hint = f"; did you mean '{close[0]}'?" if close else ""
    return f"unknown key{hint} (allowed: {', '.join(allowed)})"


def _allowed_keys(loc: tuple[str | int, ...]) -> list[str]:
    """The keys a section at ``loc`` accepts, found by walking the schema."""
    model: Any = Mission
    for part in loc:
        if isinstance(part, int):
            continue
        field = model.model_fields.get(part) if isinstance(model, type) else None
        if field is None:
            return []
        model = _model_in(field.annotation)
        if model is None:
            return []
    return list(model.model_fields) if isinstance(model, type) else []


def _model_in(annotation: Any) -> type[BaseModel] | None:
    """The pydantic model inside ``X | None``, ``list[X]`` or ``Annotated[X, ...]``."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType, list, typing.Annotated):
        for arg in typing.get_args(annotation):
            found = _model_in(arg)
            if found is not None:
                return found
    return None

"""Fleets flown through MAVSDK: the built-in sim behind MAVLink, PX4 SITL, or real drones.

``factory.build_fleet`` dispatches here for ``--backend mavlink-sim`` / ``sitl`` and
for missions whose vehicles say ``backend: mavsdk``.

- ``mavlink-sim``: the mission's simulated world (plantation, wind, GPS) runs in a
  background thread behind one PX4-like MAVLink autopilot per mission vehicle, on
  loopback ports found free, system IDs 1, 2, ...; each ``MavsdkVehicle`` connects
  with ``udpin://127.0.0.1:PORT``. The scout's sensor is the world's truth, the
  camera delivers no pixels, so labels are projected from the plant map.
- ``sitl``: an already running PX4 SITL per vehicle, at the vehicle's ``connection``
  or PX4's default for instance *i*, ``udpin://0.0.0.0:14540+i``. The plant map and
  the scout's sensor come from the mission's simulated plantation.
- ``mavsdk``: real vehicles at their ``connection``; no plant map, no sensor.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from aqr_field.errors import ConfigError
from aqr_field.field.camera import Camera
from aqr_field.mission import Mission
from aqr_field.vehicles.fleet import Fleet, sim_world_for
from aqr_field.vehicles.mavsdk_backend import MavsdkVehicle, ScaledWallClock
from sim_backend.mavlink_autopilot import MavlinkSimServer, free_udp_port
from sim_backend.plantation import Plantation, generate_plantation

__all__ = [
    "DEFAULT_SIM_SPEED",
    "PX4_SITL_BASE_PORT",
    "MAX_SIM_SPEED",
    "MIN_SIM_SPEED",
    "apply_mavlink_faults",
    "build_mavlink_sim_fleet",
    "check_mavlink_faults",
    "build_mavsdk_fleet",
]

DEFAULT_SIM_SPEED = 4.0  # sim seconds per wall second; MAVSDK's timeouts stay wall-clock
# Above ~20x, telemetry (capped at 50 Hz of wall time) drops under ~2.5 Hz of vehicle
# time and a command's wall-clock round trip costs metres of flight; below 0.1x a
# rehearsal of a 10-minute mission takes hours.
MIN_SIM_SPEED, MAX_SIM_SPEED = 0.1, 20.0
PX4_SITL_BASE_PORT = 14540  # PX4 SITL instance i sends to 14540 + i
# PX4 SITL's home sat 0.3-0.6 m below the resting vehicle: rehearse with that, so a pass
# flown relative to home instead of the ground shows up before a real flight
PX4_HOME_BELOW_M = 0.4


def _positives_near(plants: Plantation, position: Callable[[], tuple[float, float] | None]):
    """A scout sensor over a plant map: positive plants within a ground radius of ``position()``."""

    def detect(radius_m: float) -> np.ndarray:
        where = position()
        if plants is None or where is None:
            return np.zeros(0, dtype=int)
        idx = np.asarray(plants.query_radius(where[0], where[1], radius_m), dtype=int)
        return idx[np.asarray(plants.positive)[idx]] if idx.size else idx

    return detect


def _px4_params(mission: Mission) -> dict[str, float]:
    """The mission's speeds as PX4 parameters of the sim autopilot.

    The failsafe parameters (NAV_DLL_ACT, COM_DL_LOSS_T, GF_ACTION, COM_LOW_BAT_ACT,
    RTL_RETURN_ALT) and the fence cylinder (GF_MAX_HOR_DIST, GF_MAX_VER_DIST) are not set
    here: the executor's preflight sets them through MAVSDK, as on a real PX4
    (``flight.autopilot_params``), starting from PX4's defaults.
    """
    return {
        "MPC_XY_CRUISE": mission.speeds.cruise_m_s,
        "MPC_Z_VEL_MAX_UP": mission.speeds.climb_m_s,
    }


def build_mavlink_sim_fleet(
    mission: Mission,
    images: bool = True,
    speed: float = DEFAULT_SIM_SPEED,
    battery_frac: dict[str, float] | None = None,
) -> Fleet:
    """Start one sim autopilot per mission vehicle on loopback; vehicles are ``MavsdkVehicle``."""

    world, _runner, camera, grid = sim_world_for(mission, images, battery_frac)
    server = MavlinkSimServer(world, speed=speed)
    origin = (grid.origin_lat, grid.origin_lon, grid.origin_alt)
    vehicles = {}
    clock = ScaledWallClock(speed)  # one clock for the fleet, as the sim has one
    for sysid, spec in enumerate(mission.vehicles, start=1):
        drone = world.vehicles[spec.name]
        # PX4's link-loss failsafe lives in the endpoint (wall-clock link timer), not the drone
        drone.limits = dataclasses.replace(drone.limits, datalink_loss_s=None)
        port = free_udp_port()
        endpoint = server.add_vehicle(
            drone,
            sysid=sysid,
            port=port,
            gimbal=spec.camera_mount == "gimbal",  # PX4 SITL's SIH quad has none
            params=_px4_params(mission),
        )
        endpoint.home_below_m = PX4_HOME_BELOW_M
        vehicles[spec.name] = MavsdkVehicle(
            spec.name,
            f"udpin://127.0.0.1:{port}",
            origin=origin,
            detector=_positives_near(world.plants, lambda d=drone: d.true_enu()[:2]),
            clock=clock,
        )
        vehicles[spec.name].altitude_drift_m = 0.0  # the sim reports its true height
    server.start()

    async def stop() -> None:
        server.stop()

    return Fleet(
        vehicles,
        "mavlink-sim",
        plants=world.plants,
        camera=camera,
        world=world,
        server=server,
        closers=[stop],
    )


def build_mavsdk_fleet(mission: Mission, backend: str) -> Fleet:
    """``sitl``: PX4 SITL per vehicle with the mission's plantation; ``mavsdk``: real drones."""

    grid = mission.grid_map()
    origin = (grid.origin_lat, grid.origin_lon, grid.origin_alt)
    plants = None
    if backend == "sitl":

        plants = generate_plantation(
            mission.sim.seed, width_m=grid.width_m, length_m=grid.length_m,
            row_spacing_m=mission.field.row_spacing_m,
            plant_spacing_m=mission.field.plant_spacing_m,
        ).in_enu(grid.heading_deg)
    vehicles = {}
    for i, spec in enumerate(mission.vehicles):
        url = spec.connection or f"udpin://0.0.0.0:{PX4_SITL_BASE_PORT + i}"
        vehicle = MavsdkVehicle(spec.name, url, origin=origin)
        if plants is not None:
            vehicle.detect_positives = _positives_near(plants, vehicle.last_enu)
        vehicles[spec.name] = vehicle
    return Fleet(vehicles, backend, plants=plants, camera=Camera() if plants is not None else None)


# ``aqr-fly rehearse --fault`` command names -> the MAVLink command MAVSDK sends for them
# (MAVSDK's hold and return-to-launch are both DO_SET_MODE to PX4)
_FAULT_COMMANDS = {
    "arm": "arm",
    "takeoff": "takeoff",
    "goto": "goto",
    "speed": "speed",
    "gimbal": "gimbal",
    "hold": "set-mode",
    "rtl": "set-mode",
    "land": "land",
}


def check_mavlink_faults(faults: list[dict]) -> None:
    """``ConfigError`` for a command fault a MAVLink sim autopilot cannot show (before
    anything is started)."""

    for f in faults:
        if f["kind"] in ("reject", "timeout") and f["command"] not in _FAULT_COMMANDS:
            raise ConfigError(
                f"--fault {f['kind']}:{f['command']}: that command does not travel "
                "over MAVLink to the sim autopilot"
            )


def apply_mavlink_faults(fleet: Fleet, faults: list[dict], mission: Mission) -> None:
    """Schedule ``rehearse --fault`` records on a ``mavlink-sim`` fleet's MAVLink endpoints.

    The same faults as the in-process sim, injected where a real one would strike: the
    link drops datagrams both ways, refused commands get MAV_RESULT_DENIED, timed-out
    ones no COMMAND_ACK at all; GPS jumps, gusts and battery drops happen in the world.
    """
    check_mavlink_faults(faults)
    server = fleet.server
    endpoints = {e.vehicle.name: e for e in server.endpoints}
    for f in faults:
        kind = f["kind"]
        if kind == "gust":
            fleet.world.wind.add_gust(
                f["t"], f["duration"] or 8.0, 10.0, mission.sim.wind.direction_deg
            )
            continue
        for name in f["vehicles"]:
            endpoint = endpoints[name]
            drone = endpoint.vehicle
            if kind == "gps-jump":
                drone.gps.add_glitch(f["t"], f["duration"] or 3.0, (50.0, 0.0, 0.0))
            elif kind == "link-loss":
                wall_s = (f["duration"] or 15.0) / server.speed
                server.at_sim_time(f["t"], lambda e=endpoint, s=wall_s: e.lose_link(s))
            elif kind == "low-battery":
                to = mission.battery.reserve_frac
                server.at_sim_time(f["t"], lambda d=drone, to=to: d.battery.inject_drop(to))
            elif kind == "reject":
                endpoint.deny_command(_FAULT_COMMANDS[f["command"]], f["n"])
            elif kind == "timeout":
                endpoint.ignore_command(_FAULT_COMMANDS[f["command"]], f["n"])

"""Build the vehicles a mission names, for a backend choice.

``backend=None`` flies each vehicle on the backend its mission entry names
(``sim`` or ``mavsdk``); ``rehearse`` forces one simulator for all of them:
``sim`` (in-process), ``mavlink-sim`` (the sim behind a MAVLink autopilot, flown by
the real MAVSDK client) or ``sitl`` (an external PX4 SITL).
"""

from __future__ import annotations

from aqr_field.errors import ConfigError
from aqr_field.mission import Mission
from aqr_field.vehicles.fleet import Fleet, sim_world_for
from aqr_field.vehicles.sim import SimFaults

__all__ = ["BACKENDS", "build_fleet"]

BACKENDS = ("sim", "mavlink-sim", "sitl")


def build_fleet(
    mission: Mission,
    backend: str | None = None,
    *,
    images: bool = True,
    image_scale: float = 1.0,
    faults: dict | None = None,
    sim_speed: float | None = None,
    battery_frac: dict[str, float] | None = None,
) -> Fleet:
    """The vehicles for ``mission``: ``backend`` None = as the mission file says.

    ``faults`` maps a vehicle name to its ``SimFaults`` (in-process sim only).
    ``sim_speed`` is the mavlink-sim physics speed-up (default ``DEFAULT_SIM_SPEED``).
    ``image_scale`` sizes the simulator's rendered pixels against the mission camera,
    1920x1080 by default as ``aqr-fly --image-size`` (0.25: 480x270, for cheap tests;
    labels are normalised, so they are the same at any scale).
    ``battery_frac`` starts simulated batteries at a charge (a resumed run's,
    ``flight.journal.last_battery``); real vehicles report their own.
    """
    kinds = {spec.backend for spec in mission.vehicles} if backend is None else {backend}
    if kinds == {"sim"}:

        world, runner, camera, grid = sim_world_for(mission, images, battery_frac)
        vehicles = {
            spec.name: runner.vehicle(
                spec.name,
                (faults or {}).get(spec.name, SimFaults()),
                camera=camera,
                render_images=images,
                row_heading_deg=grid.heading_deg,
                image_scale=image_scale,
            )
            for spec in mission.vehicles
        }
        return Fleet(
            vehicles,
            "sim",
            plants=world.plants,
            camera=camera,
            world=world,
            runner=runner,
            closers=[runner.stop],
        )
    if kinds == {"mavlink-sim"}:
        # lazy: mavlink_fleet loads the mavsdk native binding, which only MAVLink flights need
        from aqr_field.vehicles.mavlink_fleet import DEFAULT_SIM_SPEED, build_mavlink_sim_fleet

        return build_mavlink_sim_fleet(
            mission, images, sim_speed or DEFAULT_SIM_SPEED, battery_frac
        )
    if kinds in ({"mavsdk"}, {"sitl"}):
        # lazy: mavlink_fleet loads the mavsdk native binding, which only MAVLink flights need
        from aqr_field.vehicles.mavlink_fleet import build_mavsdk_fleet

        return build_mavsdk_fleet(mission, kinds.pop())
    if backend is not None:
        raise ConfigError(f"--backend: {backend!r} is not one of {', '.join(BACKENDS)}")
    raise ConfigError(
        f"vehicles: mixing backends ({', '.join(sorted(kinds))}) in one mission is not supported"
    )

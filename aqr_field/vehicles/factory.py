"""Build the vehicles a mission names, for a backend choice.

``backend=None`` flies each vehicle on the backend its mission entry names
(``sim`` or ``mavsdk``); ``rehearse`` forces one simulator for all of them:
``sim`` (in-process), ``mavlink-sim`` (the sim behind a MAVLink autopilot, flown by
the real MAVSDK client) or ``sitl`` (an external PX4 SITL).
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

from aqr_field.errors import ConfigError
from aqr_field.vehicle import Vehicle

__all__ = ["BACKENDS", "Fleet", "build_fleet", "sim_world_for"]

BACKENDS = ("sim", "mavlink-sim", "sitl")
SIM_DT_S = 0.1  # 10 Hz dynamics: stable for the controller gains, half the work of 20 Hz


@dataclass
class Fleet:
    """The vehicles of one run, what the run may know as truth, and how to shut it down."""

    vehicles: dict[str, Vehicle]
    backend: str
    plants: Any = None  # ENU plant map the executor may use (sim truth, or a survey)
    camera: Any = None
    world: Any = None
    runner: Any = None  # the in-process sim's SimWorldRunner
    server: Any = None  # mavlink-sim: the MavlinkSimServer behind the vehicles' MAVLink
    closers: list[Callable[[], Awaitable[None]]] = field(default_factory=list)

    async def close(self) -> None:
        for close in self.closers:
            await close()


def _home_positions(mission: Any, n: int) -> list[tuple[float, float]]:
    """Take-off spots: off the origin corner, inside the fence, 4 m apart (ENU metres)."""
    grid, fence = mission.grid_map(), mission.geofence_area()
    margin = mission.geofence.margin_m if mission.geofence.margin_m is not None else 15.0
    d = min(5.0, margin / 2.0) if margin >= 4.0 else -2.0
    homes = []
    for i in range(n):
        e, n_ = grid.field_to_enu(-d + 4.0 * i, -d)
        if not fence.contains_enu(float(e), float(n_)):
            e, n_ = grid.field_to_enu(2.0 + 4.0 * i, 2.0)
        homes.append((float(e), float(n_)))
    return homes


def sim_world_for(mission: Any, images: bool = True):
    """The simulated world of a mission: its field's plantation, wind, GPS and drones."""
    from aqr_field.camera import Camera
    from aqr_field.vehicles.sim import SimWorldRunner
    from sim_backend.battery import Battery
    from sim_backend.multirotor import MultirotorLimits
    from sim_backend.plantation import generate_plantation
    from sim_backend.wind import Wind
    from sim_backend.world import World

    grid = mission.grid_map()
    sim = mission.sim
    plants = generate_plantation(sim.seed, width_m=grid.width_m, length_m=grid.length_m)
    plants = plants.in_enu(grid.heading_deg)
    world = World(
        grid.origin_lat,
        grid.origin_lon,
        grid.origin_alt,
        plants=plants,
        seed=sim.seed,
        dt_s=SIM_DT_S,
    )
    w = sim.wind
    world.wind = Wind(w.mean_m_s, w.direction_deg, w.gust_sigma_m_s, w.gust_tau_s, rng=world.rng(0))
    limits = MultirotorLimits(
        climb_m_s=mission.speeds.climb_m_s,
        rtl_alt_m=mission.altitudes.scout_m,
        datalink_loss_s=mission.safety.link_loss_timeout_s,
    )
    g = sim.gps
    for spec, home in zip(
        mission.vehicles, _home_positions(mission, len(mission.vehicles)), strict=True
    ):
        drone = world.add_vehicle(
            spec.name,
            (home[0], home[1], 0.0),
            limits=limits,
            battery=Battery(mission.battery.capacity_min),
            gps_sigma_m=g.sigma_m,
            gps_bias_sigma_m=g.bias_sigma_m,
            gps_bias_tau_s=g.bias_tau_s,
        )
        if g.glitch is not None:
            drone.gps.add_glitch(
                g.glitch.start_s, g.glitch.duration_s, tuple(g.glitch.offset_enu_m)
            )
    runner = SimWorldRunner(world)
    camera = Camera()
    return world, runner, camera, grid


def build_fleet(
    mission: Any,
    backend: str | None = None,
    *,
    images: bool = True,
    image_scale: float = 1.0,
    faults: dict | None = None,
    sim_speed: float | None = None,
) -> Fleet:
    """The vehicles for ``mission``: ``backend`` None = as the mission file says.

    ``faults`` maps a vehicle name to its ``SimFaults`` (in-process sim only).
    ``sim_speed`` is the mavlink-sim physics speed-up (default ``DEFAULT_SIM_SPEED``).
    ``image_scale`` sizes the simulator's rendered pixels against the mission camera,
    1920x1080 by default as ``aqr-fly --image-size`` (0.25: 480x270, for cheap tests;
    labels are normalised, so they are the same at any scale).
    """
    kinds = {spec.backend for spec in mission.vehicles} if backend is None else {backend}
    if kinds == {"sim"}:
        from aqr_field.vehicles.sim import SimFaults

        world, runner, camera, grid = sim_world_for(mission, images)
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
        from aqr_field.vehicles.mavlink_fleet import DEFAULT_SIM_SPEED, build_mavlink_sim_fleet

        return build_mavlink_sim_fleet(mission, images, sim_speed or DEFAULT_SIM_SPEED)
    if kinds in ({"mavsdk"}, {"sitl"}):
        from aqr_field.vehicles.mavlink_fleet import build_mavsdk_fleet

        return build_mavsdk_fleet(mission, kinds.pop())
    if backend is not None:
        raise ConfigError(f"--backend: {backend!r} is not one of {', '.join(BACKENDS)}")
    raise ConfigError(
        f"vehicles: mixing backends ({', '.join(sorted(kinds))}) in one mission is not supported"
    )

"""One run's vehicles and the simulated world behind them, shared by every backend's builder."""

from __future__ import annotations

import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

from aqr_field.field.camera import Camera
from aqr_field.field.geo import GridMap
from aqr_field.mission import Mission
from aqr_field.perception.gcp import ground_control_points
from aqr_field.vehicles.base import Vehicle
from aqr_field.vehicles.sim import SimWorldRunner
from sim_backend.battery import Battery
from sim_backend.markers import GroundMarker
from sim_backend.mavlink_autopilot import MavlinkSimServer
from sim_backend.multirotor import MultirotorLimits
from sim_backend.plantation import Plantation, generate_plantation
from sim_backend.wind import Wind
from sim_backend.world import World

__all__ = ["Fleet", "SIM_DT_S", "sim_limits", "sim_wind_verdict", "sim_world_for"]

SIM_DT_S = 0.1  # 10 Hz dynamics: stable for the controller gains, half the work of 20 Hz
WIND_WARN_FRAC = 0.6


@dataclass
class Fleet:
    """The vehicles of one run, what the run may know as truth, and how to shut it down."""

    vehicles: dict[str, Vehicle]
    backend: str
    plants: Plantation | None = None  # ENU plant map the executor may use (sim truth, or a survey)
    camera: Camera | None = None
    world: World | None = None
    runner: SimWorldRunner | None = None  # the in-process sim's
    server: MavlinkSimServer | None = None  # mavlink-sim: the autopilots behind the vehicles
    closers: list[Callable[[], Awaitable[None]]] = field(default_factory=list)

    async def close(self) -> None:
        for close in self.closers:
            await close()


def _home_positions(mission: Mission, n: int) -> list[tuple[float, float]]:
    """Take-off spots: off the origin corner, 4 m apart (ENU metres), and at least twice
    the simulated GPS's error inside the fence, else just inside the field.

    Half the margin out, as before, put them 2.4 m from a 4.8 m fence, where a filtered
    fix 2.6 m off tripped the geofence failsafe during the take-off.
    """
    grid, fence = mission.grid_map(), mission.geofence_area()
    margin = mission.geofence.margin_m if mission.geofence.margin_m is not None else 15.0
    gps = mission.simulated_gps()
    clear = 2.0 * math.hypot(gps.sigma_m, gps.bias_sigma_m)
    d = min(5.0, margin - clear)
    if d < 1.0:  # no room outside the field: 2 m inside it
        d = -2.0
    homes = []
    for i in range(n):
        e, n_ = grid.field_to_enu(-d + 4.0 * i, -d)
        if not fence.contains_enu(float(e), float(n_)):
            e, n_ = grid.field_to_enu(2.0 + 4.0 * i, 2.0)
        homes.append((float(e), float(n_)))
    return homes


def sim_limits(mission: Mission) -> MultirotorLimits:
    """The simulated airframe a mission flies: PX4 defaults with the mission's climb,
    return altitude and link-loss timeout."""
    return MultirotorLimits(
        climb_m_s=mission.speeds.climb_m_s,
        rtl_alt_m=mission.altitudes.scout_m,
        datalink_loss_s=mission.safety.link_loss_timeout_s,
    )


def sim_wind_verdict(mission: Mission) -> tuple[str | None, str | None]:
    """(problem, warning) for the mission's simulated wind against the airframe's limit.

    The wind a gust can reach (mean + 2 sigma) at or past the vehicle's maximum
    airspeed is refused: the drone would be blown away and could never fly home.
    Past 60 % of it, a warning: gusts eat the margin left for the way home.
    """
    w = mission.sim.wind
    limit = sim_limits(mission).max_airspeed_m_s
    gusty = w.mean_m_s + 2.0 * w.gust_sigma_m_s
    said = f"{w.mean_m_s:g} m/s mean + 2 x {w.gust_sigma_m_s:g} m/s gusts = {gusty:.1f} m/s"
    if gusty >= limit:
        return (
            f"sim.wind.mean_m_s: {said} is at or above the vehicle's maximum airspeed "
            f"({limit:.1f} m/s); it could not fly home against it",
            None,
        )
    if gusty >= WIND_WARN_FRAC * limit:
        return None, (
            f"sim.wind: {said} is near the vehicle's maximum airspeed ({limit:.1f} m/s); "
            "gusts can carry it outside the fence"
        )
    return None, None


def sim_world_for(
    mission: Mission, images: bool = True, battery_frac: dict[str, float] | None = None
) -> tuple[World, SimWorldRunner, Camera, GridMap]:
    """The simulated world of a mission: its field's plantation, wind, GPS and drones
    (each battery full, or at ``battery_frac[name]``: a resumed run's charge)."""

    grid = mission.grid_map()
    sim = mission.sim
    plants = generate_plantation(sim.seed, width_m=grid.width_m, length_m=grid.length_m,
                                 row_spacing_m=mission.field.row_spacing_m,
                                 plant_spacing_m=mission.field.plant_spacing_m)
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
    limits = sim_limits(mission)
    g = mission.simulated_gps()
    for spec, home in zip(
        mission.vehicles, _home_positions(mission, len(mission.vehicles)), strict=True
    ):
        drone = world.add_vehicle(
            spec.name,
            (home[0], home[1], 0.0),
            limits=limits,
            battery=Battery(
                mission.battery.capacity_min, (battery_frac or {}).get(spec.name, 1.0)
            ),
            gps_sigma_m=g.sigma_m,
            gps_bias_sigma_m=g.bias_sigma_m,
            gps_bias_tau_s=g.bias_tau_s,
            gps_fix_type=mission.simulated_fix_type(),
        )
        if g.glitch is not None:
            drone.gps.add_glitch(
                g.glitch.start_s, g.glitch.duration_s, tuple(g.glitch.offset_enu_m)
            )
    world.markers = [GroundMarker(i, e, n, u, mission.field.gcp_size_m)
                     for i, e, n, u in ground_control_points(mission)]
    runner = SimWorldRunner(world)
    camera = Camera()
    return world, runner, camera, grid



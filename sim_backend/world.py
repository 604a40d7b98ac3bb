"""The simulated world: one clock, one wind field, one plantation, several multirotors.

Deterministic given a seed: the wind and each vehicle's GPS draw from their own
generators, derived from ``(seed, stream index)``, so adding a fault or a vehicle
does not reshuffle the others' noise.
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from sim_backend.battery import Battery
from sim_backend.clock import SimClock
from sim_backend.geodesy import LocalGeodesy
from sim_backend.gps import GpsModel
from sim_backend.multirotor import Multirotor, MultirotorLimits
from sim_backend.wind import Wind

DEFAULT_DT_S = 0.05


class World:
    """Everything the drones fly in, in ENU metres about a geodetic origin.

    Parameters
    ----------
    origin_lat, origin_lon : float
        Geodetic origin of the ENU frame (the field's origin corner), degrees.
    origin_alt_m : float
        Ground altitude at the origin, metres AMSL; ENU ``up`` = 0 is the ground.
    plants : object, optional
        Plant map in ENU (``Plantation.in_enu(heading)``): arrays ``x_m, y_m,
        height_m, canopy_radius_m, stage`` and ``positive``, ``query_radius``.
    wind : Wind, optional
        Defaults to still air.
    seed : int
        Root of every random stream in the world.
    dt_s : float
        Integration step, s.
    """

    def __init__(
        self,
        origin_lat: float,
        origin_lon: float,
        origin_alt_m: float = 0.0,
        plants: Any = None,
        wind: Wind | None = None,
        seed: int = 0,
        dt_s: float = DEFAULT_DT_S,
    ):
        self.origin = (float(origin_lat), float(origin_lon), float(origin_alt_m))
        self._geo = LocalGeodesy(*self.origin)  # pymap3d's numbers, without its overhead
        self.plants = plants
        self.markers: list = []  # ground control targets (sim_backend.markers.GroundMarker)
        self.seed = int(seed)
        self.clock = SimClock()
        self.dt_s = float(dt_s)
        self.wind = wind or Wind(0.0, 0.0, gust_sigma_m_s=0.0, rng=self.rng(0))
        self.vehicles: dict[str, Multirotor] = {}
        self._scheduled: list[tuple[float, int, Callable[[], None]]] = []
        self._schedule_seq = itertools.count()  # tie-break: equal times run in schedule order

    def rng(self, stream: int) -> np.random.Generator:
        """The generator of random stream ``stream`` (0 = wind, 1.. = vehicles, 100.. = free)."""
        return np.random.default_rng([self.seed, stream])

    def add_vehicle(
        self,
        name: str,
        home_enu: tuple[float, float, float] = (0.0, 0.0, 0.0),
        *,
        limits: MultirotorLimits | None = None,
        battery: Battery | None = None,
        gps_sigma_m: float = 1.0,
        gps_bias_sigma_m: float = 1.5,
        gps_bias_tau_s: float = 30.0,
        gps_rate_hz: float = 5.0,
        gps_fix_type: int = 3,
    ) -> Multirotor:
        """Place a disarmed drone on the ground at ``home_enu`` (metres) and return it."""
        if name in self.vehicles:
            raise ValueError(f"vehicle {name!r} already in the world")
        gps = GpsModel(
            gps_sigma_m,
            gps_bias_sigma_m,
            gps_bias_tau_s,
            gps_rate_hz,
            rng=self.rng(1 + len(self.vehicles)),
            fix_type=gps_fix_type,
        )
        vehicle = Multirotor(name, home_enu, limits=limits, battery=battery, gps=gps)
        # a receiver has a fix before the first step, as a powered-up drone has
        vehicle.last_gps = gps.sample(self.clock.now(), vehicle.true_enu())
        self.vehicles[name] = vehicle
        return vehicle

    def schedule(self, t_s: float, action: Callable[[], None]) -> None:
        """Run ``action()`` at the first step at or after simulated ``t_s`` (fault injection)."""
        heapq.heappush(self._scheduled, (t_s, next(self._schedule_seq), action))

    def step(self, dt_s: float | None = None) -> float:
        """Advance wind and every vehicle by one step; return the new simulated time."""
        dt = self.dt_s if dt_s is None else dt_s
        t = self.clock.advance(dt)
        while self._scheduled and self._scheduled[0][0] <= t + 1e-9:
            heapq.heappop(self._scheduled)[2]()
        self.wind.step(dt)
        wind = self.wind.velocity()
        for vehicle in self.vehicles.values():
            vehicle.step(t, dt, wind)
        return t

    def run_until(self, t_s: float) -> None:
        while self.clock.now() < t_s - 1e-9:
            self.step()

    # ------------------------------------------------------------- geodesy
    def to_geodetic(self, east: float, north: float, up: float = 0.0) -> tuple[float, float, float]:
        """Sim metres -> (lat deg, lon deg, alt m AMSL), over a curved earth.

        The sim's ground is flat, so ``up`` is height above the ground level through the
        origin, and (``east``, ``north``) is where that ground lies in the origin's ENU
        frame (pymap3d): 111 km away the tangent plane is 970 m above the ground, and
        a flat-earth height there would put a 10 m setpoint into the ground.
        """
        ground = self.origin[2]
        te, tn = east, north
        for _ in range(3):  # the ENU point whose ground-level geodetic point is (east, north)
            lat, lon, _ = self._geo.enu2geodetic(te, tn, 0.0)
            e, n, _ = self._geo.geodetic2enu(lat, lon, ground)
            te, tn = te + (east - e), tn + (north - n)
        lat, lon, _ = self._geo.enu2geodetic(te, tn, 0.0)
        return float(lat), float(lon), float(ground + up)

    def to_enu(
        self, lat: float, lon: float, alt_amsl_m: float | None = None
    ) -> tuple[float, float, float]:
        """(lat deg, lon deg, alt m AMSL) -> sim metres (``to_geodetic``'s inverse); ``alt``
        defaults to the ground."""
        ground = self.origin[2]
        alt = ground if alt_amsl_m is None else alt_amsl_m
        e, n, _ = self._geo.geodetic2enu(float(lat), float(lon), ground)
        return float(e), float(n), float(alt - ground)

    # ------------------------------------------------------------- sensing
    def plants_within(self, name: str, radius_m: float) -> np.ndarray:
        """Indices of plants within ``radius_m`` horizontal distance of vehicle ``name``."""
        if self.plants is None:
            return np.zeros(0, dtype=int)
        e, n, _ = self.vehicles[name].true_enu()
        if hasattr(self.plants, "query_radius"):
            return np.asarray(self.plants.query_radius(e, n, radius_m), dtype=int)
        d = np.hypot(np.asarray(self.plants.x_m) - e, np.asarray(self.plants.y_m) - n)
        return np.flatnonzero(d <= radius_m)

    def summary(self) -> dict:
        """Ground truth figures for a run summary."""
        return {
            "time_s": self.clock.now(),
            "wind_m_s": math.hypot(*self.wind.velocity()),
            "vehicles": {
                name: {
                    "enu": v.true_enu(),
                    "distance_m": v.distance_m,
                    "battery_used_frac": v.battery.used_frac,
                    "armed": v.armed,
                }
                for name, v in self.vehicles.items()
            },
        }

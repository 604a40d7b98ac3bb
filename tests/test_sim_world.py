"""The kinematic sim: controller tracks, wind pushes, GPS statistics, battery drain, determinism."""

from __future__ import annotations

import math

import numpy as np
import pymap3d
import pytest

from sim_backend.battery import Battery
from sim_backend.gps import GpsModel
from sim_backend.multirotor import CommandDenied
from sim_backend.wind import Wind, wind_vector
from sim_backend.world import World

ORIGIN = (-20.54, -47.401, 1000.0)


def flying_world(wind: Wind | None = None, seed: int = 0) -> World:
    world = World(*ORIGIN, wind=wind, seed=seed)
    v = world.add_vehicle("a", (0.0, 0.0, 0.0))
    v.arm()
    v.takeoff(10.0)
    world.run_until(12.0)
    return world


def test_takeoff_goto_land_disarm():
    world = flying_world()
    v = world.vehicles["a"]
    assert v.mode == "HOLD" and abs(v.pos[2] - 10.0) < 0.3
    v.goto(40.0, 30.0, 10.0, yaw_deg=90.0, speed_m_s=5.0)
    peak = 0.0
    for _ in range(int(30 / world.dt_s)):
        world.step()
        peak = max(peak, math.hypot(v.vel[0], v.vel[1]))
    assert math.hypot(v.pos[0] - 40.0, v.pos[1] - 30.0) < 0.2
    assert peak <= 5.0 * 1.05  # the speed limit, with a small PI overshoot
    assert abs(v.yaw_deg - 90.0) < 1.0
    assert v.distance_m == pytest.approx(50.0, abs=1.0)
    v.land()
    world.run_until(world.clock.now() + 25.0)
    assert v.on_ground and not v.armed and v.pos[2] == 0.0


def test_rtl_climbs_returns_and_lands_at_home():
    world = flying_world()
    v = world.vehicles["a"]
    v.goto(60.0, -20.0, 4.0)
    world.run_until(world.clock.now() + 30.0)
    v.return_to_launch()
    top = 0.0
    for _ in range(int(90 / world.dt_s)):
        world.step()
        top = max(top, v.pos[2])
    assert top >= 19.5  # climbed to RTL altitude before the return leg
    assert v.on_ground and not v.armed
    assert math.hypot(v.pos[0], v.pos[1]) < 0.5


def test_commands_denied_like_px4():
    world = World(*ORIGIN)
    v = world.add_vehicle("a")
    with pytest.raises(CommandDenied):
        v.takeoff(10.0)  # not armed
    with pytest.raises(CommandDenied):
        v.goto(1.0, 1.0, 5.0)  # not flying
    v.arm()
    v.takeoff(5.0)
    world.run_until(5.0)
    with pytest.raises(CommandDenied):
        v.disarm()  # in the air


def test_wind_pushes_and_error_grows_with_gust():
    """Steady wind is rejected by the integrator; a gust's peak hold error grows with its size."""
    peaks = []
    for gust in (0.0, 5.0, 10.0):
        wind = Wind(3.0, 270.0, gust_sigma_m_s=0.0)
        world = flying_world(wind)
        v = world.vehicles["a"]
        world.run_until(40.0)
        settled = math.hypot(v.pos[0], v.pos[1])
        wind.add_gust(world.clock.now(), 8.0, gust, 0.0)
        peak = 0.0
        for _ in range(int(8 / world.dt_s)):
            world.step()
            peak = max(peak, math.hypot(v.pos[0], v.pos[1]))
        peaks.append(peak)
        assert settled < 0.1
    assert peaks[0] < 0.1 < peaks[1] < peaks[2]
    # independent check of the drag model: the 10 m/s gust needs 3.5 m/s^2 of tilt, below a_max
    assert peaks[2] < 3.0


def test_wind_direction_is_where_it_comes_from():
    e, n = wind_vector(4.0, 270.0)  # a westerly blows towards the east
    assert e == pytest.approx(4.0) and n == pytest.approx(0.0, abs=1e-12)


def test_ou_gust_statistics():
    wind = Wind(0.0, 0.0, gust_sigma_m_s=1.0, gust_tau_s=5.0, rng=3)
    xs = []
    for _ in range(40000):
        wind.step(0.1)
        xs.append(wind.velocity()[0])
    xs = np.asarray(xs)
    assert np.std(xs) == pytest.approx(1.0, rel=0.15)
    lag = int(5.0 / 0.1)
    rho = np.corrcoef(xs[:-lag], xs[lag:])[0, 1]
    assert rho == pytest.approx(math.exp(-1.0), abs=0.1)  # autocorrelation at tau


def test_gps_noise_bias_glitch_dropout():
    gps = GpsModel(sigma_m=1.0, bias_sigma_m=1.5, bias_tau_s=30.0, rate_hz=5.0, rng=1)
    gps.add_glitch(100.0, 2.0, (50.0, 0.0, 0.0))
    gps.add_dropout(200.0, 1.0)
    errs, t = [], 0.0
    samples = {}
    while t < 20000.0:
        s = gps.sample(t, (0.0, 0.0, 0.0))
        if 99.0 < t < 202.0:
            samples[round(t, 1)] = s
        elif s.fix_type == 3:
            errs.append((s.east_m, s.north_m))
        t += 0.2
    errs = np.asarray(errs)
    # per-axis variance = white^2 + bias^2 = 1 + 2.25
    assert np.std(errs[:, 0]) == pytest.approx(math.sqrt(3.25), rel=0.15)
    assert samples[101.0].east_m > 40.0
    assert samples[200.4].fix_type == 0 and math.isnan(samples[200.4].east_m)


def test_battery_drains_faster_when_fast_and_fault_drop():
    slow, fast = Battery(20.0), Battery(20.0)
    for _ in range(600):
        slow.step(1.0, True, True, 0.0, 0.0)
        fast.step(1.0, True, True, 10.0, 0.0)
    assert slow.remaining_frac == pytest.approx(0.5, abs=1e-9)  # hover endurance is the capacity
    assert fast.remaining_frac < slow.remaining_frac
    fast.inject_drop(0.1)
    assert fast.remaining_frac == 0.1


def test_geodesy_against_pymap3d_and_determinism():
    world = World(*ORIGIN, seed=7)
    lat, lon, alt = world.to_geodetic(30.0, 40.0, 5.0)
    # (east, north) is where the ground point lies in pymap3d's ENU; up is height above it
    e, n, _ = pymap3d.geodetic2enu(lat, lon, ORIGIN[2], *ORIGIN)
    assert (e, n, alt) == pytest.approx((30.0, 40.0, ORIGIN[2] + 5.0), abs=1e-6)
    assert world.to_enu(lat, lon, alt) == pytest.approx((30.0, 40.0, 5.0), abs=1e-6)

    def trace(seed: int) -> list:
        w = flying_world(
            Wind(3.0, 200.0, 1.0, 5.0, rng=np.random.default_rng([seed, 0])), seed=seed
        )
        v = w.vehicles["a"]
        v.goto(20.0, 20.0, 10.0)
        w.run_until(30.0)
        return [*v.pos, v.last_gps.east_m]

    assert trace(5) == trace(5)
    assert trace(5) != trace(6)


def test_datalink_loss_triggers_nav_dll_act_rtl():
    from sim_backend.multirotor import MultirotorLimits

    world = World(*ORIGIN)
    v = world.add_vehicle("a", limits=MultirotorLimits(datalink_loss_s=10.0))
    v.arm()
    v.takeoff(10.0)
    for _ in range(int(20 / world.dt_s)):
        world.step()
        v.gcs_heartbeat(world.clock.now())
    v.goto(30.0, 0.0, 10.0)
    world.run_until(world.clock.now() + 9.0)
    assert v.mode == "HOLD" and not v.datalink_failsafe  # not yet: 9 s < COM_DL_LOSS_T
    world.schedule(world.clock.now() + 1.0, lambda: v.battery.inject_drop(0.5))
    world.run_until(world.clock.now() + 2.0)
    assert v.datalink_failsafe and v.mode == "RTL"
    assert v.battery.remaining_frac <= 0.5  # the scheduled fault ran

"""Filtered vs raw GPS in the same simulated noise and wind, and orbit tracking in wind.

Run: ``python benchmarks/bench_estimation.py [--minutes 20] [--seeds 3]``

1. A scout flies the demo field's cells at 15 m and 5 m/s (lawnmower over the 10x10
   grid) in 3 m/s wind + 1 m/s gusts; its GPS has the SPEC's noise (1 m white,
   1.5 m / 30 s Gauss-Markov bias) and, separately, white noise only. Each fix feeds
   the executor's ``PositionFilter`` (with the autopilot's velocity, as in flight).
   Printed: position RMS error of raw GPS and of the filter, and their ratio (target:
   filter <= 0.6x raw); cell misassignment rate of the raw fix, the filter, and the
   filter + ``CellTracker`` hysteresis, and how often each changes cell per true cell
   change (flicker); the filter's NEES against its chi-square 95 %
   bounds (per-sample share inside chi2(2) [0.051, 7.38], and the time average).
2. The capture drone flies ``plan_orbit`` waypoints (r = 1.2 m, 6 azimuths x 2
   passes) around a plant in 0 and 5 m/s wind (+ 1 m/s gusts) and settles at each as
   the executor does; printed: horizontal tracking error at the capture instant,
   mean and max, and the ratio windy / calm.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
from scipy.stats import chi2

from aqr_field.flight.estimation import CellTracker, PositionFilter
from aqr_field.mission import load_mission
from aqr_field.planning.orbit import plan_orbit
from sim_backend.wind import Wind
from sim_backend.world import World

DEMO = Path(__file__).resolve().parent.parent / "missions" / "demo.yaml"


def lawnmower_cells(cols: int, rows: int) -> list[tuple[int, int]]:
    cells = []
    for r in range(rows):
        cs = range(cols) if r % 2 == 0 else range(cols - 1, -1, -1)
        cells += [(c, r) for c in cs]
    return cells


def scout_run(grid, sigma: float, bias: float, seed: int, minutes: float) -> dict:
    world = World(
        grid.origin_lat,
        grid.origin_lon,
        grid.origin_alt,
        wind=Wind(3.0, 270.0, 1.0, 5.0, rng=np.random.default_rng([seed, 0])),
        seed=seed,
    )
    v = world.add_vehicle("scout", (-5.0, -5.0, 0.0), gps_sigma_m=sigma, gps_bias_sigma_m=bias)
    v.arm()
    v.takeoff(15.0)
    world.run_until(10.0)
    f = PositionFilter(sigma, bias, 30.0)
    tracker = CellTracker(grid)
    rng = np.random.default_rng([seed, 99])
    route = lawnmower_cells(grid.cols, grid.rows)
    k, seq, next_vel = 0, -1, 0.0
    target = grid.cell_center_enu(*route[0])
    v.goto(float(target[0]), float(target[1]), 15.0, speed_m_s=5.0)
    raw_err, est_err, nees, truth_c, raw_c, est_c, hyst_c = [], [], [], [], [], [], []
    while world.clock.now() < 10.0 + minutes * 60.0:
        t = world.step()
        if math.hypot(v.pos[0] - v.target[0], v.pos[1] - v.target[1]) < 3.0:
            k += 1
            target = grid.cell_center_enu(*route[k % len(route)])
            v.goto(float(target[0]), float(target[1]), 15.0, speed_m_s=5.0)
        if t >= next_vel:
            next_vel = t + 0.1
            ve, vn, _ = v.velocity_estimate()
            f.update_velocity(t, ve + rng.normal(0, 0.03), vn + rng.normal(0, 0.03))
        g = v.last_gps
        if g.seq == seq:
            continue
        seq = g.seq
        f.update_gps(t, g.east_m, g.north_m)
        fe, fn = f.position()
        cell_h = tracker.update(fe, fn)
        if t < 40.0:
            continue  # let the filter settle
        te, tn = v.pos[0], v.pos[1]
        raw_err.append(math.hypot(g.east_m - te, g.north_m - tn))
        e = np.array([fe - te, fn - tn])
        est_err.append(math.hypot(*e))
        nees.append(float(e @ np.linalg.solve(f.position_cov, e)))
        cells = grid.field_cell_of_enu(np.array([te, g.east_m, fe]), np.array([tn, g.north_m, fn]))
        tc = (int(cells[0][0]), int(cells[1][0]))
        if tc[0] < 0:
            continue  # outside the field: no true cell
        truth_c.append(tc)
        raw_c.append((int(cells[0][1]), int(cells[1][1])))
        est_c.append((int(cells[0][2]), int(cells[1][2])))
        hyst_c.append(cell_h)

    def rms(x):
        return float(np.sqrt(np.mean(np.square(x))))

    def wrong(c):
        return float(np.mean([a != b for a, b in zip(c, truth_c, strict=True)]))

    def changes(c):
        return sum(a != b for a, b in zip(c[1:], c[:-1], strict=True))

    nees = np.asarray(nees)
    lo, hi = chi2.ppf([0.025, 0.975], 2)
    return {
        "raw_rms": rms(raw_err),
        "filter_rms": rms(est_err),
        "raw_cell": wrong(raw_c),
        "filter_cell": wrong(est_c),
        "hyst_cell": wrong(hyst_c),
        "nees_mean": float(nees.mean()),
        "nees_inside": float(np.mean((nees > lo) & (nees < hi))),
        "n": len(nees),
        "rejected": f.rejected,
        "raw_flips": changes(raw_c) / max(changes(truth_c), 1),
        "filter_flips": changes(est_c) / max(changes(truth_c), 1),
        "hyst_flips": changes(hyst_c) / max(changes(truth_c), 1),
    }


def orbit_errors(wind_m_s: float, seed: int) -> np.ndarray:
    world = World(
        -20.54,
        -47.40,
        1000.0,
        wind=Wind(
            wind_m_s, 270.0, 1.0 if wind_m_s else 0.0, 5.0, rng=np.random.default_rng([seed, 0])
        ),
        seed=seed,
    )
    v = world.add_vehicle("capture", (-5.0, -5.0, 0.0))
    v.arm()
    v.takeoff(4.0)
    world.run_until(15.0)
    plan = plan_orbit(
        (20.0, 20.0, 0.0), 1.4, None, radius_m=1.2, n_azimuths=6, pass_alts_m=(0.5, 2.0)
    )
    errs = []
    for wp in plan.waypoints:
        v.goto(wp.east, wp.north, wp.up, yaw_deg=wp.yaw_deg, speed_m_s=2.0)
        slow, t0 = 0.0, world.clock.now()
        while world.clock.now() - t0 < 30.0:  # the executor's settle test, bounded
            world.step()
            ve, vn, vu = v.velocity_estimate()
            slow = slow + world.dt_s if math.sqrt(ve * ve + vn * vn + vu * vu) < 0.3 else 0.0
            if slow >= 1.0 and world.clock.now() - t0 > 1.0:
                break
        errs.append(math.hypot(v.pos[0] - wp.east, v.pos[1] - wp.north))
    return np.asarray(errs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=20.0, help="simulated flight per seed")
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    grid = load_mission(DEMO).grid_map()
    t0 = time.perf_counter()
    print(
        f"demo field {grid.width_m:.0f} x {grid.length_m:.0f} m, {grid.cols}x{grid.rows} cells; "
        f"{args.seeds} seeds x {args.minutes:g} simulated min; wind 3 m/s + 1 m/s gusts"
    )
    for label, sigma, bias in (
        ("white 1 m + GM bias 1.5 m / 30 s (SPEC)", 1.0, 1.5),
        ("white 1 m only", 1.0, 0.0),
    ):
        runs = [scout_run(grid, sigma, bias, s, args.minutes) for s in range(args.seeds)]
        m = {k: float(np.mean([r[k] for r in runs])) for k in runs[0]}
        print(f"\nGPS {label}:")
        print(
            f"  position RMS     raw {m['raw_rms']:.2f} m   filter {m['filter_rms']:.2f} m   "
            f"ratio filter/raw {m['filter_rms'] / m['raw_rms']:.2f}  (target <= 0.60)"
        )
        print(
            f"  cell misassigned raw {m['raw_cell']:.1%}   filter {m['filter_cell']:.1%}   "
            f"filter+hysteresis {m['hyst_cell']:.1%}   ratio filter/raw "
            f"{m['filter_cell'] / max(m['raw_cell'], 1e-9):.2f}"
        )
        print(
            f"  cell changes per true change: raw {m['raw_flips']:.2f}   filter "
            f"{m['filter_flips']:.2f}   filter+hysteresis {m['hyst_flips']:.2f}  (ideal 1.00)"
        )
        print(
            f"  NEES mean {m['nees_mean']:.2f} (consistent: 2.00)   share inside chi2(2) 95 % "
            f"bounds {m['nees_inside']:.1%} (consistent: 95 %)   fixes {int(m['n'])}/seed, "
            f"gate rejections {m['rejected']:.0f}"
        )
    calm = np.concatenate([orbit_errors(0.0, s) for s in range(args.seeds)])
    windy = np.concatenate([orbit_errors(5.0, s) for s in range(args.seeds)])
    print("\norbit waypoint tracking (r 1.2 m, 12 waypoints, settle as the executor does):")
    print(f"  calm       mean {calm.mean():.2f} m   max {calm.max():.2f} m")
    print(
        f"  5 m/s wind mean {windy.mean():.2f} m   max {windy.max():.2f} m   "
        f"ratio windy/calm {windy.mean() / max(calm.mean(), 1e-9):.1f}x"
    )
    print(f"\n({time.perf_counter() - t0:.0f} s wall)")


if __name__ == "__main__":
    main()

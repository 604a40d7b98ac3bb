"""GPS -> cell throughput: ``GridMap.cells_of`` (numpy) beside a plain Python loop.

Run: ``python benchmarks/bench_geo.py [--points 1000000]``

Both sides map the same random fixes (about 17 % of them outside the field) on one
core. The plain loop is what a direct port of the paper's Eq. 7 looks like (``math.floor``
per point; for the rotated field, pymap3d's scalar ``geodetic2enu`` per point). It runs on
a subset and is scaled to the full count, which the output says. The two must agree
on every point of the subset, or the benchmark fails.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core, as the target says

import argparse  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import pymap3d  # noqa: E402

from aqr_field.field.geo import GridMap  # noqa: E402

BOX = (-20.5400, -47.4010, -20.5393, -47.4000)


def best_of(fn, repeats: int) -> float:
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def loop_box(lats, lons, grid: GridMap) -> list[tuple[int, int]]:
    lat_min, lon_min, lat_max, lon_max = BOX
    out = []
    for lat, lon in zip(lats, lons, strict=True):
        col = math.floor((lon - lon_min) / (lon_max - lon_min) * grid.cols)
        row = math.floor((lat - lat_min) / (lat_max - lat_min) * grid.rows)
        if 0 <= col < grid.cols and 0 <= row < grid.rows:
            out.append((col, row))
        else:
            out.append((-1, -1))
    return out


def loop_rotated(lats, lons, grid: GridMap) -> list[tuple[int, int]]:
    h = math.radians(grid.heading_deg)
    c, s = math.cos(h), math.sin(h)
    out = []
    for lat, lon in zip(lats, lons, strict=True):
        e, n, _ = pymap3d.geodetic2enu(lat, lon, grid.origin_alt, grid.origin_lat,
                                       grid.origin_lon, grid.origin_alt)
        u, v = e * c - n * s, e * s + n * c
        col = math.floor(u / grid.cell_width_m)
        row = math.floor(v / grid.cell_length_m)
        if 0 <= col < grid.cols and 0 <= row < grid.rows:
            out.append((col, row))
        else:
            out.append((-1, -1))
    return out


def run_case(name: str, grid: GridMap, lats, lons, loop, subset: int) -> None:
    n = lats.size
    t_vec = best_of(lambda: grid.cells_of(lats, lons), 3)
    sub_lat, sub_lon = lats[:subset].tolist(), lons[:subset].tolist()
    t0 = time.perf_counter()
    looped = loop(sub_lat, sub_lon, grid)
    t_loop = (time.perf_counter() - t0) * (n / subset)
    cols, rows = grid.cells_of(lats[:subset], lons[:subset])
    if list(zip(cols.tolist(), rows.tolist(), strict=True)) != looped:
        raise SystemExit(f"{name}: cells_of and the plain loop disagree")
    outside = float(np.mean(grid.cells_of(lats, lons)[0] < 0))
    print(f"{name:<16} cells_of  {n / t_vec / 1e6:8.2f} M points/s  ({t_vec * 1e3:7.1f} ms for "
          f"{n:,}; {outside:.0%} outside)")
    print(f"{'':<16} loop      {n / t_loop / 1e6:8.3f} M points/s  (ran {subset:,} points, "
          f"scaled to {n:,}: {t_loop:.2f} s)")
    print(f"{'':<16} ratio     {t_loop / t_vec:8.1f}x faster vectorised")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    lat_min, lon_min, lat_max, lon_max = BOX
    pad_lat, pad_lon = 0.05 * (lat_max - lat_min), 0.05 * (lon_max - lon_min)
    lats = rng.uniform(lat_min - pad_lat, lat_max + pad_lat, args.points)
    lons = rng.uniform(lon_min - pad_lon, lon_max + pad_lon, args.points)

    print(f"GPS -> cell, {args.points:,} fixes, 10x10 grid, one core "
          f"(numpy {np.__version__}, pymap3d {pymap3d.__version__})")
    box = GridMap.from_bounds(*BOX)
    run_case("bounds (Eq. 7)", box, lats, lons, loop_box, subset=min(args.points, 100_000))
    rotated = GridMap.from_corner(lat_min, lon_min, 25.0, box.width_m, box.length_m)
    # fixes spread the same way around the rotated field
    u = rng.uniform(-0.05, 1.05, args.points) * rotated.width_m
    v = rng.uniform(-0.05, 1.05, args.points) * rotated.length_m
    r_lats, r_lons, _ = rotated.enu_to_geodetic(*rotated.field_to_enu(u, v))
    run_case("rotated 25 deg", rotated, r_lats, r_lons, loop_rotated,
             subset=min(args.points, 20_000))


if __name__ == "__main__":
    main()

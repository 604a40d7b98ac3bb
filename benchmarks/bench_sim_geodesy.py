"""The simulator's ENU -> geodetic per GPS fix: ``sim_backend.geodesy`` beside pymap3d.

Run: ``python benchmarks/bench_sim_geodesy.py [--points 3000]``

``World.to_geodetic`` solves, for every GPS fix of every simulated drone (5 Hz each),
the ENU point whose ground-level geodetic point is the fix: three fixed-point rounds of
``enu2geodetic`` + ``geodetic2enu`` and a last ``enu2geodetic``. The baseline is that
solve on pymap3d (what the simulator ran before), the other the simulator's own
``World.to_geodetic`` (pymap3d's formulas in scalar code, ``sim_backend/geodesy.py``).
Both run on the same random points over a 2 km square; they must agree bit for bit, or
the benchmark fails. The demo flies about 8,100 fixes.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pymap3d

from sim_backend.world import World

ORIGIN = (-20.5400, -47.4010, 1000.0)  # the demo field's corner


def pymap3d_to_geodetic(east: float, north: float, up: float) -> tuple[float, float, float]:
    """The simulator's solve as it was, on pymap3d."""
    ground = ORIGIN[2]
    te, tn = east, north
    for _ in range(3):
        lat, lon, _ = pymap3d.enu2geodetic(te, tn, 0.0, *ORIGIN)
        e, n, _ = pymap3d.geodetic2enu(lat, lon, ground, *ORIGIN)
        te, tn = te + (east - e), tn + (north - n)
    lat, lon, _ = pymap3d.enu2geodetic(te, tn, 0.0, *ORIGIN)
    return float(lat), float(lon), float(ground + up)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=3000)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    pts = [(float(e), float(n), float(u)) for e, n, u in zip(
        rng.uniform(-1000, 1000, args.points), rng.uniform(-1000, 1000, args.points),
        rng.uniform(0, 40, args.points), strict=True)]
    world = World(*ORIGIN)
    t0 = time.perf_counter()
    want = [pymap3d_to_geodetic(*p) for p in pts]
    t1 = time.perf_counter()
    got = [world.to_geodetic(*p) for p in pts]
    t2 = time.perf_counter()
    if got != want:
        bad = sum(g != w for g, w in zip(got, want, strict=True))
        raise SystemExit(f"sim geodesy differs from pymap3d on {bad} of {len(pts)} points")
    old, new = (t1 - t0) / len(pts), (t2 - t1) / len(pts)
    print(f"{len(pts)} fixes, bit-identical: pymap3d {1e6 * old:.0f} us per fix, "
          f"sim_backend.geodesy {1e6 * new:.0f} us ({old / new:.1f}x); "
          f"the demo's ~8,100 fixes: {8100 * old:.1f} s -> {8100 * new:.2f} s")


if __name__ == "__main__":
    main()

"""The tour solver: OR-Tools routing vs nearest-neighbour on the same detection maps and budget.

On held-out simulated fields (the demo's size), every positive on the detection map (the
scout's oracle: true positions), the capture drone at home with a full battery: plan
each plant's visit (capture frame + orbit, ``planning.visit``), then one tour with each
solver within the same budget (battery minus reserve and planning margin, the return
included). Prints per solver the visits (orbits) that fit, the prize, the battery
spent, and the ratios.

    python benchmarks/bench_tour_solver.py --fields 20 [--first-seed 100]
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np

from aqr_field.field.camera import Camera
from aqr_field.flight.capture_tour import PLAN_MARGIN_FRAC, TRACK_MARGIN_M
from aqr_field.mission import load_mission
from aqr_field.planning.energy import RETURN_MARGIN, FlightModel
from aqr_field.planning.legs import Canopies
from aqr_field.planning.tour import cluster_counts, plan_tour, prizes
from aqr_field.planning.visit import VisitSettings, plan_visit, travel_cost
from sim_backend.plantation import generate_plantation


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fields", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=100)
    ap.add_argument("--candidates", type=int, default=40, help="visits offered to each solver")
    args = ap.parse_args()
    m = load_mission("missions/demo.yaml")
    grid = m.grid_map()
    model = FlightModel.for_mission(m)
    s = VisitSettings(Camera(), model, m.speeds.capture_m_s, m.altitudes.capture_m,
                      m.safety.min_clearance_m, TRACK_MARGIN_M, m.orbit.radius_m,
                      m.orbit.azimuths, tuple(m.altitudes.orbit_passes_m))
    budget = 1.0 - m.battery.reserve_frac - PLAN_MARGIN_FRAC
    home = (-5.0, -5.0, 0.0)

    def travel(a, b):
        return travel_cost(model, s.speed_m_s, a, b)

    def home_cost(p):
        d = math.hypot(p[0] - home[0], p[1] - home[1])
        return model.return_home(d, p[2], m.altitudes.scout_m) * RETURN_MARGIN

    out = {"ortools": [], "nearest": []}
    for seed in range(args.first_seed, args.first_seed + args.fields):
        field = generate_plantation(seed, width_m=grid.width_m, length_m=grid.length_m)
        can = Canopies.of(field)
        pos = np.flatnonzero(field.positive)
        xy = np.stack([field.x_m[pos], field.y_m[pos]], 1)
        value = prizes(np.ones(len(pos)), cluster_counts(xy))
        best = pos[np.argsort(-value, kind="stable")[: args.candidates]]
        visits = []
        for i in best:
            cls = 2 if field.stage[i] == 6 else 1
            prize = float(value[np.flatnonzero(pos == i)[0]])
            vp = plan_visit(int(i), float(field.x_m[i]), float(field.y_m[i]), cls, 0.1, prize,
                            s, can, field)
            if vp is not None:
                visits.append(vp.visit)
        start = (home[0], home[1], 0.0)
        for solver in out:
            t = time.monotonic()
            tour = plan_tour(start, visits, travel, home_cost, budget, solver=solver)
            out[solver].append((len(tour.visits), tour.prize, tour.cost.frac,
                                time.monotonic() - t))
        o, n = out["ortools"][-1], out["nearest"][-1]
        print(f"field {seed}: ortools {o[0]} visits prize {o[1]:.1f} battery {o[2]:.0%} | "
              f"nearest {n[0]} visits prize {n[1]:.1f} battery {n[2]:.0%}", flush=True)
    print(f"\n{args.fields} fields, {args.candidates} candidate visits, budget {budget:.0%}")
    for solver, rows in out.items():
        print(f"{solver:8s} visits {statistics.mean(r[0] for r in rows):5.1f}  prize "
              f"{statistics.mean(r[1] for r in rows):6.1f}  battery "
              f"{statistics.mean(r[2] for r in rows):5.0%}  solve "
              f"{statistics.mean(r[3] for r in rows) * 1000:5.0f} ms")
    o, n = out["ortools"], out["nearest"]
    print(f"ortools / nearest: visits x{sum(r[0] for r in o) / sum(r[0] for r in n):.2f}, "
          f"prize x{sum(r[1] for r in o) / sum(r[1] for r in n):.2f}")


if __name__ == "__main__":
    main()

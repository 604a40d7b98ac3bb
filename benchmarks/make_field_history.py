"""Past flights of one field for the field-memory sweep: run folders with detections.geojson.

Each "flight" is a fresh plantation of the demo field drawn around the field's recurring
foci (``--field A`` or ``B``: 3 foci each, fixed), flown by the scout's lawnmower route
for 200 steps with the simulator's sensor (SPEC: 8 m moving, 14 m on INSPECT); every
positive it detects is written, with 1.5 m of GPS noise, to the run folder's
``detections.geojson`` in the SPEC's schema, beside the ``mission.yaml`` it flew. These
are simulated oracle-sensor flights, not camera-detector flights.

    python benchmarks/make_field_history.py --field A --flights 3 --out runs/field_history/A
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np

from aqr_field.atomic_io import write_atomic
from aqr_field.mission import load_mission
from aqr_field.policy.routes import plan_route
from aqr_field.training.config import TrainConfig, mission_overrides
from aqr_field.training.run import plantation_factory
from aqr_field.training.scout_env import ACTIONS, ScoutEnv

MISSION = Path(__file__).resolve().parents[1] / "missions" / "demo.yaml"
# (u, v, radius) metres in the demo field (104 m x 78 m); the field-memory sweep's truth
FIELDS = {
    "A": [(70.0, 55.0, 8.0), (85.0, 20.0, 7.0), (35.0, 65.0, 6.0)],
    "B": [(55.0, 40.0, 9.0), (90.0, 65.0, 6.0), (20.0, 50.0, 7.0)],
}
GPS_SIGMA_M = 1.5


def flight(folder: Path, foci, seed: int) -> int:
    """One past flight's run folder; returns the detections written."""
    mission = load_mission(MISSION)
    grid = mission.grid_map()
    config = TrainConfig().with_overrides(**mission_overrides(mission), foci=foci)
    rng = np.random.default_rng(seed)
    plantation = plantation_factory(config)(rng)
    env = ScoutEnv(cols=grid.cols, rows=grid.rows, max_steps=200)
    env.reset(options={"plantation": plantation})
    for step in plan_route("lawnmower", None, grid.cols, grid.rows, steps=200):
        env.step(ACTIONS.index(step.action))
    idx = np.flatnonzero(plantation.positive)[env.detected]
    u = plantation.x_m[idx] + rng.normal(0, GPS_SIGMA_M, idx.size)
    v = plantation.y_m[idx] + rng.normal(0, GPS_SIGMA_M, idx.size)
    e, n = grid.field_to_enu(u, v)
    lat, lon, _ = grid.enu_to_geodetic(np.asarray(e), np.asarray(n))
    features = [
        {"type": "Feature",
         "geometry": {"type": "Point", "coordinates": [round(float(x), 8), round(float(y), 8)]},
         "properties": {"class": "diseased" if plantation.stage[i] == 5 else "dead",
                        "confidence": 1.0, "views": 1, "sigma_m": GPS_SIGMA_M}}
        for x, y, i in zip(np.atleast_1d(lon), np.atleast_1d(lat), idx, strict=True)
    ]
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(MISSION, folder / "mission.yaml")
    doc = {"type": "FeatureCollection", "features": features}
    write_atomic(folder / "detections.geojson", (json.dumps(doc) + "\n").encode())
    return len(features)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--field", choices=sorted(FIELDS), default="A")
    ap.add_argument("--flights", type=int, default=3)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    for k in range(args.flights):
        n = flight(Path(args.out) / f"flight{k}", FIELDS[args.field], seed=1000 + k)
        print(f"{args.out}/flight{k}: {n} positives detected")


if __name__ == "__main__":
    main()

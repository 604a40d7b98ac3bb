"""What the capture drone gets out of one battery: planner vs masked DQN vs unmasked DQN vs random.

Flies the demo mission's setup on held-out fields (simulator seeds the policy was not
trained on), every policy on the same field with the same battery, scout and wind, no
images (labels and poses only), and prints per policy: distinct positives framed,
orbits, the mean AQR of the capture frames, the capture drone's battery used, and the
planner's ratios over each baseline. (The tour solver against nearest-neighbour:
``bench_tour_solver.py``.)

    nice python benchmarks/bench_capture_yield.py --fields 20 [--first-seed 100] [--out DIR]
        [--policies planner,dqn] [--workers 2]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import yaml

from aqr_field.flight.executor import MissionExecutor
from aqr_field.flight.journal import read_journal
from aqr_field.mission import load_mission
from aqr_field.perception.frames import scout_frame_source
from aqr_field.policy.package import load_package
from aqr_field.vehicles.factory import build_fleet

ROOT = Path(__file__).resolve().parents[1]
POLICIES = ("planner", "dqn", "dqn-unmasked", "random")


def fly_one(mission_path: Path, run_dir: Path, setup=None) -> dict:
    """Fly a mission in the in-process simulator, no images, as ``aqr-fly rehearse`` does
    (the scout's camera rendered for a ``model`` detector); ``setup(fleet)`` before it."""
    mission = load_mission(mission_path)
    package = load_package(mission.policy_path)
    fleet = build_fleet(mission, "sim", images=False)
    if setup is not None:
        setup(fleet)
    frames = None
    if mission.scout.detector == "model":
        frames = scout_frame_source(mission, world=fleet.world,
                                    drone_name=mission.vehicle_for("scout").name,
                                    row_heading_deg=mission.grid_map().heading_deg)
    run_dir.mkdir(parents=True, exist_ok=True)
    ex = MissionExecutor(mission, package, fleet.vehicles, run_dir, plants=fleet.plants,
                         camera=fleet.camera, scout_frames=frames)

    async def main():
        try:
            return await ex.run()
        finally:
            await fleet.close()

    return asyncio.run(main())


def mission_for(seed: int, policy: str, solver_dir: Path, base: dict) -> Path:
    m = json.loads(json.dumps(base))  # a deep copy
    m["name"] = f"yield-{seed}-{policy}"
    m["sim"]["seed"] = seed
    m["capture"]["policy"] = policy
    m["policy"] = str(ROOT / "policies" / "demo.aqrpkg")
    m["output"] = str(solver_dir)
    path = solver_dir / f"{m['name']}.yaml"
    path.write_text(yaml.safe_dump(m))
    return path


def _finished(run_dir: Path) -> dict | None:
    """The summary of a flight this benchmark finished in ``run_dir`` (its journal's end)."""
    journal = run_dir / "journal.jsonl"
    if not journal.exists():
        return None
    ends = [e for e in read_journal(journal) if e["ev"] == "run_end"]
    return ends[-1]["summary"] if ends else None


def _fly_field(job: tuple) -> tuple[int, str, dict]:
    seed, policy, out, base = job
    run_dir = out / f"{seed}-{policy}"
    done = _finished(run_dir)
    if done is not None:  # flown by an earlier run of this benchmark
        s = done
    else:
        shutil.rmtree(run_dir, ignore_errors=True)  # a flight cut short: fly it again
        s = fly_one(mission_for(seed, policy, out, base), run_dir)
    cap = [v for v in s["vehicles"].values() if v["role"] != "scout"]
    return seed, policy, {
        "framed": s["positives_framed"], "orbits": s["orbits"],
        "aqr": s["mean_aqr"] or 0.0,
        "battery": sum(v["battery_used_frac"] or 0.0 for v in cap),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fields", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=100, help="held out: the demo is seed 0")
    ap.add_argument("--mission", default=str(ROOT / "missions" / "demo.yaml"))
    ap.add_argument("--out", default=None,
                    help="keep the run folders here (a rerun reads the flights already flown)")
    ap.add_argument("--policies", default=",".join(POLICIES), help="comma-separated, planner first")
    ap.add_argument("--workers", type=int, default=1, help="flights in parallel (processes)")
    ap.add_argument("--detector", choices=("model", "oracle"), default=None,
                    help="the scout's (default: the mission's; oracle flies faster)")
    args = ap.parse_args()
    policies = [p for p in args.policies.split(",") if p]
    base = yaml.safe_load(Path(args.mission).read_text())
    if args.detector:
        base["scout"]["detector"] = args.detector
    out = Path(args.out or tempfile.mkdtemp(prefix="bench-yield-"))
    out.mkdir(parents=True, exist_ok=True)
    rows: dict[str, dict[int, dict]] = {p: {} for p in policies}
    t0 = time.monotonic()
    seeds = range(args.first_seed, args.first_seed + args.fields)
    jobs = [(seed, policy, out, base) for seed in seeds for policy in policies]
    with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
        for seed, policy, r in pool.imap_unordered(_fly_field, jobs):
            rows[policy][seed] = r
            print(f"field {seed} {policy:13s} framed {r['framed']:3d} orbits "
                  f"{r['orbits']:3d} capture AQR {r['aqr']:.2f} battery "
                  f"{r['battery']:.0%}", flush=True)
    print(f"\n{args.fields} held-out fields (seeds {args.first_seed}..), same battery "
          f"({base['battery']['capacity_min']} min, reserve {base['battery']['reserve_frac']}), "
          f"scout detector {base['scout'].get('detector', 'model')}; "
          f"{time.monotonic() - t0:.0f} s wall")
    mean = {p: {k: statistics.mean(r[k] for r in rows[p].values()) for k in next(
        iter(rows[p].values()))} for p in policies}
    print(f"{'policy':14s} {'framed':>7s} {'orbits':>7s} {'AQR':>6s} {'battery':>8s}")
    for p in policies:
        m = mean[p]
        print(f"{p:14s} {m['framed']:7.1f} {m['orbits']:7.1f} {m['aqr']:6.2f} {m['battery']:8.0%}")
    first = policies[0]
    for p in policies[1:]:
        b = mean[p]
        print(f"{first} / {p}: framed x{mean[first]['framed'] / max(b['framed'], 1e-9):.1f}, "
              f"orbits x{mean[first]['orbits'] / max(b['orbits'], 1e-9):.1f}")


if __name__ == "__main__":
    main()

"""The demo's simulated / wall time ratio with 1080p frames versus without pixels.

Issue #4 asks ``aqr-fly missions/demo.yaml`` to fly at least 50x real time. Each mode
flies the whole demo mission (two drones, ~60 frames) in the in-process simulator, in
turn, ``--repeats`` times interleaved; the median per mode is printed with its ratio
to the image-less baseline. The flights are identical in simulated time (labels and
flight do not depend on pixels), so only the wall time differs.

    python benchmarks/bench_frames.py [--repeats 3] [--image-size 1920x1080]
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import tempfile
from pathlib import Path

from aqr_field.cli.fly import parse_image_size
from aqr_field.flight.executor import MissionExecutor
from aqr_field.mission import load_mission
from aqr_field.policy.package import load_package
from aqr_field.vehicles.factory import build_fleet

DEMO = Path(__file__).resolve().parent.parent / "missions" / "demo.yaml"
MODES = ("images", "no-images")


def fly_demo(mode: str, size: tuple[int, int], run_dir: Path) -> dict:
    mission = load_mission(DEMO)
    package = load_package(mission.policy_path)
    fleet = build_fleet(mission, "sim", images=mode != "no-images")
    for vehicle in fleet.vehicles.values():
        vehicle.set_image_size(*size)
    run_dir.mkdir(parents=True)
    executor = MissionExecutor(
        mission, package, fleet.vehicles, run_dir, plants=fleet.plants, camera=fleet.camera
    )

    async def main() -> dict:
        try:
            return await executor.run()
        finally:
            await fleet.close()

    return asyncio.run(main())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--image-size", default="1920x1080")
    args = ap.parse_args()
    size = parse_image_size(args.image_size)
    ratios: dict[str, list[float]] = {m: [] for m in MODES}
    sim_s: dict[str, set[float]] = {m: set() for m in MODES}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.repeats):
            for mode in MODES:
                summary = fly_demo(mode, size, Path(tmp) / f"{mode}-{k}")
                ratios[mode].append(summary["sim_wall_ratio"])
                sim_s[mode].add(round(summary["sim_time_s"], 3))
                print(f"  {mode:>12} run {k + 1}: {summary['sim_wall_ratio']:.0f}x", flush=True)
    base = statistics.median(ratios["no-images"])
    print(f"\ndemo mission, {size[0]}x{size[1]} frames, median of {args.repeats}:")
    print(f"{'mode':>14} {'sim/wall':>9} {'vs no-images':>13} {'sim time s':>11}")
    for mode in MODES:
        med = statistics.median(ratios[mode])
        sims = ", ".join(f"{s:.1f}" for s in sorted(sim_s[mode]))
        print(f"{mode:>14} {med:8.0f}x {med / base:12.2f}x {sims:>11}")


if __name__ == "__main__":
    main()

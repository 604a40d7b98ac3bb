"""Positives mapped from pixels vs the paper's oracle sensor, on the same route, held-out fields.

Run: ``python benchmarks/bench_perception.py [--fields 20] [--first-seed 5000]
[--detector policies/detector.onnx] [--period 1.5] [--steps 200] [--workers 2]
[--json OUT.json]``

Each field is the demo mission with ``sim.seed`` = first-seed + i (plantations the
detector never saw: ``aqr-fly dataset generate`` draws its fields from
``default_rng([seed, i])``, the mission from the integer seed). It is flown twice in the
in-process simulator with the mission's wind and GPS noise, the same value-coverage
route both times: once with ``scout.detector: oracle`` (the paper's 8 m / 14 m
proximity sensor, which knows every plant's stage), once with ``model`` (the ONNX
detector on the renderer's 640 x 360 frames, georeferenced from the *estimated* pose).
Printed per field and pooled:

- plant-level recall and precision of positives of each map against the truth (within
  the scoring tolerance, ``--match``; default the GPS-scale 2 m), the model's recall
  as a ratio of the oracle's, and duplicates (a plant mapped twice on a revisit);
- georeferencing error: (a) of the map's plants, one-to-one with the true positives,
  under the mission's GPS noise (what the capture drone gets), and (b) of every box
  centre from the *true* pose (the geometry and the detector alone), against the
  nearest true plant; and (c) of the map against itself (the one-to-one pairs with
  the field's common offset removed: the shape of the map, whatever its anchoring);
- scout frames processed, and detector milliseconds per frame (wall clock in this
  process, load included; ``benchmarks/bench_detector.py`` times it on a pinned core).
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import multiprocessing
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from aqr_field.flight.executor import MissionExecutor
from aqr_field.mission import load_mission
from aqr_field.perception.detector import OnnxDetector
from aqr_field.perception.frames import SimFrameSource, scout_frame_source
from aqr_field.perception.georef import georeference
from aqr_field.perception.scoring import MATCH_M, score_positions
from aqr_field.perception.scout_perception import BOX_CENTRE_UP_M, EDGE_PX
from aqr_field.policy.package import load_package
from aqr_field.vehicles.base import CameraPoseStamp
from aqr_field.vehicles.factory import build_fleet

ROOT = Path(__file__).resolve().parent.parent
DEMO = ROOT / "missions" / "demo.yaml"


class RecordingSource(SimFrameSource):
    """The sim source, keeping the true camera pose of each frame it renders."""

    poses: list[CameraPoseStamp]

    def read(self):
        d = self.world.vehicles[self.drone_name]
        e, n, u = d.true_enu()
        self.poses.append(CameraPoseStamp(e, n, u - d.home[2], d.yaw_deg, d.gimbal_pitch_deg))
        return super().read()


class TimedDetector:
    """The ONNX detector, keeping each frame's boxes and its wall time."""

    def __init__(self, detector: OnnxDetector):
        self.detector, self.boxes, self.ms = detector, [], []

    def detect(self, image):
        t = time.perf_counter()
        dets = self.detector.detect(image)
        self.ms.append(1000 * (time.perf_counter() - t))
        self.boxes.append(dets)
        return dets


def _mission(seed: int, detector: str, period_s: float, steps: int | None = None):
    base = load_mission(DEMO)
    scout = base.scout.model_copy(
        update={"detector": detector, "steps": steps or base.scout.steps,
                "camera": base.scout.camera.model_copy(update={"period_s": period_s})}
    )
    sim = base.sim.model_copy(update={"seed": seed})
    mission = base.model_copy(update={"scout": scout, "sim": sim})
    mission._source = base.source
    return mission


def fly(seed: int, kind: str, package, detector: OnnxDetector | None, period_s: float,
        steps: int | None):
    """One flight; returns (executor, fleet, recording source or None, timed detector)."""
    mission = _mission(seed, kind, period_s, steps)
    fleet = build_fleet(mission, "sim", images=False)
    source = timed = None
    if kind == "model":
        base = scout_frame_source(mission, world=fleet.world, drone_name="scout")
        source = RecordingSource(fleet.world, "scout", base.camera, seed=seed)
        source.poses = []
        timed = TimedDetector(detector)
    with tempfile.TemporaryDirectory() as run_dir:
        executor = MissionExecutor(
            mission, package, fleet.vehicles, run_dir, plants=fleet.plants,
            camera=fleet.camera, scout_frames=source,
        )
        if timed is not None:  # the executor loads the package's detector; time that one
            real_preflight = executor._preflight

            async def preflight(journal):
                await real_preflight(journal)
                executor.ctx.detector = timed

            executor._preflight = preflight

        async def main():
            try:
                return await executor.run()
            finally:
                await fleet.close()

        asyncio.run(main())
    return executor, fleet, source, timed


def true_pose_errors(source: RecordingSource, timed: TimedDetector, plants) -> np.ndarray:
    """Each inner box centre georeferenced from the true pose: distance to the nearest plant."""
    tree = cKDTree(np.column_stack([plants.x_m, plants.y_m]))
    cam = source.camera
    out = []
    for pose, dets in zip(source.poses, timed.boxes, strict=False):
        if len(dets) == 0:
            continue
        x = dets.xyxy
        inner = ((x[:, 0] > EDGE_PX) & (x[:, 1] > EDGE_PX) & (x[:, 2] < cam.width_px - EDGE_PX)
                 & (x[:, 3] < cam.height_px - EDGE_PX))
        dets = dets[inner]
        if len(dets) == 0:
            continue
        g = georeference(cam, pose, dets.centres,
                         plane_up_m=np.asarray(BOX_CENTRE_UP_M)[dets.class_id])
        d, _ = tree.query(np.column_stack([g.east[g.valid], g.north[g.valid]]))
        out.extend(d)
    return np.asarray(out)


def relative_errors(mapped: np.ndarray, truth: np.ndarray, match_m: float) -> np.ndarray:
    """The one-to-one pairs' errors once the map's common offset (their mean) is removed:
    how well the map agrees with itself, whatever its anchoring."""
    if len(mapped) == 0 or len(truth) == 0:
        return np.zeros(0)
    d = cdist(mapped, truth)
    rows, cols = linear_sum_assignment(np.where(d <= match_m, d, 1e6))
    keep = d[rows, cols] <= match_m
    vec = mapped[rows[keep]] - truth[cols[keep]]
    return np.linalg.norm(vec - vec.mean(axis=0), axis=1)


def field_figures(
    seed: int, detector_path: str, period: float, match_m: float, steps: int | None
) -> dict:
    """Both flights over one field and their figures (runs in a worker process)."""
    base = load_mission(DEMO)
    model_bytes = Path(detector_path).read_bytes()
    package = dataclasses.replace(load_package(base.policy_path), detector=model_bytes)
    detector = OnnxDetector(model_bytes, conf=base.scout.confidence, iou=base.scout.iou,
                            threads=1)
    oracle_ex, fleet, _, _ = fly(seed, "oracle", package, None, period, steps)
    model_ex, _, source, timed = fly(seed, "model", package, detector, period, steps)
    plants = fleet.plants
    pos = np.asarray(plants.positive)
    truth = np.column_stack([np.asarray(plants.x_m)[pos], np.asarray(plants.y_m)[pos]])
    o = score_positions(oracle_ex.ctx.detections.positions(True), truth, match_m)
    m = score_positions(model_ex.ctx.detections.positions(True), truth, match_m)
    te = true_pose_errors(source, timed, plants)
    rel = relative_errors(model_ex.ctx.detections.positions(True), truth, match_m)
    return {
        "seed": seed, "true_positives": int(pos.sum()), "frames": len(timed.boxes),
        "oracle": o.as_dict(), "model": m.as_dict(),
        "map_errors_m": [round(float(v), 3) for v in m.errors_m],
        "true_pose_errors_m": [round(float(v), 3) for v in te],
        "relative_errors_m": [round(float(v), 3) for v in rel],
        "registered_frames": model_ex.ctx.detections.registered,
        "detect_ms": [round(v, 2) for v in timed.ms],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fields", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=5000)
    ap.add_argument("--detector", default=str(ROOT / "policies" / "detector.onnx"))
    ap.add_argument("--period", type=float, default=None,
                    help="scout frame period, s (default: the demo mission's)")
    ap.add_argument("--match", type=float, default=MATCH_M, help="scoring tolerance, m")
    ap.add_argument("--steps", type=int, default=None,
                    help="scout route steps (default: the demo mission's 200)")
    ap.add_argument("--workers", type=int, default=1, help="fields flown in parallel")
    ap.add_argument("--json", help="write the per-field figures here")
    args = ap.parse_args()

    base = load_mission(DEMO)
    period = args.period or base.scout.camera.period_s
    detector = OnnxDetector(args.detector)
    print(f"{args.fields} held-out fields (demo mission, sim.seed {args.first_seed}..), "
          f"{args.steps or base.scout.steps} scout steps, frame period {period:g} s, match "
          f"within {args.match:g} m, detector "
          f"{Path(args.detector).name} {detector.input_size[0]}x{detector.input_size[1]}")
    t0 = time.time()
    jobs = [(args.first_seed + i, args.detector, period, args.match, args.steps)
            for i in range(args.fields)]
    rows = []
    with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
        for row in pool.imap(_field_job, jobs):
            rows.append(row)
            o, m = row["oracle"], row["model"]
            te = np.asarray(row["true_pose_errors_m"])
            print(f"seed {row['seed']}: {row['true_positives']} positives, {row['frames']} "
                  f"frames; oracle recall {o['recall']}; model recall {m['recall']} precision "
                  f"{m['precision']} dup {m['duplicates']}; map error median "
                  f"{m['error_median_m']} m; true-pose box error median "
                  f"{np.median(te) if te.size else float('nan'):.3f} m  "
                  f"[{time.time() - t0:.0f} s]", flush=True)
    me = np.concatenate([np.asarray(r["map_errors_m"]) for r in rows])
    te = np.concatenate([np.asarray(r["true_pose_errors_m"]) for r in rows])
    re = np.concatenate([np.asarray(r["relative_errors_m"]) for r in rows])
    ms = np.concatenate([np.asarray(r["detect_ms"]) for r in rows])

    def pooled(kind: str, key: str) -> float:
        num = sum(r[kind][key] * r["true_positives"] for r in rows if r[kind][key] is not None)
        return num / sum(r["true_positives"] for r in rows)

    o_rec, m_rec = pooled("oracle", "recall"), pooled("model", "recall")
    det = sum(r["model"]["detected_positives"] for r in rows)
    prec = sum(r["model"]["precision"] * r["model"]["detected_positives"] for r in rows
               if r["model"]["precision"] is not None) / max(det, 1)
    dup = sum(r["model"]["duplicates"] for r in rows)
    print()
    print(f"pooled over {args.fields} fields ({sum(r['true_positives'] for r in rows)} "
          f"positives):")
    print(f"  recall: oracle {o_rec:.3f}, model {m_rec:.3f} = {m_rec / o_rec:.3f}x the "
          f"oracle's (goal >= 0.95x)")
    print(f"  precision of the model's map: {prec:.3f} (goal >= 0.9); duplicates "
          f"{dup} of {det} mapped positives")
    print(f"  georeferencing, map plants under the mission's GPS noise: median "
          f"{np.median(me):.2f} m, p95 {np.percentile(me, 95):.2f} m (goal <= 0.5 / 1.5 m)")
    print(f"  the map against itself (each field's common offset removed): median "
          f"{np.median(re):.2f} m, p95 {np.percentile(re, 95):.2f} m; frames registered "
          f"against the map {sum(r['registered_frames'] for r in rows)} of "
          f"{sum(r['frames'] for r in rows)}")
    print(f"  georeferencing, box centres from the true pose: median {np.median(te):.2f} m, "
          f"p95 {np.percentile(te, 95):.2f} m")
    print(f"  detector: {np.median(ms):.1f} ms per frame median (wall, this process), "
          f"{len(ms)} frames, one per {period:g} s of flight")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


def _field_job(job: tuple) -> dict:
    return field_figures(*job)


if __name__ == "__main__":
    main()

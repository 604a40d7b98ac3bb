"""Positives mapped from pixels vs the paper's oracle sensor, on the same route, held-out fields.

Run: ``python benchmarks/bench_perception.py [--fields 20] [--first-seed 5000]
[--detector policies/detector.onnx] [--period 1.5] [--steps 200] [--workers 2]
[--rtk] [--record DIR] [--json OUT.json]``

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

``--rtk`` flies each field's model route a second time with an RTK-grade GPS (2 cm
noise and bias, ``RTK_GPS``) and prints its figures beside the mission GPS's: the
georeferencing floor measured, not argued. Both print the anchoring's floor, the 2-D
error of a bias averaged over the flight (``DetectionMap.anchor_sigma_m`` per axis).
``--record DIR`` keeps every model flight's frames for
``benchmarks/replay_perception.py``, which rebuilds the map from them in seconds.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import math
import multiprocessing
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from aqr_field.flight import scout_phase
from aqr_field.flight.executor import MissionExecutor
from aqr_field.mission import load_mission
from aqr_field.perception.detector import OnnxDetector
from aqr_field.perception.frames import SimFrameSource, scout_frame_source
from aqr_field.perception.georef import georeference
from aqr_field.perception.scoring import MATCH_M, score_positions
from aqr_field.perception.scout_perception import BOX_CENTRE_UP_M, EDGE_PX, FrameMapper
from aqr_field.policy.package import load_package
from aqr_field.vehicles.base import CameraPoseStamp
from aqr_field.vehicles.factory import build_fleet

ROOT = Path(__file__).resolve().parent.parent
DEMO = ROOT / "missions" / "demo.yaml"
# RTK fixed: centimetre noise, a centimetre-level wander (the same tau as the mission's)
RTK_GPS = {"sigma_m": 0.02, "bias_sigma_m": 0.02}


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


def _mission(seed: int, detector: str, period_s: float, steps: int | None = None,
             gps: dict | None = None):
    base = load_mission(DEMO)
    scout = base.scout.model_copy(
        update={"detector": detector, "steps": steps or base.scout.steps,
                "camera": base.scout.camera.model_copy(update={"period_s": period_s})}
    )
    sim = base.sim.model_copy(update={"seed": seed})
    if gps is not None:
        sim = sim.model_copy(update={"gps": sim.gps.model_copy(update=gps)})
    mission = base.model_copy(update={"scout": scout, "sim": sim})
    mission._source = base.source
    return mission


class RecordingMapper(FrameMapper):
    """The scout's frame mapper, keeping what each merge is given and the true pose of the
    frame: the input of ``benchmarks/replay_perception.py`` (the map without re-flying)."""

    record: list
    source: RecordingSource

    def merge(self, dets, pose, time_s):
        self.record.append((dets, pose, self.source.poses[-1], time_s))
        return super().merge(dets, pose, time_s)


def fly(seed: int, kind: str, package, detector: OnnxDetector | None, period_s: float,
        steps: int | None, gps: dict | None = None):
    """One flight; returns (executor, fleet, recording source or None, timed detector,
    the merges' record)."""
    mission = _mission(seed, kind, period_s, steps, gps)
    fleet = build_fleet(mission, "sim", images=False)
    source = timed = None
    record: list = []
    if kind == "model":
        base = scout_frame_source(mission, world=fleet.world, drone_name="scout")
        source = RecordingSource(fleet.world, "scout", base.camera, seed=seed)
        source.poses = []
        timed = TimedDetector(detector)
        mapper = type("Mapper", (RecordingMapper,), {"record": record, "source": source})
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

        real_mapper = scout_phase.FrameMapper
        if timed is not None:  # this process flies one field at a time
            scout_phase.FrameMapper = mapper
        try:
            asyncio.run(main())
        finally:
            scout_phase.FrameMapper = real_mapper
    return executor, fleet, source, timed, record


def save_record(path: Path, record: list, plants, camera, gps) -> None:
    """One flight's merges (boxes, estimated and true pose, time) and the field's truth."""
    boxes = [d for d, *_ in record]
    frame = np.concatenate([np.full(len(d), i) for i, d in enumerate(boxes)] + [np.zeros(0)])

    def poses(k: int) -> np.ndarray:
        return np.array([[r[k].east_m, r[k].north_m, r[k].up_m, r[k].yaw_deg, r[k].pitch_deg]
                         for r in record]).reshape(-1, 5)

    np.savez_compressed(
        path,
        xyxy=np.concatenate([d.xyxy for d in boxes] + [np.zeros((0, 4))]),
        confidence=np.concatenate([d.confidence for d in boxes] + [np.zeros(0)]),
        class_id=np.concatenate([d.class_id for d in boxes] + [np.zeros(0, int)]).astype(int),
        frame=frame.astype(int), time_s=np.array([r[3] for r in record]),
        pose=poses(1), true_pose=poses(2),
        plant_en=np.column_stack([np.asarray(plants.x_m), np.asarray(plants.y_m)]),
        plant_positive=np.asarray(plants.positive, bool),
        camera=np.array([camera.width_px, camera.height_px, camera.hfov_deg]),
        gps=np.array([gps.sigma_m, gps.bias_sigma_m, gps.bias_tau_s]),
    )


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


def model_figures(model_ex, source, timed, plants, truth, match_m: float) -> dict:
    """A model flight's map against the truth and its georeferencing errors."""
    mapped = model_ex.ctx.detections.positions(True)
    m = score_positions(mapped, truth, match_m)
    te = true_pose_errors(source, timed, plants)
    rel = relative_errors(mapped, truth, match_m)
    return {
        "score": m.as_dict(), "frames": len(timed.boxes),
        "map_errors_m": [round(float(v), 3) for v in m.errors_m],
        "true_pose_errors_m": [round(float(v), 3) for v in te],
        "relative_errors_m": [round(float(v), 3) for v in rel],
        "registered_frames": model_ex.ctx.detections.registered,
        "anchor_sigma_m": round(model_ex.ctx.detections.anchor_sigma_m, 3),
        "detect_ms": [round(v, 2) for v in timed.ms],
    }


def field_figures(
    seed: int, detector_path: str, period: float, match_m: float, steps: int | None,
    rtk: bool, record_dir: str | None,
) -> dict:
    """The flights over one field and their figures (runs in a worker process)."""
    base = load_mission(DEMO)
    model_bytes = Path(detector_path).read_bytes()
    package = dataclasses.replace(load_package(base.policy_path), detector=model_bytes)
    detector = OnnxDetector(model_bytes, conf=base.scout.confidence, iou=base.scout.iou,
                            threads=1)
    oracle_ex, fleet, _, _, _ = fly(seed, "oracle", package, None, period, steps)
    plants = fleet.plants
    pos = np.asarray(plants.positive)
    truth = np.column_stack([np.asarray(plants.x_m)[pos], np.asarray(plants.y_m)[pos]])
    o = score_positions(oracle_ex.ctx.detections.positions(True), truth, match_m)
    row = {"seed": seed, "true_positives": int(pos.sum()), "oracle": o.as_dict()}
    for name, gps in [("model", None), ("rtk", RTK_GPS)][: 2 if rtk else 1]:
        ex, _, source, timed, record = fly(seed, "model", package, detector, period, steps, gps)
        row[name] = model_figures(ex, source, timed, plants, truth, match_m)
        if record_dir is not None:
            save_record(Path(record_dir) / f"{name}-{seed}.npz", record, plants,
                        source.camera, ex.mission.sim.gps)
    return row


def rayleigh(sigma: float) -> tuple[float, float]:
    """Median and p95 of a 2-D error with ``sigma`` per axis (the anchoring's floor)."""
    return sigma * math.sqrt(2 * math.log(2)), sigma * math.sqrt(2 * math.log(20))


def report_map(rows: list[dict], kind: str, label: str) -> None:
    """The pooled georeferencing figures of one GPS's model flights."""
    me = np.concatenate([np.asarray(r[kind]["map_errors_m"]) for r in rows])
    re = np.concatenate([np.asarray(r[kind]["relative_errors_m"]) for r in rows])
    te = np.concatenate([np.asarray(r[kind]["true_pose_errors_m"]) for r in rows])
    anchor = float(np.sqrt(np.mean([r[kind]["anchor_sigma_m"] ** 2 for r in rows])))
    lo, hi = rayleigh(anchor)
    print(f"  {label}: map plants median {np.median(me):.2f} m, p95 "
          f"{np.percentile(me, 95):.2f} m (goal <= 0.5 / 1.5 m); the map against itself "
          f"(each field's common offset removed) median {np.median(re):.2f} m, p95 "
          f"{np.percentile(re, 95):.2f} m; box centres from the true pose median "
          f"{np.median(te):.2f} m, p95 {np.percentile(te, 95):.2f} m")
    print(f"    the anchoring's floor (the bias's flight average, {anchor:.2f} m per axis): "
          f"median {lo:.2f} m, p95 {hi:.2f} m; frames registered against the map "
          f"{sum(r[kind]['registered_frames'] for r in rows)} of "
          f"{sum(r[kind]['frames'] for r in rows)}")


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
    ap.add_argument("--rtk", action="store_true",
                    help="fly each field's model route again with an RTK-grade GPS "
                    f"({RTK_GPS['sigma_m']} m noise, {RTK_GPS['bias_sigma_m']} m bias)")
    ap.add_argument("--record", metavar="DIR",
                    help="keep each model flight's frames here for replay_perception.py")
    ap.add_argument("--workers", type=int, default=1, help="fields flown in parallel")
    ap.add_argument("--json", help="write the per-field figures here")
    args = ap.parse_args()

    base = load_mission(DEMO)
    period = args.period or base.scout.camera.period_s
    detector = OnnxDetector(args.detector)
    if args.record:
        Path(args.record).mkdir(parents=True, exist_ok=True)
    print(f"{args.fields} held-out fields (demo mission, sim.seed {args.first_seed}..), "
          f"{args.steps or base.scout.steps} scout steps, frame period {period:g} s, match "
          f"within {args.match:g} m, detector "
          f"{Path(args.detector).name} {detector.input_size[0]}x{detector.input_size[1]}")
    t0 = time.time()
    jobs = [(args.first_seed + i, args.detector, period, args.match, args.steps, args.rtk,
             args.record) for i in range(args.fields)]
    kinds = ["model", "rtk"] if args.rtk else ["model"]
    rows = []
    with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
        for row in pool.imap(_field_job, jobs):
            rows.append(row)
            o, m = row["oracle"], row["model"]["score"]
            print(f"seed {row['seed']}: {row['true_positives']} positives, "
                  f"{row['model']['frames']} frames; oracle recall {o['recall']}; model "
                  f"recall {m['recall']} precision {m['precision']} dup {m['duplicates']}; "
                  f"map error median {m['error_median_m']} m"
                  + (f"; RTK map error median {row['rtk']['score']['error_median_m']} m"
                     if args.rtk else "")
                  + f"  [{time.time() - t0:.0f} s]", flush=True)
    ms = np.concatenate([np.asarray(r["model"]["detect_ms"]) for r in rows])

    def pooled(kind: str, key: str) -> float:
        score = (lambda r: r[kind]) if kind == "oracle" else (lambda r: r[kind]["score"])
        num = sum(score(r)[key] * r["true_positives"] for r in rows
                  if score(r)[key] is not None)
        return num / sum(r["true_positives"] for r in rows)

    print()
    print(f"pooled over {args.fields} fields ({sum(r['true_positives'] for r in rows)} "
          f"positives):")
    o_rec = pooled("oracle", "recall")
    for kind in kinds:
        label = "mission GPS" if kind == "model" else "RTK-grade GPS"
        rec = pooled(kind, "recall")
        det = sum(r[kind]["score"]["detected_positives"] for r in rows)
        prec = sum(r[kind]["score"]["precision"] * r[kind]["score"]["detected_positives"]
                   for r in rows if r[kind]["score"]["precision"] is not None) / max(det, 1)
        dup = sum(r[kind]["score"]["duplicates"] for r in rows)
        print(f"  {label}: recall oracle {o_rec:.3f}, model {rec:.3f} = {rec / o_rec:.3f}x "
              f"the oracle's (goal >= 0.95x); precision {prec:.3f} (goal >= 0.9); "
              f"duplicates {dup} of {det} mapped positives")
    print("georeferencing:")
    for kind in kinds:
        report_map(rows, kind, "mission GPS" if kind == "model" else "RTK-grade GPS")
    print(f"detector: {np.median(ms):.1f} ms per frame median (wall, this process), "
          f"{len(ms)} frames, one per {period:g} s of flight")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))

def _field_job(job: tuple) -> dict:
    return field_figures(*job)


if __name__ == "__main__":
    main()

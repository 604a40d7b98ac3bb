"""Positives mapped from pixels vs the paper's oracle sensor, on the same route, held-out fields.

Run: ``python benchmarks/bench_perception.py [--fields 20] [--first-seed 5000]
[--mission missions/demo.yaml] [--detector policies/detector.onnx] [--period S]
[--steps 200] [--gps mission rtk gcps] [--planting 2.5x0.7] [--workers 2]
[--record DIR] [--json OUT.json]``

Each field is the mission (default the demo) with ``sim.seed`` = first-seed + i
(plantations the detector never saw: ``aqr-fly dataset generate`` draws its fields from
``default_rng([seed, i])``, the mission from the integer seed). It is flown in the
in-process simulator, the same value-coverage route every time: once with
``scout.detector: oracle`` (the paper's proximity sensor), then with ``model`` (the ONNX
detector on the renderer's frames, georeferenced from the *estimated* pose) once per
``--gps`` receiver: ``mission`` (its own ``gps:`` and ``sim.gps``), ``standard``,
``sbas`` or ``rtk`` (the mission and the simulator both fly that kind), ``gcps`` (the
mission's GPS and ``GCPS`` ArUco markers laid between the rows, the map registered to
them). ``--planting`` sets the row and plant spacing. Printed per field and pooled:

- the honest score (``perception/scoring.py``): recall and precision of positives, one
  to one within ``min(1 m, plant spacing / 2)``, duplicates false positives; the map's
  offset and the shape score (the offset removed);
- the flight's mean pose error (estimated minus true camera position, averaged over
  the scout's frames: the floor) and the offset's ratio to it per field (goal <= 1.0x);
- the map's error, box centres from the *true* pose (the geometry and the detector
  alone), the anchoring's floor (``DetectionMap.anchor_sigma_m``), frames registered;
- detector milliseconds per frame (wall clock in this process, load included).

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
from scipy.spatial import cKDTree

from aqr_field.flight import scout_phase
from aqr_field.flight.executor import MissionExecutor
from aqr_field.mission import GcpSpec, ReceiverSpec, SimSpec, load_mission
from aqr_field.perception.detector import OnnxDetector
from aqr_field.perception.frames import SimFrameSource, scout_frame_source
from aqr_field.perception.georef import georeference
from aqr_field.perception.scoring import match_radius, score_map, score_positions
from aqr_field.perception.scout_perception import BOX_CENTRE_UP_M, EDGE_PX, FrameMapper
from aqr_field.policy.package import load_package
from aqr_field.vehicles.base import CameraPoseStamp
from aqr_field.vehicles.factory import build_fleet

ROOT = Path(__file__).resolve().parent.parent
DEMO = ROOT / "missions" / "demo.yaml"


GCPS = 4  # ``--gps gcps``: ground control markers laid between the rows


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


def inter_row_gcps(mission, n: int) -> list[GcpSpec]:
    """``n`` (0-4) surveyed markers between the rows, near the field's corners (the second
    inter-row from each side, a fifth of the way in along the rows)."""
    grid, f = mission.grid_map(), mission.field
    rows = max(1, int(grid.width_m // f.row_spacing_m))
    u0 = (grid.width_m - (rows - 1) * f.row_spacing_m) / 2.0
    us = [u0 + 1.5 * f.row_spacing_m, u0 + (rows - 2.5) * f.row_spacing_m]
    spots = [(us[0], 0.2), (us[1], 0.8), (us[1], 0.2), (us[0], 0.8)][:n]
    out = []
    for k, (u, frac) in enumerate(spots):
        e, north = grid.field_to_enu(u, frac * grid.length_m)
        lat, lon, _ = grid.enu_to_geodetic(e, north, 0.0)
        out.append(GcpSpec(id=k, lat=float(lat), lon=float(lon), alt=f.ground_alt_amsl_m))
    return out


def _mission(seed: int, detector: str, period_s: float, steps: int | None = None,
             gps: str | None = None, path: Path = DEMO, planting: tuple | None = None,
             gcps: int = 0):
    """The bench's mission: ``path`` at ``seed``; ``gps`` a receiver kind the mission and
    the simulator then both fly (the mission's own ``sim.gps`` dropped); ``planting``
    (row spacing, plant spacing) in metres; ``gcps`` markers between the rows."""
    base = load_mission(path)
    scout = base.scout.model_copy(
        update={"detector": detector, "steps": steps or base.scout.steps,
                "camera": base.scout.camera.model_copy(update={"period_s": period_s})}
    )
    sim = base.sim.model_copy(update={"seed": seed})
    update = {"scout": scout, "sim": sim}
    if gps is not None:
        update["gps"] = ReceiverSpec(kind=gps)
        update["sim"] = SimSpec(seed=seed, wind=base.sim.wind)  # flies the mission's gps:
    if planting is not None:
        update["field"] = base.field.model_copy(
            update={"row_spacing_m": planting[0], "plant_spacing_m": planting[1]})
    mission = base.model_copy(update=update)
    if gcps:
        field = mission.field.model_copy(update={"gcps": inter_row_gcps(mission, gcps)})
        mission = mission.model_copy(update={"field": field})
    mission._source = base.source
    return mission


class RecordingMapper(FrameMapper):
    """The scout's frame mapper, keeping what each merge is given and the true pose of the
    frame: the input of ``benchmarks/replay_perception.py`` (the map without re-flying)."""

    record: list
    source: RecordingSource

    def merge(self, dets, pose, time_s, markers=None):
        self.record.append((dets, pose, self.source.poses[-1], time_s))
        return super().merge(dets, pose, time_s, markers)


def fly(seed: int, kind: str, package, detector: OnnxDetector | None, period_s: float,
        steps: int | None, gps: str | None = None, path: Path = DEMO,
        planting: tuple | None = None, gcps: int = 0):
    """One flight; returns (executor, fleet, recording source or None, timed detector,
    the merges' record)."""
    mission = _mission(seed, kind, period_s, steps, gps, path, planting, gcps)
    fleet = build_fleet(mission, "sim", images=False)
    source = timed = None
    record: list = []
    if kind == "model":
        base = scout_frame_source(mission, world=fleet.world, drone_name="scout")
        source = RecordingSource(fleet.world, "scout", base.camera, seed=seed,
                                 row_heading_deg=base.row_heading_deg)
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
        planting=np.array([plants.row_spacing_m, plants.plant_spacing_m]),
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


def mean_pose_error(record: list) -> list[float]:
    """The flight's mean pose error over its scout frames: the estimated camera position
    minus the true one, averaged (east, north), metres: the floor no map beats."""
    if not record:
        return [math.nan, math.nan]
    err = np.array([[r[1].east_m - r[2].east_m, r[1].north_m - r[2].north_m] for r in record])
    return [round(float(v), 3) for v in err.mean(axis=0)]


def model_figures(model_ex, source, timed, record, plants, truth, match_m: float) -> dict:
    """A model flight's map against the truth (the honest score, its offset and shape),
    the flight's mean pose error and the georeferencing of its boxes from the true pose."""
    mapped = model_ex.ctx.detections.positions(True)
    m = score_positions(mapped, truth, match_m)
    te = true_pose_errors(source, timed, plants)
    return {
        "score": score_map(mapped, truth, match_m), "frames": len(timed.boxes),
        "map_errors_m": [round(float(v), 3) for v in m.errors_m],
        "true_pose_errors_m": [round(float(v), 3) for v in te],
        "mean_pose_error_en_m": mean_pose_error(record),
        "registered_frames": model_ex.ctx.detections.registered,
        "markers_seen": model_ex.ctx.perception.get("markers_seen", 0),
        "anchor_sigma_m": round(model_ex.ctx.detections.anchor_sigma_m, 3),
        "detect_ms": [round(v, 2) for v in timed.ms],
    }


def field_figures(
    seed: int, detector_path: str, period: float, steps: int | None, gps_kinds: list,
    record_dir: str | None, path: str, planting: tuple | None,
) -> dict:
    """The flights over one field and their figures (runs in a worker process)."""
    base = load_mission(path)
    model_bytes = Path(detector_path).read_bytes()
    package = dataclasses.replace(load_package(base.policy_path), detector=model_bytes)
    detector = OnnxDetector(model_bytes, conf=base.scout.confidence, iou=base.scout.iou,
                            threads=1)
    oracle_ex, fleet, _, _, _ = fly(seed, "oracle", package, None, period, steps,
                                    path=Path(path), planting=planting)
    plants = fleet.plants
    match_m = match_radius(plants.plant_spacing_m)
    pos = np.asarray(plants.positive)
    truth = np.column_stack([np.asarray(plants.x_m)[pos], np.asarray(plants.y_m)[pos]])
    o = score_positions(oracle_ex.ctx.detections.positions(True), truth, match_m)
    row = {"seed": seed, "true_positives": int(pos.sum()), "match_m": match_m,
           "oracle": o.as_dict()}
    for kind in gps_kinds:
        gps = None if kind in ("mission", "gcps") else kind
        ex, _, source, timed, record = fly(seed, "model", package, detector, period, steps,
                                           gps, Path(path), planting,
                                           GCPS if kind == "gcps" else 0)
        row[kind] = model_figures(ex, source, timed, record, plants, truth, match_m)
        if record_dir is not None:
            save_record(Path(record_dir) / f"{kind}-{seed}.npz", record, plants,
                        source.camera, ex.mission.simulated_gps())
    return row


def rayleigh(sigma: float) -> tuple[float, float]:
    """Median and p95 of a 2-D error with ``sigma`` per axis (the anchoring's floor)."""
    return sigma * math.sqrt(2 * math.log(2)), sigma * math.sqrt(2 * math.log(20))


def report_map(rows: list[dict], kind: str) -> None:
    """The pooled figures of one GPS's model flights: the honest score, its shape, the
    offset against the flight's mean pose error, and the georeferencing."""
    def pooled(key: str, part=lambda sc: sc) -> tuple[float, float]:
        matched = sum(part(r[kind]["score"])["matched"] for r in rows)
        truth = sum(part(r[kind]["score"])["true_positives"] for r in rows)
        det = sum(part(r[kind]["score"])["detected_positives"] for r in rows)
        return matched / max(truth, 1), matched / max(det, 1)

    rec, prec = pooled("score")
    s_rec, s_prec = pooled("shape", lambda sc: sc["shape"])
    dup = sum(r[kind]["score"]["duplicates"] for r in rows)
    det = sum(r[kind]["score"]["detected_positives"] for r in rows)
    offset = np.array([r[kind]["score"]["offset_m"] or math.nan for r in rows])
    pose = np.array([math.hypot(*r[kind]["mean_pose_error_en_m"]) for r in rows])
    me = np.concatenate([np.asarray(r[kind]["map_errors_m"]) for r in rows])
    te = np.concatenate([np.asarray(r[kind]["true_pose_errors_m"]) for r in rows])
    anchor = float(np.sqrt(np.mean([r[kind]["anchor_sigma_m"] ** 2 for r in rows])))
    lo, hi = rayleigh(anchor)
    print(f"  {kind} GPS: absolute recall {rec:.3f}, precision {prec:.3f} (one to one within "
          f"{rows[0]['match_m']:g} m; {dup} duplicates of {det} mapped positives), error "
          f"median {np.median(me) if me.size else math.nan:.2f} m; shape recall {s_rec:.3f}, "
          f"precision {s_prec:.3f}")
    print(f"    map offset median {np.nanmedian(offset):.2f} m (p90 "
          f"{np.nanpercentile(offset, 90):.2f}); the flight's mean pose error median "
          f"{np.median(pose):.2f} m; offset / pose error per field: median "
          f"{np.nanmedian(offset / np.maximum(pose, 1e-3)):.2f}x (goal <= 1.0x)")
    print(f"    box centres from the true pose median {np.median(te):.2f} m, p95 "
          f"{np.percentile(te, 95):.2f} m; the anchoring's floor ({anchor:.2f} m per axis): "
          f"median {lo:.2f} m, p95 {hi:.2f} m; frames registered "
          f"{sum(r[kind]['registered_frames'] for r in rows)} of "
          f"{sum(r[kind]['frames'] for r in rows)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fields", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=5000)
    ap.add_argument("--mission", default=str(DEMO),
                    help="the mission each field is flown as (default missions/demo.yaml)")
    ap.add_argument("--detector", default=str(ROOT / "policies" / "detector.onnx"))
    ap.add_argument("--period", type=float, default=None,
                    help="scout frame period, s (default: the mission's)")
    ap.add_argument("--steps", type=int, default=None,
                    help="scout route steps (default: the mission's)")
    ap.add_argument("--gps", nargs="+", default=["mission"],
                    choices=["mission", "standard", "sbas", "rtk", "gcps"],
                    help="receivers each field's model route is flown with (mission: the "
                    f"mission's own gps: and sim.gps; gcps: that and {GCPS} markers)")
    ap.add_argument("--rtk", action="store_true", help="short for --gps mission rtk")
    ap.add_argument("--planting", type=parse_planting, default=None, metavar="RxP",
                    help="row spacing x plant spacing, m (e.g. 2.5x0.7; default the mission's)")
    ap.add_argument("--record", metavar="DIR",
                    help="keep each model flight's frames here for replay_perception.py")
    ap.add_argument("--workers", type=int, default=1, help="fields flown in parallel")
    ap.add_argument("--json", help="write the per-field figures here")
    args = ap.parse_args()
    kinds = list(dict.fromkeys(args.gps + (["rtk"] if args.rtk else [])))

    base = load_mission(args.mission)
    period = args.period or base.scout.camera.period_s
    detector = OnnxDetector(args.detector)
    if args.record:
        Path(args.record).mkdir(parents=True, exist_ok=True)
    planting = args.planting or (base.field.row_spacing_m, base.field.plant_spacing_m)
    print(f"{args.fields} held-out fields ({Path(args.mission).name}, sim.seed "
          f"{args.first_seed}..), {args.steps or base.scout.steps} scout steps, frame period "
          f"{period:g} s, planting {planting[0]:g} x {planting[1]:g} m, detector "
          f"{Path(args.detector).name} {detector.input_size[0]}x{detector.input_size[1]}")
    t0 = time.time()
    jobs = [(args.first_seed + i, args.detector, period, args.steps, kinds, args.record,
             args.mission, args.planting) for i in range(args.fields)]
    rows = []
    with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
        for row in pool.imap(_field_job, jobs):
            rows.append(row)
            o = row["oracle"]
            line = ", ".join(
                f"{k}: recall {row[k]['score']['recall']} precision "
                f"{row[k]['score']['precision']} offset {row[k]['score']['offset_m']} m "
                f"(pose {math.hypot(*row[k]['mean_pose_error_en_m']):.2f} m) shape "
                f"{row[k]['score']['shape']['recall']}/{row[k]['score']['shape']['precision']}"
                for k in kinds)
            print(f"seed {row['seed']}: {row['true_positives']} positives, "
                  f"{row[kinds[0]]['frames']} frames; oracle recall {o['recall']}; {line}"
                  f"  [{time.time() - t0:.0f} s]", flush=True)
    ms = np.concatenate([np.asarray(r[kinds[0]]["detect_ms"]) for r in rows])
    o_rec = sum(r["oracle"]["matched"] for r in rows) / sum(r["true_positives"] for r in rows)
    print()
    print(f"pooled over {args.fields} fields ({sum(r['true_positives'] for r in rows)} "
          f"positives; oracle recall {o_rec:.3f}):")
    for kind in kinds:
        report_map(rows, kind)
    print(f"detector: {np.median(ms):.1f} ms per frame median (wall, this process), "
          f"{len(ms)} frames, one per {period:g} s of flight")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


def parse_planting(text: str) -> tuple[float, float]:
    """``2.5x0.7`` -> (row spacing, plant spacing), metres."""
    try:
        row, plant = (float(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give ROWxPLANT metres, e.g. 2.5x0.7"
                                         ) from None
    return row, plant


def _field_job(job: tuple) -> dict:
    return field_figures(*job)


if __name__ == "__main__":
    main()

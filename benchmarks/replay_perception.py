"""The scout's detection map rebuilt from recorded flights, without re-flying: where it misses.

Run: ``python benchmarks/replay_perception.py DIR [--kind model] [--match 2.0] [--online]
[--whole-only]``

``DIR`` holds ``bench_perception.py --record DIR``'s files, one per model flight
(``model-SEED.npz`` under the mission's GPS, ``rtk-SEED.npz`` under an RTK-grade one):
each frame's boxes as the detector gave them, the estimated pose the flight merged
them from, the true pose, the time, and the field's truth. Every frame goes through
``FrameMapper.merge`` as in flight, so a change to the map (``detection_map.py``,
``scout_perception.py``) is scored in seconds per field instead of minutes.

Printed per field and pooled: recall, precision and duplicates of the positives (the
bench's scoring), the map's error, the map against itself, the flight's average pose
error (what no registration can remove) and each missed positive's cause:

- *never detected*: no positive box on it in any frame (centre within ``SEEN_M`` of the
  plant, georeferenced from the true pose);
- *cut boxes only*: positive boxes on it, but only boxes cut by the image edge;
- *mapped off*: a mapped positive is near (within ``OFF_M``) but beyond the tolerance
  (the map's offset);
- *not positive*: an entry is within the tolerance, voted healthy or unconfirmed
  (class confusion, or its views merged with a healthy neighbour's);
- *lost*: seen whole, yet nothing mapped near it.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from aqr_field.field.camera import Camera
from aqr_field.perception.detection_map import DetectionMap
from aqr_field.perception.detections import POSITIVE_CLASSES, Detections
from aqr_field.perception.georef import georeference
from aqr_field.perception.scoring import match_radius, score_map, score_positions
from aqr_field.perception.scout_perception import (
    BOX_CENTRE_UP_M,
    CUT_VISIBLE_FRAC,
    EDGE_PX,
    FrameMapper,
)
from aqr_field.vehicles.base import CameraPoseStamp

SEEN_M = 0.6  # a box centre from the true pose this near a plant is a view of it
OFF_M = 4.0
CAUSES = ("never detected", "cut boxes only", "mapped off", "not positive", "lost")


def frames(rec) -> list[tuple[Detections, CameraPoseStamp, CameraPoseStamp, float]]:
    """The recorded merges: (boxes, estimated pose, true pose, time)."""
    out = []
    for i, t in enumerate(rec["time_s"]):
        k = rec["frame"] == i
        dets = Detections(rec["xyxy"][k], rec["confidence"][k], rec["class_id"][k])
        out.append((dets, CameraPoseStamp(*rec["pose"][i]), CameraPoseStamp(*rec["true_pose"][i]),
                    float(t)))
    return out


def replay(rec, refine: bool = True, cut: bool = True) -> DetectionMap:
    """The map the flight would have built with the code as it is now (without the final
    refine, or leaving cut boxes out, as asked)."""
    sigma, bias_sigma, tau = rec["gps"]
    detections = DetectionMap(bias_sigma_m=float(bias_sigma), bias_tau_s=float(tau),
                              plant_spacing_m=_spacing(rec))
    mapper = FrameMapper(None, Camera(*rec["camera"]), detections,
                         cut_visible_frac=CUT_VISIBLE_FRAC if cut else math.inf)
    for dets, pose, _, t in frames(rec):
        mapper.merge(dets, pose, t)
    if refine:
        mapper.finish()
    return detections


def views(rec, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per true positive: seen whole in a positive box; seen only in cut ones."""
    cam = Camera(*rec["camera"])
    tree = cKDTree(truth)
    whole = np.zeros(len(truth), bool)
    cut = np.zeros(len(truth), bool)
    for dets, _, true_pose, _ in frames(rec):
        dets = dets[np.isin(dets.class_id, POSITIVE_CLASSES)]
        if len(dets) == 0:
            continue
        x = dets.xyxy
        inner = ((x[:, 0] > EDGE_PX) & (x[:, 1] > EDGE_PX) & (x[:, 2] < cam.width_px - EDGE_PX)
                 & (x[:, 3] < cam.height_px - EDGE_PX))
        g = georeference(cam, true_pose, dets.centres,
                         plane_up_m=np.asarray(BOX_CENTRE_UP_M)[dets.class_id])
        for k in np.flatnonzero(g.valid):
            # a cut box's centre is its visible part's: allow it a plant spacing
            d, j = tree.query([g.east[k], g.north[k]])
            if inner[k] and d <= SEEN_M:
                whole[j] = True
            elif not inner[k] and d <= 1.0:
                cut[j] = True
    return whole, cut & ~whole


def _spacing(rec: dict) -> float:
    """The recorded field's plant spacing (records before it was kept: 1.5 m)."""
    return float(rec["planting"][1]) if "planting" in rec else 1.5


def field(path: Path, match_m: float | None, refine: bool, cut: bool) -> dict:
    rec = dict(np.load(path))
    truth = rec["plant_en"][rec["plant_positive"]]
    detections = replay(rec, refine, cut)
    mapped = detections.positions(True)
    match_m = match_radius(_spacing(rec)) if match_m is None else match_m
    score = score_positions(mapped, truth, match_m)
    honest = score_map(mapped, truth, match_m)
    whole, cut_only = views(rec, truth)
    near_pos = (cKDTree(mapped).query(truth)[0] if len(mapped)
                else np.full(len(truth), np.inf))
    everything = detections.positions(False)
    near_any = (cKDTree(everything).query(truth)[0] if len(everything)
                else np.full(len(truth), np.inf))
    causes = dict.fromkeys(CAUSES, 0)
    for i in np.flatnonzero(near_pos > match_m):
        if not whole[i]:
            causes["cut boxes only" if cut_only[i] else "never detected"] += 1
        elif near_pos[i] <= OFF_M:
            causes["mapped off"] += 1
        elif near_any[i] <= match_m:
            causes["not positive"] += 1
        else:
            causes["lost"] += 1
    bias = (rec["pose"][:, :2] - rec["true_pose"][:, :2]).mean(axis=0)
    return {"seed": path.stem, "score": score, "causes": causes, "truth": len(truth),
            "offset_m": honest["offset_m"], "shape": honest["shape"],
            "mean_pose_error_m": float(np.hypot(*bias)),
            "span_s": float(rec["time_s"][-1] - rec["time_s"][0]) if len(rec["time_s"]) else 0.0,
            "anchor_sigma_m": detections.anchor_sigma_m}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path)
    ap.add_argument("--kind", default="model", help="model (mission GPS) or rtk")
    ap.add_argument("--match", type=float, default=None,
                    help="scoring radius, m (default min(1 m, plant spacing / 2))")
    ap.add_argument("--online", action="store_true",
                    help="the map as merged in flight, without the final refine")
    ap.add_argument("--whole-only", action="store_true",
                    help="leave boxes cut by the image edge out (the map before they were used)")
    args = ap.parse_args()
    paths = sorted(args.dir.glob(f"{args.kind}-*.npz"))
    if not paths:
        raise SystemExit(f"replay_perception: no {args.kind}-*.npz in {args.dir}")
    rows = []
    for path in paths:
        r = field(path, args.match, not args.online, not args.whole_only)
        rows.append(r)
        s = r["score"]
        print(f"{r['seed']}: recall {s.recall:.3f} precision {s.precision:.3f} dup "
              f"{s.duplicates} error median {np.median(s.errors_m):.2f} m; offset "
              f"{r['offset_m']} m, shape {r['shape']['recall']} / {r['shape']['precision']}; "
              f"flight's mean pose error {r['mean_pose_error_m']:.2f} m; misses "
              + ", ".join(f"{k} {v}" for k, v in r["causes"].items() if v), flush=True)
    truth = sum(r["truth"] for r in rows)
    found = sum(r["score"].matched for r in rows)
    det = sum(r["score"].detected for r in rows)
    dup = sum(r["score"].duplicates for r in rows)
    err = np.concatenate([r["score"].errors_m for r in rows])
    s_found = sum(r["shape"]["matched"] for r in rows)
    print(f"\npooled over {len(rows)} fields ({truth} positives): recall {found / truth:.3f}, "
          f"precision {found / max(det, 1):.3f} (one to one), duplicates {dup} of {det}; map "
          f"error median {np.median(err):.2f} m, p95 {np.percentile(err, 95):.2f} m; shape "
          f"recall {s_found / truth:.3f}, precision {s_found / max(det, 1):.3f}")
    mpe = np.array([r["mean_pose_error_m"] for r in rows])
    off = np.array([r["offset_m"] if r["offset_m"] is not None else np.nan for r in rows])
    print(f"flight's mean pose error (estimated - true, averaged over its frames): median "
          f"{np.median(mpe):.2f} m, max {mpe.max():.2f} m; map offset median "
          f"{np.nanmedian(off):.2f} m, offset / pose error median "
          f"{np.nanmedian(off / np.maximum(mpe, 1e-3)):.2f}x")
    print("misses: " + ", ".join(f"{k} {sum(r['causes'][k] for r in rows)}" for k in CAUSES))


if __name__ == "__main__":
    main()

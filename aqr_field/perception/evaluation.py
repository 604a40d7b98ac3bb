"""Detector scores by the COCO protocol (pycocotools): mAP@0.5, mAP@0.5:0.95, P and R.

pycocotools does the matching and the 101-point interpolated AP, as every COCO-style
report does; this module only builds its inputs from frames and reads its arrays:
AP per class and the mean over classes with ground truth, and precision and recall at
an operating threshold from its matches at IoU 0.5 (boxes scored at or above the
threshold, all areas, up to 100 boxes per frame and class).
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from aqr_field.perception.detections import CLASS_NAMES, POSITIVE_CLASSES, Detections

__all__ = ["FrameTruth", "coco_scores"]


@dataclass(frozen=True)
class FrameTruth:
    """One frame's labelled boxes: ``xyxy`` (n, 4) source pixels, ``class_id`` (n,) ints."""

    width: int
    height: int
    xyxy: np.ndarray
    class_id: np.ndarray


def _xywh(xyxy: np.ndarray) -> list[list[float]]:
    xyxy = np.asarray(xyxy, dtype=float).reshape(-1, 4)
    return np.column_stack([xyxy[:, :2], xyxy[:, 2:] - xyxy[:, :2]]).tolist()


def _coco_gt(frames: Sequence[FrameTruth], names: Sequence[str]) -> COCO:
    images, annotations = [], []
    for i, frame in enumerate(frames):
        images.append({"id": i, "width": int(frame.width), "height": int(frame.height)})
        for box, cls in zip(_xywh(frame.xyxy), np.asarray(frame.class_id), strict=True):
            annotations.append({"id": len(annotations) + 1, "image_id": i,
                                "category_id": int(cls) + 1, "bbox": box,
                                "area": box[2] * box[3], "iscrowd": 0})
    coco = COCO()
    coco.dataset = {"images": images, "annotations": annotations,
                    "categories": [{"id": k + 1, "name": n} for k, n in enumerate(names)]}
    with contextlib.redirect_stdout(io.StringIO()):
        coco.createIndex()
    return coco


def _evaluate(gt: COCO, detections: Sequence[Detections], min_score: float) -> COCOeval | None:
    results = []
    for i, det in enumerate(detections):
        keep = np.asarray(det.confidence) >= min_score
        for box, score, cls in zip(_xywh(det.xyxy[keep]), det.confidence[keep],
                                   det.class_id[keep], strict=True):
            results.append({"image_id": i, "category_id": int(cls) + 1, "bbox": box,
                            "score": float(score)})
    if not results:
        return None
    with contextlib.redirect_stdout(io.StringIO()):  # pycocotools prints its progress
        dt = gt.loadRes(results)
        ev = COCOeval(gt, dt, "bbox")
        ev.evaluate()
        ev.accumulate()
    return ev


def coco_scores(
    frames: Sequence[FrameTruth], detections: Sequence[Detections], conf: float,
    names: Sequence[str] = CLASS_NAMES,
) -> dict:
    """COCO scores of ``detections`` (one per frame, scored down to a low threshold).

    Returns a dict: ``classes`` {name: {ap50, ap50_95, precision, recall, labels,
    detections}}, ``overall`` and ``positives`` (diseased and dead) with the same keys (AP
    averaged over the classes with labels, P and R pooled over the classes), ``conf`` and
    ``frames``. AP of a class without labels is None.
    """
    if len(frames) != len(detections):
        raise ValueError(f"{len(frames)} frames but {len(detections)} detection sets")
    gt = _coco_gt(frames, names)
    labels = np.bincount(np.concatenate([np.asarray(f.class_id, int) for f in frames] or [[]])
                         .astype(int), minlength=len(names))
    ev = _evaluate(gt, detections, 0.0)
    ap50 = np.full(len(names), np.nan)
    ap = np.full(len(names), np.nan)
    if ev is not None:
        precision = ev.eval["precision"][:, :, :, 0, -1]  # (iou, recall, class): all areas, 100
        for k in range(len(names)):
            if labels[k] == 0:
                continue
            at50, every = precision[0, :, k], precision[:, :, k]
            ap50[k] = at50[at50 > -1].mean() if (at50 > -1).any() else 0.0
            ap[k] = every[every > -1].mean() if (every > -1).any() else 0.0
    ap50 = np.where((labels > 0) & np.isnan(ap50), 0.0, ap50)
    ap = np.where((labels > 0) & np.isnan(ap), 0.0, ap)

    tp, fp = np.zeros(len(names), int), np.zeros(len(names), int)
    operating = _evaluate(gt, detections, conf)
    if operating is not None:
        all_areas, max_det = operating.params.areaRng[0], operating.params.maxDets[-1]
        for e in operating.evalImgs:
            if e is None or e["aRng"] != all_areas or e["maxDet"] != max_det:
                continue
            k = int(e["category_id"]) - 1
            matched, ignored = e["dtMatches"][0] > 0, e["dtIgnore"][0].astype(bool)
            tp[k] += int((matched & ~ignored).sum())
            fp[k] += int((~matched & ~ignored).sum())

    def row(ap50_k, ap_k, tp_k, fp_k, n_k):
        return {
            "ap50": None if np.isnan(ap50_k) else float(ap50_k),
            "ap50_95": None if np.isnan(ap_k) else float(ap_k),
            "precision": float(tp_k / (tp_k + fp_k)) if tp_k + fp_k else None,
            "recall": float(tp_k / n_k) if n_k else None,
            "labels": int(n_k),
            "detections": int(tp_k + fp_k),
        }

    def pooled(members: np.ndarray) -> dict:
        has = members & (labels > 0)
        return row(ap50[has].mean() if has.any() else np.nan,
                   ap[has].mean() if has.any() else np.nan,
                   tp[members].sum(), fp[members].sum(), labels[members].sum())

    every = np.ones(len(names), bool)
    return {
        "conf": float(conf),
        "frames": len(frames),
        "classes": {n: row(ap50[k], ap[k], tp[k], fp[k], labels[k]) for k, n in enumerate(names)},
        "overall": pooled(every),
        "positives": pooled(np.isin(np.arange(len(names)), POSITIVE_CLASSES)),
    }

"""Sliced detection over a frame larger than the model's input, after SAHI.

F. C. Akyon, S. O. Altinuc, A. Temizel, *Slicing Aided Hyper Inference and Fine-tuning
for Small Object Detection*, ICIP 2022 (the ``sahi`` package): the frame is cut into
overlapping windows (:func:`slice_windows`, SAHI's ``get_slice_bboxes``: a fixed step of
``size - int(overlap * size)``, the last window of a row or column pulled back to end on
the frame's edge), the detector runs on each window (and, if asked, once on the whole
frame: SAHI's ``perform_standard_pred``), and the boxes are merged by greedy non-maximum *merging*
(:func:`greedy_nmm`, SAHI's default ``GREEDYNMM`` with ``IOS`` 0.5, class-wise): a plant
cut by a window's edge shows as a part box that lies inside its whole box from the
neighbouring window, so intersection over the *smaller* box matches them and the union
keeps the whole plant once. The same windows tile a large labelled photo
(``aqr_field.dataset.tiling``).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from aqr_field.perception.detections import Detections

__all__ = ["slice_windows", "greedy_nmm", "detect_sliced", "SlicedDetector"]

MATCH_THRESHOLD = 0.5  # SAHI's postprocess_match_threshold


class FrameDetector(Protocol):
    """What :func:`detect_sliced` needs: ``OnnxDetector`` is one."""

    def detect(self, image_bgr: np.ndarray) -> Detections: ...


def slice_windows(
    width: int, height: int, tile: tuple[int, int], overlap: float
) -> list[tuple[int, int, int, int]]:
    """Windows ``(x0, y0, x1, y1)`` (pixels, end exclusive) covering a ``width x height`` frame.

    Row by row, ``tile = (w, h)`` each, stepping ``w - int(overlap * w)`` across and
    ``h - int(overlap * h)`` down; a window that would pass the frame's edge is moved back
    to end on it (so every window is full size unless the frame is smaller than the
    tile, then it is the frame). ``overlap`` in [0, 1).
    """
    tile_w, tile_h = int(tile[0]), int(tile[1])
    if tile_w < 1 or tile_h < 1:
        raise ValueError(f"tile {tile}: both sides must be at least 1 px")
    if not 0.0 <= overlap < 1.0:
        raise ValueError(f"overlap {overlap}: must be in [0, 1)")
    step_x, step_y = tile_w - int(overlap * tile_w), tile_h - int(overlap * tile_h)
    windows = []
    y0 = 0
    while True:
        y1 = min(y0 + tile_h, height)
        top = max(0, y1 - tile_h)
        x0 = 0
        while True:
            x1 = min(x0 + tile_w, width)
            windows.append((max(0, x1 - tile_w), top, x1, y1))
            if x1 >= width:
                break
            x0 += step_x
        if y1 >= height:
            break
        y0 += step_y
    return windows


def _intersection_over_smaller(box: np.ndarray, others: np.ndarray) -> np.ndarray:
    lt = np.maximum(box[:2], others[:, :2])
    rb = np.minimum(box[2:], others[:, 2:])
    inter = np.prod((rb - lt).clip(min=0), axis=1)
    area = np.prod(box[2:] - box[:2])
    areas = np.prod(others[:, 2:] - others[:, :2], axis=1)
    smaller = np.minimum(area, areas)
    return np.divide(inter, smaller, out=np.zeros_like(inter), where=smaller > 0)


def greedy_nmm(dets: Detections, threshold: float = MATCH_THRESHOLD) -> Detections:
    """Greedy non-maximum merging, class-wise, intersection over the smaller box.

    Best score first, each kept box absorbs the remaining boxes of its class that overlap
    it by more than ``threshold`` of the smaller one's area: the kept box becomes their
    union, its score the best of them (it is the first). The union is matched again until
    nothing more joins: a plant on a corner of four windows shows as parts that overlap
    the whole box well but each other little (SAHI merges pair by pair against the first
    box and can leave such a part apart). Returns best score first.
    """
    if len(dets) == 0:
        return dets
    order = np.argsort(-dets.confidence, kind="stable")
    xyxy = dets.xyxy[order].astype(np.float64)
    scores, classes = dets.confidence[order], dets.class_id[order]
    alive = np.ones(len(order), dtype=bool)
    boxes, kept = [], []
    for i in range(len(order)):
        if not alive[i]:
            continue
        alive[i] = False
        union = xyxy[i].copy()
        while True:  # the union grows: a part it now covers joins (a seam cut twice)
            rest = np.flatnonzero(alive & (classes == classes[i]))
            match = rest[_intersection_over_smaller(union, xyxy[rest]) > threshold]
            if match.size == 0:
                break
            alive[match] = False
            union = np.concatenate([np.minimum(union[:2], xyxy[match, :2].min(axis=0)),
                                    np.maximum(union[2:], xyxy[match, 2:].max(axis=0))])
        boxes.append(union)
        kept.append(i)
    return Detections(np.array(boxes), scores[kept], classes[kept])


def detect_sliced(
    detector: FrameDetector, image_bgr: np.ndarray, tile: tuple[int, int], overlap: float = 0.2,
    *, full_frame: bool = False, threshold: float = MATCH_THRESHOLD,
) -> Detections:
    """The detector's boxes over every window of the frame (and the whole frame), merged.

    Boxes are in the frame's own pixels. ``full_frame`` adds the whole frame's pass, as
    SAHI does by default; off here, measured (``benchmarks/bench_sliced_detection.py``):
    on 1280 x 720 frames the shrunken whole frame's boxes are loose, and merged by union
    they spoil the windows' good ones (mAP@0.5 0.35x the one-pass baseline with it, 1.59x
    without).
    """
    height, width = image_bgr.shape[:2]
    parts = []
    for x0, y0, x1, y1 in slice_windows(width, height, tile, overlap):
        found = detector.detect(np.ascontiguousarray(image_bgr[y0:y1, x0:x1]))
        if len(found):
            parts.append(Detections(found.xyxy + [x0, y0, x0, y0], found.confidence,
                                    found.class_id))
    if full_frame:
        parts.append(detector.detect(image_bgr))
    parts = [p for p in parts if len(p)]
    if not parts:
        return Detections.empty()
    merged = Detections(np.concatenate([p.xyxy for p in parts]),
                        np.concatenate([p.confidence for p in parts]),
                        np.concatenate([p.class_id for p in parts]).astype(int))
    return greedy_nmm(merged, threshold)


class SlicedDetector:
    """A detector that runs sliced (:func:`detect_sliced`) where it stands for a plain one."""

    def __init__(self, detector: FrameDetector, tile: tuple[int, int], overlap: float = 0.2):
        slice_windows(tile[0], tile[1], tile, overlap)  # refuses a bad tile or overlap now
        self.detector, self.tile, self.overlap = detector, tile, overlap

    def detect(self, image_bgr: np.ndarray) -> Detections:
        return detect_sliced(self.detector, image_bgr, self.tile, self.overlap)

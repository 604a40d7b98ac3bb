"""Plant-level scoring of a detection map against the truth (SPEC "Real inputs": map score).

The capture drone is sent to a mapped plant, so a mapped positive counts only if it
stands for one true positive, closer than the next plant:

- positives are paired one to one (a minimum-distance assignment,
  ``scipy.optimize.linear_sum_assignment``) within ``match_m`` = ``min(1.0 m, plant
  spacing / 2)`` (``match_radius``); recall = pairs / true positives, precision = pairs /
  mapped positives, so a plant mapped twice is one hit and one false positive
  (``duplicates`` counts those unpaired positives that lie within ``match_m`` of a true
  positive);
- the map's *offset*: the common vector by which the whole map sits off (the median of
  the pairs' vectors once the map is registered to the truth by the offset that pairs
  the most positives, ``map_offset``): the anchoring's error, which no map from a biased
  GPS can avoid;
- the *shape* score: the same score with that offset removed, the map against itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

__all__ = ["MATCH_M", "MapScore", "map_offset", "match_radius", "score_map", "score_positions"]

MATCH_M = 1.0  # the widest match radius: beyond it the capture drone frames another plant
OFFSET_SEARCH_M = 4.0  # candidate offsets up to this far (the flight-mean GPS bias: ~2 m p99)
OFFSET_CANDIDATES = 4000  # at most this many candidate offsets tried (evenly subsampled)


def match_radius(plant_spacing_m: float) -> float:
    """The one-to-one match radius: half the plant spacing, at most ``MATCH_M``."""
    return min(MATCH_M, float(plant_spacing_m) / 2.0)


@dataclass(frozen=True)
class MapScore:
    matched: int  # one-to-one pairs within ``match_m``
    truth: int  # true positive plants
    detected: int  # mapped positives
    duplicates: int  # unpaired mapped positives within ``match_m`` of a true positive
    errors_m: np.ndarray  # the pairs' position errors
    match_m: float

    @property
    def recall(self) -> float:
        return self.matched / self.truth if self.truth else float("nan")

    @property
    def precision(self) -> float:
        return self.matched / self.detected if self.detected else float("nan")

    def as_dict(self) -> dict:
        err = self.errors_m
        return {
            "match_m": self.match_m,
            "recall": round(self.recall, 4) if self.truth else None,
            "precision": round(self.precision, 4) if self.detected else None,
            "matched": self.matched,
            "duplicates": self.duplicates,
            "detected_positives": self.detected,
            "true_positives": self.truth,
            "error_median_m": round(float(np.median(err)), 3) if err.size else None,
            "error_p95_m": round(float(np.percentile(err, 95)), 3) if err.size else None,
        }


def _pairs(det: np.ndarray, tru: np.ndarray, match_m: float):
    d = cdist(det, tru)
    near = d <= match_m
    rows, cols = linear_sum_assignment(np.where(near, d, 1e6))
    keep = near[rows, cols]
    return d, near, rows[keep], cols[keep]


def score_positions(
    detected_en: np.ndarray, truth_en: np.ndarray, match_m: float = MATCH_M
) -> MapScore:
    """Score (n, 2) mapped positives against (m, 2) true positives, ENU metres, one to one."""
    det = np.asarray(detected_en, dtype=float).reshape(-1, 2)
    tru = np.asarray(truth_en, dtype=float).reshape(-1, 2)
    if len(det) == 0 or len(tru) == 0:
        return MapScore(0, len(tru), len(det), 0, np.zeros(0), match_m)
    d, near, rows, cols = _pairs(det, tru, match_m)
    unpaired = np.ones(len(det), bool)
    unpaired[rows] = False
    return MapScore(
        matched=len(rows), truth=len(tru), detected=len(det),
        duplicates=int((unpaired & near.any(axis=1)).sum()),
        errors_m=d[rows, cols], match_m=match_m,
    )


def map_offset(detected_en: np.ndarray, truth_en: np.ndarray, match_m: float = MATCH_M
               ) -> np.ndarray:
    """The map's common (east, north) offset against the truth, metres (NaN if no pairs).

    Every mapped-true pair within ``OFFSET_SEARCH_M`` proposes an offset; the one under
    which the most mapped positives have a true one within ``match_m`` wins (the plants
    repeat on a lattice, so the nearest pair's vector is no guide), and the median of the
    one-to-one pairs' vectors under it is the offset.
    """
    det = np.asarray(detected_en, dtype=float).reshape(-1, 2)
    tru = np.asarray(truth_en, dtype=float).reshape(-1, 2)
    if len(det) == 0 or len(tru) == 0:
        return np.full(2, np.nan)
    tree = cKDTree(tru)
    cand = np.concatenate([det[i] - tru[js] for i, js in
                           enumerate(tree.query_ball_point(det, OFFSET_SEARCH_M)) if js]
                          or [np.zeros((1, 2))])
    cand = np.vstack([np.zeros((1, 2)), cand[:: max(1, len(cand) // OFFSET_CANDIDATES)]])
    dist = tree.query((det[None, :, :] - cand[:, None, :]).reshape(-1, 2),
                      distance_upper_bound=match_m)[0].reshape(len(cand), len(det))
    offset = cand[int(np.argmax((dist <= match_m).sum(axis=1)))]
    for _ in range(3):
        _, _, rows, cols = _pairs(det - offset, tru, match_m)
        if not len(rows):
            return np.full(2, np.nan)
        offset = np.median(det[rows] - tru[cols], axis=0)
    return offset


def score_map(detected_en: np.ndarray, truth_en: np.ndarray, match_m: float = MATCH_M) -> dict:
    """The honest score as one dict: the absolute score's keys, ``offset_m`` and its
    ``offset_east_m`` / ``offset_north_m``, and ``shape`` (the score with the offset
    removed)."""
    out = score_positions(detected_en, truth_en, match_m).as_dict()
    offset = map_offset(detected_en, truth_en, match_m)
    ok = bool(np.isfinite(offset).all())
    out["offset_m"] = round(float(np.hypot(*offset)), 3) if ok else None
    out["offset_east_m"] = round(float(offset[0]), 3) if ok else None
    out["offset_north_m"] = round(float(offset[1]), 3) if ok else None
    shifted = np.asarray(detected_en, float).reshape(-1, 2) - (offset if ok else 0.0)
    out["shape"] = score_positions(shifted, truth_en, match_m).as_dict()
    return out

"""Plant-level scoring of a detection map against the truth: recall, precision, position error.

A map from a GPS-positioned camera is off by the GPS error (the mission's noise, about
2 m with a u-blox M8's bias), and a plant seen again minutes later may be mapped twice,
the bias having moved. So, with a tolerance ``match_m``:

- recall: the share of true positive plants with a mapped positive within ``match_m``;
- precision: the share of mapped positives with a true positive within ``match_m``;
- duplicates: mapped positives beyond a one-to-one pairing (a minimum-distance
  assignment, ``scipy.optimize.linear_sum_assignment``) that still lie near a true
  positive: the same plant mapped again;
- position error: the distances of the one-to-one pairs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

__all__ = ["MATCH_M", "MapScore", "score_positions"]

MATCH_M = 2.0  # the mission GPS's horizontal error (SPEC: ~2.5 m CEP), not the plant spacing


@dataclass(frozen=True)
class MapScore:
    found: int  # true positives with a mapped positive near
    truth: int  # true positive plants
    supported: int  # mapped positives with a true positive near
    detected: int  # mapped positives
    errors_m: np.ndarray  # one-to-one pairs' position errors
    match_m: float

    @property
    def recall(self) -> float:
        return self.found / self.truth if self.truth else float("nan")

    @property
    def precision(self) -> float:
        return self.supported / self.detected if self.detected else float("nan")

    @property
    def duplicates(self) -> int:
        return self.supported - int(self.errors_m.size)

    def as_dict(self) -> dict:
        err = self.errors_m
        return {
            "match_m": self.match_m,
            "recall": round(self.recall, 4) if self.truth else None,
            "precision": round(self.precision, 4) if self.detected else None,
            "matched": int(err.size),
            "duplicates": self.duplicates,
            "detected_positives": self.detected,
            "true_positives": self.truth,
            "error_median_m": round(float(np.median(err)), 3) if err.size else None,
            "error_p95_m": round(float(np.percentile(err, 95)), 3) if err.size else None,
        }


def score_positions(
    detected_en: np.ndarray, truth_en: np.ndarray, match_m: float = MATCH_M
) -> MapScore:
    """Score (n, 2) mapped positives against (m, 2) true positives, ENU metres."""
    det = np.asarray(detected_en, dtype=float).reshape(-1, 2)
    tru = np.asarray(truth_en, dtype=float).reshape(-1, 2)
    if len(det) == 0 or len(tru) == 0:
        return MapScore(0, len(tru), 0, len(det), np.zeros(0), match_m)
    d = cdist(det, tru)
    near = d <= match_m
    rows, cols = linear_sum_assignment(np.where(near, d, 1e6))
    paired = near[rows, cols]
    return MapScore(
        found=int(near.any(axis=0).sum()),
        truth=len(tru),
        supported=int(near.any(axis=1).sum()),
        detected=len(det),
        errors_m=d[rows, cols][paired],
        match_m=match_m,
    )

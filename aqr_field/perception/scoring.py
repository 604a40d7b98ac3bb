"""Plant-level scoring of a detection map against the truth: recall, precision, position error.

A mapped positive matches at most one true positive plant and the other way round
(a minimum-distance assignment, ``scipy.optimize.linear_sum_assignment``) when the
two are within ``match_m``; half the 1.5 m plant spacing, so a match is that plant and
not its neighbour. Recall is matched true positives over all true positives, precision
matched mapped positives over all mapped positives.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

__all__ = ["MATCH_M", "MapScore", "score_positions"]

MATCH_M = 0.75


@dataclass(frozen=True)
class MapScore:
    true_positives: int  # matched pairs
    detected: int  # mapped positives
    truth: int  # true positive plants
    errors_m: np.ndarray  # position error of each matched pair

    @property
    def recall(self) -> float:
        return self.true_positives / self.truth if self.truth else float("nan")

    @property
    def precision(self) -> float:
        return self.true_positives / self.detected if self.detected else float("nan")

    def as_dict(self) -> dict:
        err = self.errors_m
        return {
            "recall": round(self.recall, 4) if self.truth else None,
            "precision": round(self.precision, 4) if self.detected else None,
            "matched": self.true_positives,
            "detected_positives": self.detected,
            "true_positives": self.truth,
            "error_median_m": round(float(np.median(err)), 3) if err.size else None,
            "error_p95_m": round(float(np.percentile(err, 95)), 3) if err.size else None,
        }


def score_positions(
    detected_en: np.ndarray, truth_en: np.ndarray, match_m: float = MATCH_M
) -> MapScore:
    """Match (n, 2) mapped positives to (m, 2) true positives, ENU metres."""
    det = np.asarray(detected_en, dtype=float).reshape(-1, 2)
    tru = np.asarray(truth_en, dtype=float).reshape(-1, 2)
    if len(det) == 0 or len(tru) == 0:
        return MapScore(0, len(det), len(tru), np.zeros(0))
    d = cdist(det, tru)
    cost = np.where(d <= match_m, d, 1e6)
    rows, cols = linear_sum_assignment(cost)
    ok = d[rows, cols] <= match_m
    return MapScore(int(ok.sum()), len(det), len(tru), d[rows, cols][ok])

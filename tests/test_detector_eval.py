"""COCO scores (pycocotools) against a small case worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest

from aqr_field.perception.detections import Detections
from aqr_field.perception.evaluation import FrameTruth, coco_scores


def test_coco_scores_match_a_hand_computed_case():
    # two diseased plants in two frames; three detections, best first:
    #   0.9 exact hit on plant A (IoU 1), 0.8 on empty ground, 0.7 on plant B at IoU 0.62
    frames = [
        FrameTruth(100, 100, np.array([[10, 10, 20, 20]]), np.array([1])),
        FrameTruth(100, 100, np.array([[50, 50, 60, 60]]), np.array([1])),
    ]
    dets = [
        Detections(np.array([[10, 10, 20, 20], [70, 70, 80, 80]], float),
                   np.array([0.9, 0.8]), np.array([1, 1])),
        Detections(np.array([[50, 50, 60, 56.2]]), np.array([0.7]), np.array([1])),
    ]
    s = coco_scores(frames, dets, conf=0.75)
    # IoU 0.5..0.6 (3 thresholds): recall 1/2 at precision 1, then 2/2 at precision 2/3;
    # 101-point interpolation: 51 recall points at 1, 50 at 2/3
    ap_low = (51 * 1.0 + 50 * 2 / 3) / 101
    # IoU 0.65..0.95 (7 thresholds): B is missed, recall stops at 1/2: 51 points at 1
    ap_high = 51 / 101
    diseased = s["classes"]["diseased"]
    assert diseased["ap50"] == pytest.approx(ap_low, abs=1e-9)
    assert diseased["ap50_95"] == pytest.approx((3 * ap_low + 7 * ap_high) / 10, abs=1e-9)
    # at conf 0.75: A found, the 0.8 on bare ground false, B's 0.7 not reported
    assert diseased["precision"] == pytest.approx(0.5)
    assert diseased["recall"] == pytest.approx(0.5)
    assert s["classes"]["dead"]["ap50"] is None  # no labels of that class
    assert s["overall"]["ap50"] == pytest.approx(ap_low, abs=1e-9)
    assert s["overall"]["labels"] == 2
    assert s["positives"]["ap50"] == s["overall"]["ap50"]  # diseased is the only labelled class
    assert s["positives"]["precision"] == pytest.approx(0.5)


def test_a_detector_that_finds_nothing_scores_zero():
    frames = [FrameTruth(64, 64, np.array([[1, 1, 9, 9]]), np.array([2]))]
    s = coco_scores(frames, [Detections.empty()], conf=0.25)
    assert s["classes"]["dead"]["ap50"] == 0.0
    assert s["classes"]["dead"]["recall"] == 0.0
    assert s["classes"]["dead"]["precision"] is None

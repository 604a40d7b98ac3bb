"""Eq. 4 checked against hand-worked numbers, including the paper's own arithmetic."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from aqr_field.field.aqr import AQR_MAX, aqr_score, frame_aqr


def _box(cx, cy, w, h, positive=True):
    return SimpleNamespace(cx=cx, cy=cy, w=w, h=h, positive=positive)


def test_paper_arithmetic_d_c_023_coverage_0385_scores_254():
    # coverage fraction 0.385 of the reference area 0.04 -> the box covers 1.54 % of the image
    w, h = 0.14, 0.11  # 0.0154
    # d_c = 0.23: offset the centre along x by 0.23 * sqrt(0.5) (half the image diagonal)
    cx = 0.5 + 0.23 * math.sqrt(0.5)
    assert aqr_score(cx, 0.5, w, h) == pytest.approx(2.54, abs=1e-9)
    # the same offset split diagonally gives the same d_c and the same score
    off = 0.23 * 0.5
    assert aqr_score(0.5 - off, 0.5 + off, h, w) == pytest.approx(2.54, abs=1e-9)


@pytest.mark.parametrize(
    ("cx", "cy", "w", "h", "expected"),
    [
        (0.5, 0.5, 0.2, 0.2, 4.0),  # centred, exactly the reference area
        (0.5, 0.5, 1.0, 1.0, 4.0),  # full frame: coverage clamps at 1
        (0.5, 0.5, 0.1, 0.2, 3.0),  # half the reference area, centred: 1 + 1 + 1
        (0.0, 0.0, 0.0, 0.0, 1.0),  # degenerate box in the corner: the floor
        (1.0, 1.0, 0.01, 0.01, 1.0 + 2 * 0.0001 / 0.04),  # corner, d_c = 1
        (1.0, 0.5, 0.2, 0.2, 1.0 + 2.0 + 1.0 - 0.5 / math.sqrt(0.5)),  # right edge centre
    ],
)
def test_hand_worked_scores(cx, cy, w, h, expected):
    assert aqr_score(cx, cy, w, h) == pytest.approx(expected, abs=1e-12)


def test_scalar_returns_float_and_arrays_broadcast():
    assert isinstance(aqr_score(0.5, 0.5, 0.1, 0.1), float)
    cx = np.array([0.5, 0.0, 1.0])
    scores = aqr_score(cx, 0.5, 0.2, np.array([[0.2], [0.1]]))
    assert scores.shape == (2, 3)
    assert scores[0, 0] == pytest.approx(AQR_MAX)
    assert scores[1, 0] == pytest.approx(3.0)
    assert scores[0, 1] == pytest.approx(scores[0, 2])  # symmetric about the centre


def test_score_bounds_over_random_boxes():
    rng = np.random.default_rng(0)
    cx, cy, w, h = rng.uniform(0, 1, size=(4, 10_000))
    s = aqr_score(cx, cy, w, h)
    assert s.min() >= 1.0
    assert s.max() <= AQR_MAX
    # a bigger box never scores lower at the same centre, a further one never higher
    assert np.all(aqr_score(cx, cy, w, h * 1.5) >= s)
    assert np.all(aqr_score(0.5 + (cx - 0.5) * 1.2, 0.5 + (cy - 0.5) * 1.2, w, h) <= s + 1e-12)


def test_frame_aqr_takes_best_positive_and_ignores_healthy():
    healthy_perfect = _box(0.5, 0.5, 0.3, 0.3, positive=False)
    diseased_off = _box(0.8, 0.5, 0.1, 0.1, positive=True)
    diseased_better = _box(0.6, 0.5, 0.1, 0.1, positive=True)
    assert frame_aqr([healthy_perfect]) == 0.0
    assert frame_aqr([]) == 0.0
    got = frame_aqr([healthy_perfect, diseased_off, diseased_better])
    assert got == pytest.approx(1 + 2 * 0.25 + 1 - 0.1 / math.sqrt(0.5))
    assert got < AQR_MAX  # the healthy box's 4.0 is not taken


def test_frame_aqr_of_a_projected_nadir_frame():
    """A diseased plant straight below a nadir camera: centred, its area set by the height."""
    from aqr_field.field.camera import Camera, project_plants
    from aqr_field.vehicles.base import CameraPoseStamp

    field = SimpleNamespace(
        x_m=np.array([0.0, 2.0]),
        y_m=np.array([0.0, 0.0]),
        height_m=np.array([1.5, 1.8]),
        canopy_radius_m=np.array([0.55, 0.7]),
        stage=np.array([5, 2]),  # diseased below, a mature healthy plant 2 m east
    )
    boxes = project_plants(Camera(), CameraPoseStamp(0.0, 0.0, 5.5, 0.0, -90.0), field)
    f = 960 / math.tan(math.radians(30))
    side = f * 2 * 0.55 / (5.5 - 1.5)  # pixels
    expected = 1 + 2 * min(side * side / (1920 * 1080) / 0.04, 1) + 1
    assert frame_aqr(boxes) == pytest.approx(expected)
    assert len(boxes) == 2 and not boxes[1].positive


def test_unsaturated_variant_peaks_at_the_reference_area():
    from aqr_field.field.aqr import aqr_score, aqr_score_unsaturated

    # below A_ref (4 % of the image) it is Eq. 4; a centred A_ref box scores 4 in both
    for w in (0.05, 0.1, 0.15, 0.2):
        assert aqr_score_unsaturated(0.5, 0.5, w, w) == pytest.approx(aqr_score(0.5, 0.5, w, w))
    # a canopy filling 81 % of the frame: Eq. 4 still 4.0; the variant 1 + 2 sqrt(0.04/0.81) + 1
    assert aqr_score(0.5, 0.5, 0.9, 0.9) == 4.0
    assert aqr_score_unsaturated(0.5, 0.5, 0.9, 0.9) == pytest.approx(2 + 2 * (0.04 / 0.81) ** 0.5)

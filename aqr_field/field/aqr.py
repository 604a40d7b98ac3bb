"""Annotation Quality Reward (Eq. 4 of the paper): how well one box frames a plant for YOLO.

For one box in normalised image coordinates (``cx, cy, w, h`` in [0, 1])::

    area_frac = w * h                                  # share of the image the box covers
    coverage  = clamp(area_frac / 0.04, 0, 1)          # share of the reference area A_ref
    d_c       = |(cx, cy) - (0.5, 0.5)| / sqrt(0.5)    # centre offset, 0 centred .. 1 corner
    AQR       = 1 + 2 * coverage + (1 - d_c)           # Eq. 4, in [1, 4]

``A_ref = 0.04 * W * H`` is the paper's "well-framed plant" area, so ``coverage`` is the
paper's "coverage fraction": its own arithmetic (Sec. IV) solves a mean score of 2.54 with
``d_c = 0.23`` to ``coverage = (2.54 - 1 - (1 - 0.23)) / 2 = 0.385``, i.e. a box covering
``0.385 * 0.04 = 1.54 %`` of the image. A frame's AQR is its best positive box's, and 0
when no positive is in view (SPEC: that is how the paper's early mean of 1.21 is possible).

Eq. 4 saturates: every centred box of at least A_ref scores 4.0, so orbit frames at
1.2 m, where one canopy fills the frame, all tie at the top and curation has nothing to
rank. ``aqr_score_unsaturated`` is a documented variant (not the paper's, used only to
test whether saturation decides Table III): the coverage term peaks at A_ref and falls
as ``sqrt(A_ref / area)`` beyond it, ``fill = min(area / A_ref, sqrt(A_ref / area))``,
so a plant that overflows the frame scores less than one framed whole.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Protocol

import numpy as np

__all__ = ["AQR_MAX", "REFERENCE_AREA_FRAC", "aqr_score", "aqr_score_unsaturated", "frame_aqr"]

REFERENCE_AREA_FRAC = 0.04  # A_ref / (W * H): the area of a well-framed plant
AQR_MAX = 4.0  # a centred box covering at least A_ref
_HALF_DIAGONAL = np.sqrt(0.5)  # distance from the image centre to a corner, normalised


class ScoredBox(Protocol):
    """What ``frame_aqr`` reads from a box (``aqr_field.field.camera.Box`` is one)."""

    cx: float
    cy: float
    w: float
    h: float
    positive: bool


def aqr_score(cx, cy, w, h):
    """Eq. 4 for one box or for arrays of boxes.

    Parameters
    ----------
    cx, cy : float or array_like
        Box centre, normalised image coordinates in [0, 1] (x right, y down).
    w, h : float or array_like
        Box width and height, normalised to the image width and height, in [0, 1].

    Returns
    -------
    float or numpy.ndarray
        The score in [1, 4]: a float when every argument is a scalar, otherwise an array
        of the broadcast shape.
    """
    cx, cy, w, h = (np.asarray(a, dtype=float) for a in (cx, cy, w, h))
    coverage = np.clip(w * h / REFERENCE_AREA_FRAC, 0.0, 1.0)
    # d_c: a centre outside the image (which a clipped box cannot have) still scores >= 1
    d_c = np.minimum(np.hypot(cx - 0.5, cy - 0.5) / _HALF_DIAGONAL, 1.0)
    score = 1.0 + 2.0 * coverage + (1.0 - d_c)
    return float(score) if score.ndim == 0 else score


def aqr_score_unsaturated(cx, cy, w, h):
    """The non-saturating variant (module docstring): Eq. 4 with ``fill`` for coverage."""
    cx, cy, w, h = (np.asarray(a, dtype=float) for a in (cx, cy, w, h))
    ratio = np.maximum(w * h, 1e-12) / REFERENCE_AREA_FRAC
    fill = np.minimum(ratio, np.sqrt(1.0 / ratio))
    d_c = np.minimum(np.hypot(cx - 0.5, cy - 0.5) / _HALF_DIAGONAL, 1.0)
    score = 1.0 + 2.0 * fill + (1.0 - d_c)
    return float(score) if score.ndim == 0 else score


def frame_aqr(boxes: Iterable[ScoredBox]) -> float:
    """A frame's AQR: the best positive (diseased or dead) box's score, 0 when none is in view."""
    positives = [b for b in boxes if b.positive]
    if not positives:
        return 0.0
    scores = aqr_score(
        [b.cx for b in positives],
        [b.cy for b in positives],
        [b.w for b in positives],
        [b.h for b in positives],
    )
    return float(np.max(scores))

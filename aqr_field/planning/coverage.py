"""Which mapped positives the capture frames flown so far show: the planner's record of framing.

In flight the capture drone does not read its frames' labels (on a real field they are
made later, from the plant map), so it predicts them from the poses it flew: a mapped
positive counts as framed by a frame when the top centre of its canopy (the class's
nominal height, ``planning.framing.NOMINAL_SIZE_M``) projects inside the image, at least
``INSET`` of the image from every edge, no farther than ``MAX_DEPTH_M`` in front of the
lens. Nearer than that and inside the frame a plant is seen whole or nearly so; farther
off (the far plants a low orbit frame looks along the row at) it is too often hidden
behind nearer canopies to count. Occlusion is not modelled.

The planner uses it twice: a positive already framed is not worth a visit of its own
(a plant the map holds twice, its two positions a metre apart, is framed by the first
visit and not visited again), and a capture pose is worth the unframed positives it
frames (``shown``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from aqr_field.field.camera import Camera, project_points
from aqr_field.planning.framing import NOMINAL_SIZE_M

__all__ = ["INSET", "MAX_DEPTH_M", "FramePose", "FramingRecord", "shown"]

INSET = 0.05  # of the image's width and height: a top this near the edge may be cut off
MAX_DEPTH_M = 3.5  # a 4 m nadir frame sees canopy tops at 2-3 m; an orbit frame its plant at 1.2


@dataclass(frozen=True)
class FramePose:
    """A camera pose (ENU metres, compass yaw, gimbal pitch), as ``field.camera`` reads it."""

    east_m: float
    north_m: float
    up_m: float
    yaw_deg: float
    pitch_deg: float


def _tops(plants: Sequence) -> np.ndarray:
    """The top centres ``(n, 3)`` of mapped plants, each at its class's nominal height."""
    return np.array(
        [(p.east, p.north, NOMINAL_SIZE_M.get(p.class_id, NOMINAL_SIZE_M[1])[0]) for p in plants],
        dtype=float,
    ).reshape(-1, 3)


def _in_frame(camera: Camera, pose: FramePose, tops: np.ndarray) -> np.ndarray:
    px, depth = project_points(camera, pose, tops)
    with np.errstate(invalid="ignore"):
        u = px[:, 0] / camera.width_px
        v = px[:, 1] / camera.height_px
        return (
            (depth > 0) & (depth <= MAX_DEPTH_M)
            & (u >= INSET) & (u <= 1 - INSET) & (v >= INSET) & (v <= 1 - INSET)
        )


def shown(camera: Camera, pose: FramePose, plants: Sequence) -> list:
    """The plants of ``plants`` (mapped, ``east, north, class_id``) a frame at ``pose`` shows."""
    if not len(plants):
        return []
    mask = _in_frame(camera, pose, _tops(plants))
    return [p for p, m in zip(plants, mask, strict=True) if m]


class FramingRecord:
    """The poses of the frames taken so far and which mapped positives they show.

    A plant is judged at its current mapped position against every pose (positions move
    as the scout's views merge), cached per position, so a replan costs only the poses
    flown since the last one.
    """

    def __init__(self, camera: Camera):
        self.camera = camera
        self.poses: list[FramePose] = []
        self._checked: dict[tuple, tuple[int, bool]] = {}  # plant key -> (poses seen, framed)

    def add(self, pose: FramePose) -> None:
        self.poses.append(pose)

    def framed(self, plants: Sequence) -> np.ndarray:
        """For each mapped plant, whether a frame taken so far shows it."""
        out = np.zeros(len(plants), dtype=bool)
        todo: dict[int, list[int]] = {}  # first unseen pose -> plant indices
        for i, p in enumerate(plants):
            seen, hit = self._checked.get(_key(p), (0, False))
            out[i] = hit
            if not hit and seen < len(self.poses):
                todo.setdefault(seen, []).append(i)
        for first, idx in todo.items():
            tops = _tops([plants[i] for i in idx])
            hit = np.zeros(len(idx), dtype=bool)
            for pose in self.poses[first:]:
                hit |= _in_frame(self.camera, pose, tops)
            for i, h in zip(idx, hit, strict=True):
                out[i] = bool(h)
        for i, p in enumerate(plants):
            self._checked[_key(p)] = (len(self.poses), bool(out[i]))
        return out


def _key(p) -> tuple:
    return (p.id, round(p.east, 2), round(p.north, 2), p.class_id)

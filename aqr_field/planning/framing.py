"""The capture pose for one detected plant: the one that maximises Eq. 4 with the mission camera.

Candidates look straight down (nadir), centred over the plant's mapped position, yawed
along the rows, at heights from the lowest clear one up to the mission's capture
altitude. Each is scored by the *expected* AQR (``field.aqr``) of the plant's box over
where the plant may really be (the map's 1-sigma, plus the flight's own margin: a
fixed set of offsets, a deterministic quadrature of a 2-D Gaussian). A candidate is
refused when, at the mapped position, the box is cut by the frame's edge, or when a
canopy is nearer than ``min_clearance_m`` plus the margin (the pose must clear every
canopy's top by that much, the orbited plant's included). The highest expected score
wins; of equal scores, the higher pose (more room for error).

The plant's size comes from the plant map when one is known (the nearest mapped plant
within the association gate), else from its class (``NOMINAL_SIZE_M``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aqr_field.field.aqr import aqr_score
from aqr_field.field.camera import Camera, project_plants
from aqr_field.planning.legs import Canopies

__all__ = ["FramingPose", "NOMINAL_SIZE_M", "TALLEST_UNMAPPED_M", "frame_pose", "plant_size"]

# (height, canopy radius) by YOLO class, when no plant map says (sim_backend's stage sizes)
NOMINAL_SIZE_M = {0: (1.9, 0.75), 1: (1.5, 0.55), 2: (1.1, 0.35)}
TALLEST_UNMAPPED_M = 2.1  # no plant map: assume any canopy may be this tall
HEIGHT_STEP_M = 0.25
SIZE_GATE_M = 0.7  # a mapped plant this close to the detection is the detected plant
# offsets (units of sigma) and weights: the centre, a ring at 1 sigma, a ring at 2 sigma
_RING = np.radians(np.arange(8) * 45.0)
_OFFSETS = np.concatenate(
    [[[0.0, 0.0]], np.stack([np.cos(_RING), np.sin(_RING)], 1), 2 * np.stack(
        [np.cos(_RING + np.pi / 8), np.sin(_RING + np.pi / 8)], 1)]
)
_WEIGHTS = np.concatenate([[0.4], np.full(8, 0.45 / 8), np.full(8, 0.15 / 8)])


@dataclass(frozen=True)
class FramingPose:
    """Where to hover and how to point the camera for a plant's capture frame."""

    east: float
    north: float
    up: float
    yaw_deg: float
    pitch_deg: float
    expected_aqr: float
    nominal_aqr: float


@dataclass(frozen=True)
class _OnePlant:
    """A one-plant plant map for the camera."""

    x_m: np.ndarray
    y_m: np.ndarray
    height_m: np.ndarray
    canopy_radius_m: np.ndarray
    stage: np.ndarray


def plant_size(east: float, north: float, class_id: int, plants=None) -> tuple[float, float]:
    """(height, canopy radius) of the plant detected at (east, north): mapped, or nominal."""
    if plants is not None and len(plants.x_m):
        d = np.hypot(np.asarray(plants.x_m) - east, np.asarray(plants.y_m) - north)
        i = int(np.argmin(d))
        if d[i] <= SIZE_GATE_M:
            return float(plants.height_m[i]), float(plants.canopy_radius_m[i])
    return NOMINAL_SIZE_M.get(int(class_id), NOMINAL_SIZE_M[1])


def lowest_clear_up(
    east: float, north: float, canopies: Canopies | None, clearance_m: float
) -> float:
    """The lowest height over (east, north) clearing every canopy's top by ``clearance_m``."""
    if canopies is None:
        return TALLEST_UNMAPPED_M + clearance_m
    d = np.hypot(canopies.stems[:, 0] - east, canopies.stems[:, 1] - north) - canopies.radius
    below = canopies.top[d < clearance_m]
    return float(below.max() if below.size else 0.0) + clearance_m


def frame_pose(
    camera: Camera,
    east: float,
    north: float,
    class_id: int,
    *,
    height_m: float,
    radius_m: float,
    max_up_m: float,
    sigma_m: float,
    clearance_m: float,
    canopies: Canopies | None = None,
    yaw_deg: float = 0.0,
) -> FramingPose | None:
    """The Eq. 4-optimal nadir pose over the plant at (east, north), or None if none is clear.

    ``clearance_m`` is the mission's minimum clearance plus the flight's margin;
    ``sigma_m`` how far the plant may be from its mapped position (1 sigma).
    """
    low = lowest_clear_up(east, north, canopies, clearance_m)
    low = max(low, height_m + clearance_m)
    if low > max_up_m + 1e-9:
        return None
    heights = np.arange(max_up_m, low - 1e-9, -HEIGHT_STEP_M)
    offsets = _OFFSETS * max(sigma_m, 0.0)
    n = len(offsets)
    # every offset at once: one plant map of the plant at each place it may be
    where = _OnePlant(
        east + offsets[:, 0], north + offsets[:, 1], np.full(n, height_m), np.full(n, radius_m),
        np.full(n, 6 if class_id == 2 else 5),
    )
    best: FramingPose | None = None
    for up in heights:
        pose = _Pose(east, north, float(up), yaw_deg, -90.0)
        boxes = {b.plant_id: b for b in project_plants(camera, pose, where, min_area_frac=0.0)}
        if 0 not in boxes or _cut(boxes[0]):
            continue
        scores = np.zeros(n)
        for k, b in boxes.items():
            scores[k] = aqr_score(b.cx, b.cy, b.w, b.h)
        expected = float(np.dot(_WEIGHTS, scores))
        if best is None or expected > best.expected_aqr + 1e-9:
            best = FramingPose(east, north, float(up), yaw_deg, -90.0, expected, float(scores[0]))
    return best


@dataclass(frozen=True)
class _Pose:
    east_m: float
    north_m: float
    up_m: float
    yaw_deg: float
    pitch_deg: float


def _cut(box) -> bool:
    """The box touches the frame's edge (``project_plants`` clips boxes to the image)."""
    eps = 1e-6
    return (
        box.cx - box.w / 2 <= eps
        or box.cy - box.h / 2 <= eps
        or box.cx + box.w / 2 >= 1 - eps
        or box.cy + box.h / 2 >= 1 - eps
    )

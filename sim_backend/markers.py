"""Ground control markers in the simulated world: printed ArUco targets lying on the ground.

Each marker is a square of ``size_m`` (the black-bordered ArUco pattern) on a white quiet
zone a quarter side wider each side, flat at ``up`` metres, its top edge facing north. The
renderer projects its corners through the camera and warps OpenCV's own marker image
onto the frame (``cv2.aruco.generateImageMarker``), so the scout detects exactly what
a printed target would give (the dictionary is the mission's: ``DICT_4X4_50``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["GroundMarker", "draw_markers"]

DICTIONARY = cv2.aruco.DICT_4X4_50
QUIET_ZONE = 0.25  # white margin each side, in marker sides
_TEXTURE_PX = 6 * 16  # the marker's pixels before warping (6 modules incl. border, 16 px each)


@dataclass(frozen=True)
class GroundMarker:
    id: int
    east: float
    north: float
    up: float
    size_m: float


@functools.lru_cache(maxsize=64)
def _texture(marker_id: int) -> np.ndarray:
    """The marker on its white quiet zone, BGR."""
    inner = cv2.aruco.generateImageMarker(
        cv2.aruco.getPredefinedDictionary(DICTIONARY), marker_id, _TEXTURE_PX)
    pad = round(_TEXTURE_PX * QUIET_ZONE)
    tile = cv2.copyMakeBorder(inner, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
    return cv2.cvtColor(tile, cv2.COLOR_GRAY2BGR)


def draw_markers(img: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
                 markers) -> None:
    """Paint the markers in view onto ``img`` (in place); ``x_cam = R @ x_world + t``."""
    height, width = img.shape[:2]
    for m in markers:
        half = m.size_m * (0.5 + QUIET_ZONE)
        # tile corners: top-left (north-west), top-right, bottom-right, bottom-left
        world = np.array([[m.east - half, m.north + half, m.up],
                          [m.east + half, m.north + half, m.up],
                          [m.east + half, m.north - half, m.up],
                          [m.east - half, m.north - half, m.up]])
        cam = world @ R.T + t
        if (cam[:, 2] <= 0.1).any():
            continue
        px = (cam @ K.T)[:, :2] / cam[:, 2:3]
        if (px[:, 0].max() < 0 or px[:, 0].min() >= width or px[:, 1].max() < 0
                or px[:, 1].min() >= height):
            continue
        tex = _texture(int(m.id))
        s = tex.shape[0]
        src = np.float32([[0, 0], [s, 0], [s, s], [0, s]])
        H = cv2.getPerspectiveTransform(src, px.astype(np.float32))
        warped = cv2.warpPerspective(tex, H, (width, height), flags=cv2.INTER_AREA)
        mask = cv2.warpPerspective(np.full((s, s), 255, np.uint8), H, (width, height),
                                   flags=cv2.INTER_LINEAR)
        a = (mask.astype(np.float32) / 255.0)[..., None]
        img[:] = (img * (1.0 - a) + warped * a).astype(np.uint8)

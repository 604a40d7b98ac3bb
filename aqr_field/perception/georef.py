"""Georeferencing: a box centre in a frame becomes a point on the ground, with a 1-sigma radius.

The camera model is ``aqr_field.field.camera``'s, inverted: a pixel ``(u, v)`` is the
ray ``R.T @ K^-1 [u, v, 1]`` from the camera centre (ENU, from the pose at exposure),
and the ground point is where that ray meets the horizontal plane ``z = plane_up_m``
(SPEC: the ground, z = 0; a box centre sits on the plant's body, not at its stem, so the
scout passes the height a box centre is seen at, about half the plant's height).

The radius combines, as independent errors, the horizontal position error of the pose
(the filter's GPS sigma), the altitude error (a ray at off-nadir ground distance ``d``
from height ``h`` moves ``d / h`` metres per metre of altitude) and the ground footprint
of the box centre's pixel error (range over focal length, stretched by the incidence).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aqr_field.field.camera import Camera, Pose, camera_extrinsics

__all__ = ["GroundPoints", "georeference", "CENTRE_PIXEL_SIGMA"]

CENTRE_PIXEL_SIGMA = 2.0  # px of the source image: a detector's box-centre error


@dataclass(frozen=True)
class GroundPoints:
    """Ground points of pixels; ``valid`` is False where the ray misses the plane."""

    east: np.ndarray
    north: np.ndarray
    sigma_m: np.ndarray
    valid: np.ndarray


def georeference(
    camera: Camera,
    pose: Pose,
    pixels: np.ndarray,
    *,
    position_sigma_m: float = 1.0,
    altitude_sigma_m: float = 0.3,
    pixel_sigma: float = CENTRE_PIXEL_SIGMA,
    plane_up_m: float | np.ndarray = 0.0,
) -> GroundPoints:
    """Where the rays through ``pixels`` ((n, 2), image pixels) meet ``z = plane_up_m``.

    ``plane_up_m`` is one height or one per pixel. A ray parallel to the plane or
    pointing above it (sky in an oblique frame) is marked invalid and gets NaN
    coordinates.
    """
    px = np.atleast_2d(np.asarray(pixels, dtype=float)).reshape(-1, 2)
    R, _ = camera_extrinsics(pose)
    centre = np.array([pose.east_m, pose.north_m, pose.up_m], dtype=float)
    rays_cam = np.column_stack([px, np.ones(len(px))]) @ np.linalg.inv(camera.intrinsics()).T
    rays = rays_cam @ R  # R.T @ d for each row: camera -> ENU
    height = centre[2] - np.broadcast_to(np.asarray(plane_up_m, dtype=float), (len(px),))
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(rays[:, 2] < 0, -height / rays[:, 2], np.nan)
    valid = np.isfinite(s) & (height > 0)
    s = np.where(valid, s, np.nan)
    east = centre[0] + s * rays[:, 0]
    north = centre[1] + s * rays[:, 1]
    # error terms
    ground_off = np.hypot(east - centre[0], north - centre[1])
    alt_term = ground_off / np.maximum(height, 1e-6) * altitude_sigma_m
    unit = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    slant = s * np.linalg.norm(rays, axis=1)
    cos_incidence = np.clip(-unit[:, 2], 1e-3, 1.0)
    footprint = slant / camera.focal_px / cos_incidence * pixel_sigma
    sigma = np.sqrt(position_sigma_m**2 + alt_term**2 + footprint**2)
    return GroundPoints(east, north, sigma, valid)

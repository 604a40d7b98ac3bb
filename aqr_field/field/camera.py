"""The capture camera: pinhole model, plant boxes and YOLO labels (SPEC: 1920x1080, HFOV 60 deg).

Frames (ARCHITECTURE.md): the world is ENU (x east, y north, z up); the camera follows
OpenCV (x right, y down, z forward). The pose is the vehicle's ENU position, its compass
yaw (degrees, 0 = north, clockwise) and the gimbal pitch (degrees, 0 = level, negative =
down, -90 = nadir); the gimbal holds roll at zero. Pixels are square, so
``fx = fy = (W / 2) / tan(HFOV / 2)`` and the vertical FoV follows from the aspect ratio
(36.0 deg at 16:9).

Bounding volume. A coffee bush is round in plan, so each plant is bounded by a vertical
cylinder (canopy radius ``r``, from the ground to its height ``h``) rather than the box
``[x +- r, y +- r, 0..h]``: a box's diagonal is 41 % wider than the plant, so box labels
would grow and shrink with the camera's yaw. The cylinder is represented by a 16-sided
prism *circumscribed* about it (edges tangent every 22.5 deg, starting at east), so every
box contains the whole plant and is at most 2 % wider than the true silhouette. The
visible part of the volume (in front of a near plane 1 cm ahead of the lens) is
projected: a volume straddling the near plane is clipped against it, never projected
through it, so a plant beside or under the drone gets the box of its visible part. A
plant cut by the frame edge is boxed the same way: its projected outline is clipped to
the image first and then boxed (SPEC), so the label covers the part that is in frame,
not the image-clipped box of its whole outline (that was up to 7x too big).
Occlusion between plants is not modelled: each label says where a plant *is* in the
frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import shapely

__all__ = [
    "CLASS_NAMES",
    "Box",
    "Camera",
    "PlantMap",
    "Pose",
    "camera_extrinsics",
    "class_of_stage",
    "project_plants",
    "project_points",
]

CLASS_NAMES = ("healthy", "diseased", "dead")  # YOLO class ids 0, 1, 2
_DISEASED_STAGE, _DEAD_STAGE = 5, 6  # sim_backend.plantation.STAGES codes
NEAR_PLANE_M = 0.01
_SIDES = 16
# prism vertex angles: halfway between the tangent directions 0, 22.5, 45, ... deg
_VERTEX_ANGLES = (np.arange(_SIDES) + 0.5) * (2 * np.pi / _SIDES)
_CIRCUMSCRIBE = 1.0 / np.cos(np.pi / _SIDES)
# the prism's vertex ring for a unit canopy radius (east, north offsets from the stem)
_RING_E = np.cos(_VERTEX_ANGLES) * _CIRCUMSCRIBE
_RING_N = np.sin(_VERTEX_ANGLES) * _CIRCUMSCRIBE


class Pose(Protocol):
    """Camera pose: ``aqr_field.vehicles.base.CameraPoseStamp`` is one."""

    east_m: float
    north_m: float
    up_m: float
    yaw_deg: float
    pitch_deg: float


class PlantMap(Protocol):
    """The plant map protocol (ENU arrays); ``sim_backend.plantation.Plantation`` is one."""

    x_m: np.ndarray
    y_m: np.ndarray
    height_m: np.ndarray
    canopy_radius_m: np.ndarray
    stage: np.ndarray


@dataclass(frozen=True)
class Camera:
    """Pinhole camera with square pixels and the principal point at the image centre."""

    width_px: int = 1920
    height_px: int = 1080
    hfov_deg: float = 60.0

    @property
    def focal_px(self) -> float:
        """Focal length in pixels, ``fx = fy``."""
        return (self.width_px / 2) / np.tan(np.radians(self.hfov_deg) / 2)

    @property
    def vfov_deg(self) -> float:
        """Vertical field of view in degrees (36.0 at 1920x1080, HFOV 60)."""
        return float(np.degrees(2 * np.arctan((self.height_px / 2) / self.focal_px)))

    def intrinsics(self) -> np.ndarray:
        """The 3x3 matrix ``K`` (pixels)."""
        f = self.focal_px
        return np.array(
            [[f, 0.0, self.width_px / 2], [0.0, f, self.height_px / 2], [0.0, 0.0, 1.0]]
        )


@dataclass(frozen=True)
class Box:
    """One plant's label: centre and size normalised to the image (x right, y down)."""

    class_id: int
    cx: float
    cy: float
    w: float
    h: float
    plant_id: int
    positive: bool

    @property
    def area_frac(self) -> float:
        return self.w * self.h

    def yolo_line(self) -> str:
        """``"class cx cy w h"`` as YOLO reads it, six decimals."""
        return f"{self.class_id} {self.cx:.6f} {self.cy:.6f} {self.w:.6f} {self.h:.6f}"


def class_of_stage(stage: np.ndarray) -> np.ndarray:
    """YOLO class ids from plant stage codes: 0 healthy (0-4), 1 diseased (5), 2 dead (6)."""
    stage = np.asarray(stage)
    return np.where(stage == _DISEASED_STAGE, 1, np.where(stage == _DEAD_STAGE, 2, 0))


def camera_extrinsics(pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """World (ENU) -> camera (OpenCV) transform: ``p_cam = R @ p_enu + t``.

    Parameters
    ----------
    pose : Pose
        ENU position (m), yaw (deg, 0 = north, clockwise), gimbal pitch (deg, 0 level,
        negative down).

    Returns
    -------
    R : (3, 3) ndarray
        Rows are the camera's right, down and forward axes in ENU.
    t : (3,) ndarray
        ``-R @ C`` for the camera centre ``C`` (m).
    """
    yaw, pitch = np.radians(pose.yaw_deg), np.radians(pose.pitch_deg)
    forward = np.array([np.sin(yaw) * np.cos(pitch), np.cos(yaw) * np.cos(pitch), np.sin(pitch)])
    right = np.array([np.cos(yaw), -np.sin(yaw), 0.0])
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    t = -R @ np.array([pose.east_m, pose.north_m, pose.up_m], dtype=float)
    return R, t


def project_points(
    camera: Camera, pose: Pose, points_enu: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates ``(n, 2)`` and camera depths ``(n,)`` of ENU points ``(n, 3)``.

    Points at or behind the lens (depth <= 0) get NaN pixels; callers clip first.
    """
    R, t = camera_extrinsics(pose)
    p = np.asarray(points_enu, dtype=float) @ R.T + t
    return _pixels(camera, p), p[..., 2]


def project_plants(
    camera: Camera, pose: Pose, plants: PlantMap, min_area_frac: float = 0.005
) -> list[Box]:
    """Boxes of the in-image part of every plant in view, dropping those under ``min_area_frac``.

    Vectorised over the plant map (1,500 plants is one numpy pass): a bounding-sphere
    test against the view frustum culls most plants before their prisms are built.
    """
    x = np.asarray(plants.x_m, dtype=float)
    y = np.asarray(plants.y_m, dtype=float)
    height = np.asarray(plants.height_m, dtype=float)
    radius = np.asarray(plants.canopy_radius_m, dtype=float)
    R, t = camera_extrinsics(pose)

    # -- frustum pre-cull on bounding spheres (centre at half height) ---------------
    centres = np.stack([x, y, height / 2], axis=1) @ R.T + t
    sphere = np.hypot(radius * _CIRCUMSCRIBE, height / 2)
    half_w = np.arctan((camera.width_px / 2) / camera.focal_px)
    half_h = np.arctan((camera.height_px / 2) / camera.focal_px)
    cx, cy, cz = centres.T
    keep = cz > NEAR_PLANE_M - sphere
    # side planes through the lens: outward normals (cos a, 0, -sin a) and mirror images
    keep &= np.abs(cx) * np.cos(half_w) - cz * np.sin(half_w) < sphere
    keep &= np.abs(cy) * np.cos(half_h) - cz * np.sin(half_h) < sphere
    ids = np.flatnonzero(keep)
    if ids.size == 0:
        return []

    # -- prism vertices in the camera frame: (n, 2 * _SIDES, 3) -----------------------
    r = radius[ids, None]
    e = np.concatenate([x[ids, None] + r * _RING_E] * 2, axis=1)
    n = np.concatenate([y[ids, None] + r * _RING_N] * 2, axis=1)
    u = np.concatenate(
        [np.zeros((ids.size, _SIDES)), np.repeat(height[ids, None], _SIDES, axis=1)], axis=1
    )
    verts = np.stack([e, n, u], axis=-1) @ R.T + t

    # -- clip against the near plane and take each plant's pixel extent ---------------
    front = verts[..., 2] > NEAR_PLANE_M
    px = _pixels(camera, np.where(front[..., None], verts, np.nan))
    lo = np.nanmin(px, axis=1, initial=np.inf)
    hi = np.nanmax(px, axis=1, initial=-np.inf)
    straddle = np.flatnonzero(front.any(axis=1) & ~front.all(axis=1))
    if straddle.size:
        # The clipped prism's new vertices are where its edges cross the near plane;
        # segments between every front/behind vertex pair contain those edges and stay
        # inside the (convex) prism, so their crossings give the exact clipped extent.
        v = verts[straddle]
        a, b = v[:, :, None, :], v[:, None, :, :]
        za, zb = a[..., 2], b[..., 2]
        crosses = (za > NEAR_PLANE_M) & (zb <= NEAR_PLANE_M)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(crosses, (za - NEAR_PLANE_M) / (za - zb), 0.0)
        cut = a + s[..., None] * (b - a)
        cut = np.where(crosses[..., None], cut, np.nan).reshape(straddle.size, -1, 3)
        cut_px = _pixels(camera, cut)
        lo[straddle] = np.fmin(lo[straddle], np.nanmin(cut_px, axis=1, initial=np.inf))
        hi[straddle] = np.fmax(hi[straddle], np.nanmax(cut_px, axis=1, initial=-np.inf))
    else:
        cut_px = np.empty((0, 0, 2))

    # -- plants cut by the frame edge: box the part of the outline inside the image -------
    size = np.array([camera.width_px, camera.height_px], dtype=float)
    edge = np.flatnonzero(front.any(axis=1) & ((lo < 0) | (hi > size)).any(axis=1))
    if edge.size:
        lo[edge], hi[edge] = _visible_extent(camera, px, cut_px, straddle, edge)
    lo, hi = lo / size, hi / size
    wh = hi - lo
    visible = front.any(axis=1) & (wh[:, 0] > 0) & (wh[:, 1] > 0)
    visible &= wh[:, 0] * wh[:, 1] >= min_area_frac
    classes = class_of_stage(np.asarray(plants.stage)[ids])
    centre = (lo + hi) / 2
    return [
        Box(
            class_id=int(classes[i]),
            cx=float(centre[i, 0]),
            cy=float(centre[i, 1]),
            w=float(wh[i, 0]),
            h=float(wh[i, 1]),
            plant_id=int(ids[i]),
            positive=bool(classes[i] != 0),
        )
        for i in np.flatnonzero(visible)
    ]


def _visible_extent(
    camera: Camera, px: np.ndarray, cut_px: np.ndarray, straddle: np.ndarray, edge: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel extent ``(lo, hi)``, each ``(len(edge), 2)``, of the part of each plant's
    outline inside the image; NaN where none of it is.

    The outline is the convex hull of the prism's projected vertices (in front of the
    near plane) and, for a prism straddling that plane, of its crossings with it; the
    hull is intersected with the image rectangle and that is boxed (shapely, vectorised
    over the plants), so a plant cut by the frame edge gets the box of what is in frame
    rather than its whole outline's box clipped to the frame.
    """
    row_of = {int(i): k for k, i in enumerate(straddle)}
    points = []
    for i in edge:
        p = px[i]
        if int(i) in row_of:
            p = np.concatenate([p, cut_px[row_of[int(i)]]])
        points.append(p[np.isfinite(p).all(axis=1)])
    owner = np.repeat(np.arange(edge.size), [len(p) for p in points])
    hulls = shapely.convex_hull(shapely.multipoints(np.concatenate(points), indices=owner))
    frame = shapely.box(0.0, 0.0, float(camera.width_px), float(camera.height_px))
    bounds = shapely.bounds(shapely.intersection(hulls, frame))  # NaN rows: nothing in frame
    return bounds[:, :2], bounds[:, 2:]


def _pixels(camera: Camera, p_cam: np.ndarray) -> np.ndarray:
    """Pinhole projection ``u = fx * x / z + cx``; NaN where ``z <= 0``."""
    f = camera.focal_px
    with np.errstate(invalid="ignore", divide="ignore"):
        z = np.where(p_cam[..., 2] > 0, p_cam[..., 2], np.nan)
        u = f * p_cam[..., 0] / z + camera.width_px / 2
        v = f * p_cam[..., 1] / z + camera.height_px / 2
    return np.stack([u, v], axis=-1)

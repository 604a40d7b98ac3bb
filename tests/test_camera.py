"""Camera geometry checked by hand-worked pinhole numbers and a brute-force silhouette."""

from __future__ import annotations

import math
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from aqr_field.field.camera import (
    CLASS_NAMES,
    NEAR_PLANE_M,
    Box,
    Camera,
    camera_extrinsics,
    class_of_stage,
    project_plants,
    project_points,
)
from aqr_field.vehicles.base import CameraPoseStamp
from sim_backend.plantation import STAGES, generate_plantation

CAM = Camera()
F = 960 / math.tan(math.radians(30))  # focal length in pixels, by hand


def plants(*specs):
    """Plant map from (east, north, height, radius, stage) tuples."""
    x, y, h, r, s = (np.array(col, dtype=float) for col in zip(*specs, strict=True))
    return SimpleNamespace(x_m=x, y_m=y, height_m=h, canopy_radius_m=r, stage=s.astype(int))


def test_intrinsics_square_pixels_from_hfov():
    K = CAM.intrinsics()
    assert K[0, 0] == pytest.approx(F) and K[1, 1] == pytest.approx(F)
    assert (K[0, 2], K[1, 2]) == (960, 540)
    assert CAM.vfov_deg == pytest.approx(math.degrees(2 * math.atan(540 / F)))


def test_extrinsics_match_an_independent_euler_construction():
    # camera axes (x right, y down, z forward) of a level camera facing north, in ENU
    level_north = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=float).T
    for yaw, pitch in [(0, 0), (90, 0), (30, -45), (200, -90), (-75, 10)]:
        world_from_cam = (
            Rotation.from_euler("z", -yaw, degrees=True)  # compass yaw is clockwise
            * Rotation.from_euler("x", pitch, degrees=True)  # pitch about the right axis
        ).as_matrix() @ level_north
        R, t = camera_extrinsics(CameraPoseStamp(3.0, -2.0, 7.0, yaw, pitch))
        assert R == pytest.approx(world_from_cam.T, abs=1e-12)
        assert t == pytest.approx(-R @ [3.0, -2.0, 7.0])


def test_project_points_straight_ahead_and_yaw_90_looks_east():
    pose = CameraPoseStamp(0, 0, 2, 90, 0)  # level, looking east
    uv, z = project_points(CAM, pose, np.array([[10, 0, 2], [10, 1, 2], [10, 0, 1], [-5, 0, 2]]))
    assert uv[0] == pytest.approx([960, 540])
    assert uv[1] == pytest.approx([960 - F * 1 / 10, 540])  # 1 m north = left when facing east
    assert uv[2] == pytest.approx([960, 540 + F * 1 / 10])  # 1 m lower = further down
    assert z[:3] == pytest.approx([10, 10, 10])
    assert z[3] == pytest.approx(-5) and np.isnan(uv[3]).all()  # behind: not projected


def test_nadir_box_width_is_f_2r_over_height_above_canopy():
    H, h, r = 10.0, 1.0, 0.5
    field = plants((4.0, 6.0, h, r, 5))
    (box,) = project_plants(CAM, CameraPoseStamp(4.0, 6.0, H, 0, -90), field)
    side_px = F * 2 * r / (H - h)  # the canopy top is the nearest, widest part
    assert box.w * 1920 == pytest.approx(side_px, rel=1e-9)
    assert box.h * 1080 == pytest.approx(side_px, rel=1e-9)
    assert (box.cx, box.cy) == pytest.approx((0.5, 0.5))
    assert (box.class_id, box.positive, box.plant_id) == (1, True, 0)


def test_nadir_image_up_is_the_yaw_direction():
    field = plants((0.0, 3.0, 1.0, 0.4, 0), (3.0, 0.0, 1.0, 0.4, 6))  # north, east
    boxes = {b.plant_id: b for b in project_plants(CAM, CameraPoseStamp(0, 0, 12, 0, -90), field)}
    assert boxes[0].cx == pytest.approx(0.5) and boxes[0].cy < 0.5  # north is up
    assert boxes[1].cx > 0.5 and boxes[1].cy == pytest.approx(0.5)  # east is right
    # top edge: the canopy top's far rim (3.4 m north, 11 m below); bottom edge: the foot's
    # near rim (2.6 m north, 12 m below): the plant's south side shows
    top, bottom = 540 - F * 3.4 / 11.0, 540 - F * 2.6 / 12.0
    assert boxes[0].cy * 1080 == pytest.approx((top + bottom) / 2)
    assert boxes[0].h * 1080 == pytest.approx(bottom - top)
    assert boxes[1].class_id == 2 and not boxes[0].positive


def test_plant_straight_ahead_at_known_distance():
    D, h, r = 8.0, 2.0, 0.6
    field = plants((0.0, D, h, r, 0))
    (box,) = project_plants(CAM, CameraPoseStamp(0, 0, h / 2, 0, 0), field)
    assert (box.cx, box.cy) == pytest.approx((0.5, 0.5))
    # height: the near face (depth D - r) spans the plant's height
    assert box.h * 1080 == pytest.approx(F * h / (D - r), rel=1e-9)
    # width: the tangent lines from the lens; the circumscribed prism is at most 2 % wider
    true_w = 2 * F * r / math.sqrt(D**2 - r**2)
    assert true_w <= box.w * 1920 <= 1.02 * true_w


def test_yaw_90_looks_east_and_drops_plants_behind_or_aside():
    field = plants((8.0, 0.0, 1.5, 0.5, 5), (0.0, 8.0, 1.5, 0.5, 5), (-8.0, 0.0, 1.5, 0.5, 5))
    boxes = project_plants(CAM, CameraPoseStamp(0, 0, 0.75, 90, 0), field)
    assert [b.plant_id for b in boxes] == [0]
    assert boxes[0].cx == pytest.approx(0.5)
    assert project_plants(CAM, CameraPoseStamp(0, 0, 0.75, 270, 0), field)[0].plant_id == 2


def test_box_is_clipped_to_the_image():
    # a plant 3.3 m east of a nadir camera at 6 m, partly past the right edge (half-width 3.5 m)
    field = plants((3.3, 0.0, 1.0, 0.6, 5))
    (box,) = project_plants(CAM, CameraPoseStamp(0, 0, 6, 0, -90), field)
    left_px = 960 + F * (3.3 - 0.6) / 6.0  # the foot's west rim, 6 m below the lens
    assert box.cx + box.w / 2 == pytest.approx(1.0)
    assert box.cx - box.w / 2 == pytest.approx(left_px / 1920, rel=1e-9)


def test_min_area_filter_at_half_a_percent():
    r, h = 0.5, 1.0
    d = F * 2 * r / math.sqrt(0.005 * 1920 * 1080)  # distance where the box is 0.5 %
    field = plants((0.0, 0.0, h, r, 5))
    near = project_plants(CAM, CameraPoseStamp(0, 0, h + d - 0.05, 0, -90), field)
    far = project_plants(CAM, CameraPoseStamp(0, 0, h + d + 0.05, 0, -90), field)
    assert len(near) == 1 and near[0].area_frac >= 0.005
    assert far == []
    assert len(project_plants(CAM, CameraPoseStamp(0, 0, h + d + 0.05, 0, -90), field, 0.0)) == 1


def test_partly_behind_volume_is_clipped_at_the_near_plane():
    # the lens inside a canopy (0.3 m from the stem, radius 0.6 m): the plant fills the frame
    field = plants((0.0, 0.8, 2.0, 0.6, 5))
    (inside,) = project_plants(CAM, CameraPoseStamp(0, 0.5, 1.0, 0, 0), field)  # lens inside
    assert (inside.w, inside.h) == pytest.approx((1.0, 1.0))
    # a plant half beside the camera: only its front part is projected, so its box
    # touches the image edge on that side and never flips to the other side
    field = plants((0.5, 0.3, 2.0, 0.6, 5))  # spans north -0.3 .. 0.9: half behind the lens
    (box,) = project_plants(CAM, CameraPoseStamp(0, 0, 1.0, 0, 0), field)
    assert box.cx + box.w / 2 == pytest.approx(1.0)
    bf = brute_force_box(field, 0, CameraPoseStamp(0, 0, 1.0, 0, 0))
    assert box_close(box, bf)


def brute_force_box(field, i, pose, n=720, m=80, scale=1.0):
    """Box of the in-frame part of the true cylinder (radius times ``scale``), from dense
    samples of its surface."""
    x, y, h = field.x_m[i], field.y_m[i], field.height_m[i]
    r = field.canopy_radius_m[i] * scale
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    heights = np.linspace(0, h, m)
    side = np.stack(
        np.broadcast_arrays(x + r * np.cos(ang)[:, None], y + r * np.sin(ang)[:, None], heights),
        axis=-1,
    ).reshape(-1, 3)
    rad = np.linspace(0, r, m)[:, None]
    disc = np.stack(
        np.broadcast_arrays(x + rad * np.cos(ang), y + rad * np.sin(ang), 0.0), axis=-1
    ).reshape(-1, 3)
    pts = np.concatenate([side, disc, disc + [0, 0, h]])
    uv, z = project_points(CAM, pose, pts)
    uv = uv[z > NEAR_PLANE_M]
    if uv.size == 0:
        return None
    size = np.array([1920, 1080])
    full = np.minimum(np.ptp(uv, axis=0) / size, 1.0)  # unclipped extent, at most one frame
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    tol = 0.0
    if np.any(lo < 0) or np.any(hi > size):
        # cut by the frame edge: the box of the part in frame, from the samples' hull
        # intersected with the frame by OpenCV (an implementation apart from shapely's)
        hull = cv2.convexHull(np.clip(uv, -1e5, 1e5).astype(np.float32))
        frame = np.array([[0, 0], [1920, 0], [1920, 1080], [0, 1080]], np.float32)
        area, part = cv2.intersectConvexConvex(hull, frame)
        if area <= 0 or part is None:
            return None
        part = part.reshape(-1, 2)
        lo, hi = part.min(axis=0), part.max(axis=0)
        tol = 0.05  # pixels: float32 corners
    lo, hi = lo / size, hi / size
    if np.any(hi - lo <= 0):
        return None
    return lo, hi, full, tol / size


def box_close(box: Box, bf, rel=0.03, px=2.0) -> bool:
    """Our box contains the sampled silhouette's box and exceeds it by at most ``rel``.

    ``rel`` is of the unclipped silhouette: a plant cut by the image edge keeps its slack.
    """
    lo, hi, full, tol = bf
    ours_lo = np.array([box.cx - box.w / 2, box.cy - box.h / 2])
    ours_hi = np.array([box.cx + box.w / 2, box.cy + box.h / 2])
    slack = rel * full + px / np.array([1920, 1080])
    return bool(
        np.all(ours_lo <= lo + tol + 1e-9)
        and np.all(ours_hi >= hi - tol - 1e-9)
        and np.all(lo - ours_lo <= slack)
        and np.all(ours_hi - hi <= slack)
    )


def sandwiched(box: Box, inner, outer) -> bool:
    """The box lies between the in-frame boxes of the true cylinder and of the cylinder
    through the 16-gon prism's corners (the prism is between the two)."""
    ours_lo = np.array([box.cx - box.w / 2, box.cy - box.h / 2])
    ours_hi = np.array([box.cx + box.w / 2, box.cy + box.h / 2])
    tol = np.maximum(inner[3], outer[3])
    return bool(
        np.all(ours_lo <= inner[0] + tol) and np.all(ours_hi >= inner[1] - tol)
        and np.all(ours_lo >= outer[0] - tol) and np.all(ours_hi <= outer[1] + tol)
    )


@pytest.mark.parametrize("seed", range(4))
def test_whole_field_against_brute_force_silhouettes(seed):
    """1,500 real plants: the pre-cull loses nothing and every box hugs the true plant."""
    rng = np.random.default_rng(seed)
    field = generate_plantation(seed)
    east = rng.uniform(0, field.width_m)
    north = rng.uniform(0, field.length_m)
    pose = CameraPoseStamp(
        east, north, rng.uniform(1.0, 6.0), rng.uniform(0, 360), rng.uniform(-90, 0)
    )
    boxes = {b.plant_id: b for b in project_plants(CAM, pose, field, min_area_frac=0.0)}
    unmatched = dict(boxes)
    for i in range(len(field.x_m)):
        bf = brute_force_box(field, i, pose, n=90, m=8)
        if bf is None or np.prod(bf[1] - bf[0]) < 1e-6:
            continue
        assert i in boxes, f"plant {i} visible but missing"
        if bf[3].any():  # cut by the frame edge: a shallow edge amplifies the prism's slack
            outer = brute_force_box(field, i, pose, n=90, m=8, scale=1 / np.cos(np.pi / 16))
            assert sandwiched(boxes[i], bf, outer), (i, boxes[i], bf, outer)
        else:
            assert box_close(boxes[i], bf, rel=0.03, px=3.0), (i, boxes[i], bf)
        del unmatched[i]
    assert all(b.area_frac < 1e-5 for b in unmatched.values())  # only specks the samples missed
    filtered = project_plants(CAM, pose, field)
    assert all(b.area_frac >= 0.005 for b in filtered)
    assert {b.plant_id for b in filtered} == {i for i, b in boxes.items() if b.area_frac >= 0.005}


def test_yolo_line_and_class_names():
    box = Box(1, 0.5123, 0.48, 0.1, 0.12, plant_id=7, positive=True)
    assert box.yolo_line() == "1 0.512300 0.480000 0.100000 0.120000"
    assert CLASS_NAMES == ("healthy", "diseased", "dead")
    codes = np.arange(len(STAGES))
    expected = [{"diseased": 1, "dead": 2}.get(name, 0) for name in STAGES]
    assert class_of_stage(codes).tolist() == expected

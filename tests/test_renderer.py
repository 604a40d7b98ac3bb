"""The renderer draws what the labels say: boxes from field.camera fit the drawn plants."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from aqr_field.field.camera import Camera, camera_extrinsics, project_plants, project_points
from aqr_field.vehicles.base import CameraPoseStamp
from sim_backend.plantation import STAGE_SIZE_M, STAGES, generate_plantation
from sim_backend.renderer import render, visible_fractions

CAMERA = Camera(960, 540)  # half of 1080p keeps the test fast; same 60 deg FoV


def one_plant(stage: int, x=2.0, y=3.0):
    height, radius = STAGE_SIZE_M[stage]
    return SimpleNamespace(
        x_m=np.array([x]),
        y_m=np.array([y]),
        height_m=np.array([height]),
        canopy_radius_m=np.array([radius]),
        stage=np.array([stage], dtype=np.int8),
    )


def looking_at(target, azimuth_deg: float, distance_m: float, up_m: float) -> CameraPoseStamp:
    """A camera ``distance_m`` from ``target`` (horizontal), at ``up_m``, aimed at it."""
    az = math.radians(azimuth_deg)
    east = target[0] + distance_m * math.sin(az)
    north = target[1] + distance_m * math.cos(az)
    yaw = (azimuth_deg + 180.0) % 360.0
    pitch = -math.degrees(math.atan2(up_m - target[2], distance_m))
    return CameraPoseStamp(east, north, up_m, yaw, pitch)


def drawn_box(camera: Camera, pose, plants, seed=0):
    """Pixel extent (x0, y0, x1, y1) of everything that differs from the empty frame."""
    K = camera.intrinsics()
    R, t = camera_extrinsics(pose)
    w, h = camera.width_px, camera.height_px
    empty = SimpleNamespace(**{k: v[:0] for k, v in vars(plants).items()})
    img = render(K, R, t, w, h, plants, np.random.default_rng(seed), background="plain")
    bg = render(K, R, t, w, h, empty, np.random.default_rng(seed), background="plain")
    diff = np.abs(img.astype(int) - bg.astype(int)).max(axis=2) > 6
    ys, xs = np.nonzero(diff)
    assert xs.size, "nothing drawn"
    return xs.min(), ys.min(), xs.max() + 1, ys.max() + 1


def label_box(camera: Camera, pose, plants):
    boxes = project_plants(camera, pose, plants, min_area_frac=0.0)
    assert len(boxes) == 1
    b = boxes[0]
    w, h = camera.width_px, camera.height_px
    return (b.cx - b.w / 2) * w, (b.cy - b.h / 2) * h, (b.cx + b.w / 2) * w, (b.cy + b.h / 2) * h


def iou(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    area = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / area


@pytest.mark.parametrize("stage", [STAGES.index(s) for s in ("mature", "diseased", "dead")])
@pytest.mark.parametrize(
    "view",
    [
        ("nadir 4 m", lambda p: CameraPoseStamp(2.3, 2.6, 4.0, 30.0, -90.0)),
        ("nadir 15 m, off-centre", lambda p: CameraPoseStamp(5.0, 0.0, 15.0, 0.0, -90.0)),
        ("oblique 6 m", lambda p: looking_at((2.0, 3.0, 0.8), 135.0, 6.0, 3.0)),
        ("orbit pass 2.0 m", lambda p: looking_at((2.0, 3.0, p), 60.0, 2.5, 2.0)),
    ],
    ids=lambda v: v[0] if isinstance(v, tuple) else str(v),
)
def test_label_box_fits_drawn_plant(stage, view):
    plants = one_plant(stage)
    pose = view[1](float(plants.height_m[0]) / 2)
    drawn = drawn_box(CAMERA, pose, plants)
    label = label_box(CAMERA, pose, plants)
    assert iou(drawn, label) > 0.9, (drawn, label)


def test_partly_behind_the_lens_box_still_fits():
    """A camera inside the neighbour gap, half the canopy beside and behind it."""
    plants = one_plant(STAGES.index("diseased"))
    pose = CameraPoseStamp(2.0 + 0.8, 3.0, 1.0, 300.0, -10.0)
    assert iou(drawn_box(CAMERA, pose, plants), label_box(CAMERA, pose, plants)) > 0.9


def test_field_frame_has_ground_sky_and_jitter():
    plants = generate_plantation(1, rows=6, plants_per_row=12)
    cam = Camera(640, 360)
    K = cam.intrinsics()
    R, t = camera_extrinsics(CameraPoseStamp(10.0, -2.0, 2.0, 0.0, 0.0))  # level, looking north
    a = render(K, R, t, 640, 360, plants, np.random.default_rng(1))
    b = render(K, R, t, 640, 360, plants, np.random.default_rng(1))
    c = render(K, R, t, 640, 360, plants, np.random.default_rng(2))
    assert a.shape == (360, 640, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)  # a seed reproduces the frame
    assert np.abs(a.astype(int) - c.astype(int)).mean() > 2  # light jitter per frame
    top = a[:20].reshape(-1, 3).mean(axis=0)
    assert top[0] > top[2]  # the sky above a level horizon is blue (BGR)
    bottom = a[-40:].reshape(-1, 3).astype(float)
    assert bottom.std(axis=0).mean() > 5  # textured ground, not a flat fill


def test_diseased_and_dead_look_different_from_healthy():
    cam = Camera(320, 180)
    K = cam.intrinsics()
    pose = CameraPoseStamp(2.0, 3.0, 2.5, 0.0, -90.0)
    R, t = camera_extrinsics(pose)
    mean = {}
    for name in ("mature", "diseased", "dead"):
        plants = one_plant(STAGES.index(name))
        img = render(K, R, t, 320, 180, plants, np.random.default_rng(0), background="plain")
        mean[name] = img[60:120, 130:190].reshape(-1, 3).mean(axis=0)  # BGR under the lens
    g = mean["mature"]
    d = mean["diseased"]
    assert d[2] > g[2] + 30  # yellowed / rust: far more red than a green canopy
    assert mean["dead"][1] < g[1] + 20 and abs(mean["dead"][2] - mean["dead"][1]) < 40  # grey


def test_bad_arguments_are_refused():
    K = Camera().intrinsics()
    R, t = camera_extrinsics(CameraPoseStamp(0, 0, 10, 0, -90))
    with pytest.raises(ValueError, match="background"):
        render(K, R, t, 64, 36, one_plant(2), 0, background="sunset")
    with pytest.raises(ValueError, match="image size"):
        render(K, R, t, 0, 36, one_plant(2), 0)


def test_visibility_says_which_plants_are_hidden_behind_others():
    cam = Camera(480, 270)
    K = cam.intrinsics()
    mature = STAGES.index("mature")
    h, r = STAGE_SIZE_M[mature]
    # three plants along a row, seen from low down the row: the nearest hides the others
    plants = SimpleNamespace(
        x_m=np.array([0.0, 0.0, 0.0, 3.5]),
        y_m=np.array([1.5, 3.0, 4.5, 3.0]),
        height_m=np.full(4, h),
        canopy_radius_m=np.full(4, r),
        stage=np.full(4, mature, dtype=np.int8),
    )
    pose = CameraPoseStamp(0.0, 0.0, 0.9, 0.0, 0.0)  # level, looking north along the row
    R, t = camera_extrinsics(pose)
    img, visible = render(K, R, t, 480, 270, plants, 0, background="plain", visibility=True)
    assert img.shape == (270, 480, 3)
    assert visible[0] == pytest.approx(1.0)
    assert visible[1] < 0.3 and visible[2] < 0.3  # behind the first, same size, farther
    # from above nothing overlaps: every plant in view is fully visible
    R, t = camera_extrinsics(CameraPoseStamp(1.75, 3.0, 12.0, 0.0, -90.0))
    _, visible = render(K, R, t, 480, 270, plants, 0, background="plain", visibility=True)
    assert np.all(visible > 0.99)


def test_visible_fractions_need_no_pixels_and_hold_at_any_grid_size():
    mature = STAGES.index("mature")
    h, r = STAGE_SIZE_M[mature]
    plants = SimpleNamespace(
        x_m=np.array([0.0, 0.0, 1.2, 3.5]),
        y_m=np.array([1.5, 3.0, 4.5, 3.0]),
        height_m=np.full(4, h),
        canopy_radius_m=np.full(4, r),
        stage=np.full(4, mature, dtype=np.int8),
    )
    pose = CameraPoseStamp(0.0, -2.0, 0.9, 0.0, 0.0)  # low, behind the row, level
    R, t = camera_extrinsics(pose)
    shares = []
    for w, hgt in ((1920, 1080), (960, 540)):
        shares.append(visible_fractions(Camera(w, hgt).intrinsics(), R, t, w, hgt, plants))
    _, drawn = render(
        Camera(960, 540).intrinsics(),
        R,
        t,
        960,
        540,
        plants,
        0,
        background="plain",
        visibility=True,
    )
    assert np.array_equal(drawn, shares[1])  # the same silhouettes render draws
    assert np.allclose(shares[0], shares[1], atol=0.02)
    assert shares[1][0] == pytest.approx(1.0) and shares[1][3] == pytest.approx(1.0)
    assert shares[1][1] == 0.0  # straight behind the first: hidden
    assert 0.3 < shares[1][2] < 0.6  # off to one side behind it: partly in sight


def test_half_resolution_ground_looks_like_the_full_resolution_one(monkeypatch):
    import sim_backend.renderer as renderer

    cam = Camera()
    plants = generate_plantation(0, rows=3, plants_per_row=6)
    R, t = camera_extrinsics(CameraPoseStamp(3.5, 4.0, 4.0, 0.0, -90.0))
    fast = render(cam.intrinsics(), R, t, 1920, 1080, plants, 5)
    monkeypatch.setattr(renderer, "_GROUND_MAX_PX", 10**9)
    full = render(cam.intrinsics(), R, t, 1920, 1080, plants, 5)
    diff = np.abs(fast.astype(int) - full.astype(int))
    assert diff.mean() < 4.0  # grain is sigma 3 levels: the ground is the same picture


def test_plants_cut_by_the_frame_edge_get_the_box_of_what_is_drawn():
    """Nadir frames at 4 m (the capture height): every plant the frame edge cuts is labelled
    with the box of its drawn pixels, not its whole outline's box clipped to the frame
    (which was more than 10 % too big for 4 in 10 such plants, up to 7x)."""
    field = generate_plantation(0)
    rng = np.random.default_rng(1)
    w, h = CAMERA.width_px, CAMERA.height_px
    checked = grown = 0
    while checked < 24:
        pose = CameraPoseStamp(
            rng.uniform(5, field.width_m - 5), rng.uniform(5, field.length_m - 5), 4.0,
            rng.uniform(0, 360), -90.0,
        )
        for b in project_plants(CAMERA, pose, field, min_area_frac=0.0):
            x0, y0 = (b.cx - b.w / 2) * w, (b.cy - b.h / 2) * h
            x1, y1 = (b.cx + b.w / 2) * w, (b.cy + b.h / 2) * h
            at_edge = min(x0, y0) < 1e-6 or x1 > w - 1e-6 or y1 > h - 1e-6
            if not at_edge or min(x1 - x0, y1 - y0) < 30 or checked >= 24:
                continue
            i = b.plant_id
            alone = SimpleNamespace(**{k: getattr(field, k)[i : i + 1] for k in
                                       ("x_m", "y_m", "height_m", "canopy_radius_m", "stage")})
            dx0, dy0, dx1, dy1 = drawn_box(CAMERA, pose, alone)
            # the whole outline's extent: how much the old clipped box would have grown
            r, top = field.canopy_radius_m[i] * 1.02, field.height_m[i]
            ring = [(field.x_m[i] + r * math.cos(a), field.y_m[i] + r * math.sin(a), z)
                    for a in np.linspace(0, 2 * math.pi, 48) for z in (0.0, top)]
            uv, _ = project_points(CAMERA, pose, np.array(ring))
            full = uv.max(axis=0) - uv.min(axis=0)
            old = np.clip(uv.min(axis=0), 0, [w, h]), np.clip(uv.max(axis=0), 0, [w, h])
            old_area = float(np.prod(old[1] - old[0]))
            grown += old_area > 1.1 * (dx1 - dx0) * (dy1 - dy0)
            slack = 0.03 * full + 2.0
            # contains what is drawn (two pixels for rasterisation, leaf edges) and hugs it
            assert x0 <= dx0 + 2 and y0 <= dy0 + 2 and x1 >= dx1 - 2 and y1 >= dy1 - 2, i
            assert dx0 - x0 <= slack[0] and dy0 - y0 <= slack[1], (i, (x0, y0), (dx0, dy0))
            assert x1 - dx1 <= slack[0] and y1 - dy1 <= slack[1], (i, (x1, y1), (dx1, dy1))
            checked += 1
    assert grown >= 3  # the cases where the old clipped-outline box was too big are tested

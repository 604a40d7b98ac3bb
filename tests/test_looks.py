"""The renderer's random looks: fields differ, the simulator's own field is unchanged,
and the lens bends labels with the pixels."""

from __future__ import annotations

import numpy as np

from aqr_field.field.camera import Camera, camera_extrinsics
from aqr_field.vehicles.base import CameraPoseStamp
from sim_backend.looks import DEFAULT_LOOK, FieldLook, lens_distort
from sim_backend.plantation import generate_plantation
from sim_backend.renderer import _field_texture, render

CAMERA = Camera(320, 180)


def _frame(look, seed=0):
    plants = generate_plantation(np.random.default_rng(1))
    pose = CameraPoseStamp(10.0, 12.0, 15.0, 30.0, -90.0)
    R, t = camera_extrinsics(pose)
    return render(CAMERA.intrinsics(), R, t, CAMERA.width_px, CAMERA.height_px, plants, seed,
                  look=look)


def test_default_look_is_the_simulators_field():
    assert not DEFAULT_LOOK.effects
    np.testing.assert_array_equal(_frame(None), _frame(DEFAULT_LOOK))


def test_random_looks_differ_per_field_and_keep_the_frame_shape():
    looks = [FieldLook.random(np.random.default_rng(i)) for i in range(4)]
    assert len({look.ground_key for look in looks}) == 4
    textures = [_field_texture(look.ground_key) for look in looks]
    means = np.array([t.reshape(-1, 3).mean(axis=0) for t in textures])
    assert np.ptp(means, axis=0).max() > 10  # grounds of visibly different colour
    frames = [_frame(look) for look in looks]
    assert all(f.shape == (180, 320, 3) and f.dtype == np.uint8 for f in frames)
    base = _frame(None).astype(float)
    assert all(np.abs(f.astype(float) - base).mean() > 5 for f in frames)


def test_lens_bends_boxes_with_the_pixels():
    K = CAMERA.intrinsics()
    img = np.zeros((180, 320, 3), np.uint8)
    box = np.array([[250.0, 20.0, 300.0, 60.0]])  # near a corner, where the lens bends most
    img[20:60, 250:300] = 255
    for k1 in (-0.04, 0.04):
        bent, boxes = lens_distort(img, box, K, k1)
        ys, xs = np.nonzero(bent[..., 0] > 127)
        seen = np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], float)
        np.testing.assert_allclose(boxes[0], seen, atol=1.5)
        assert np.abs(boxes[0] - box[0]).max() > 1.0  # it did move

"""A box cut by the frame edge: where the plant behind it is, and how much of it shows."""

from __future__ import annotations

import numpy as np

from aqr_field.perception.scout_perception import cut_box_centres, cut_visible

W, H = 640, 360


def test_a_box_cut_by_one_edge_has_its_centre_half_its_whole_extent_from_its_far_side():
    full = np.array([[600.0, 100.0, 680.0, 180.0],   # 80 x 80, its right half out of frame
                     [10.0, -30.0, 70.0, 30.0],      # 60 x 60, its top half out
                     [200.0, 150.0, 260.0, 200.0]])  # inside
    seen = np.clip(full, 0, [W, H, W, H])
    centres, cut = cut_box_centres(seen, W, H)
    assert cut.tolist() == [True, True, False]
    np.testing.assert_allclose(centres, (full[:, :2] + full[:, 2:]) / 2)
    np.testing.assert_allclose(cut_visible(seen, W, H), [0.5, 0.5, 1.0])


def test_a_box_cut_on_both_axes_has_no_whole_extent_to_go_by():
    corner = np.array([[0.0, 0.0, 30.0, 40.0], [0.0, 100.0, 640.0, 140.0]])
    assert cut_visible(corner, W, H).tolist() == [0.0, 0.0]

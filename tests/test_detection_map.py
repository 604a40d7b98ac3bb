"""The detection map merges whole frames: registration against the map, one entry per plant."""

from __future__ import annotations

import numpy as np
import pytest

from aqr_field.perception.detection_map import CONFIRM_EVIDENCE, DetectionMap
from aqr_field.perception.scoring import match_radius, score_map

ROWS, PER_ROW = 5, 24  # east 3.5 m apart, north 1.5 m apart (the plantation's spacing)


def _field(seed: int = 0):
    rng = np.random.default_rng(seed)
    e, n = np.meshgrid(np.arange(ROWS) * 3.5, np.arange(PER_ROW) * 1.5, indexing="ij")
    xy = np.column_stack([e.ravel(), n.ravel()]) + rng.normal(0, 0.15, (ROWS * PER_ROW, 2))
    cls = np.where(np.arange(len(xy)) % 7 == 3, 1, 0)
    return xy, cls


def _frames(xy, cls, biases, seed: int = 1):
    """A scout up the rows and back down: frames 10 m long every 7.5 m, each seeing its
    plants through one shared bias (plus 5 cm of geometry noise)."""
    rng = np.random.default_rng(seed)
    starts = list(np.arange(0.0, 30.0, 7.5))
    starts += starts[::-1]
    for k, (start, bias) in enumerate(zip(starts, biases, strict=False)):
        seen = (xy[:, 1] >= start - 0.5) & (xy[:, 1] < start + 9.5)
        pts = xy[seen] + np.asarray(bias) + rng.normal(0, 0.05, (int(seen.sum()), 2))
        yield k, seen, pts, cls[seen]


def _fly(dmap, xy, cls, biases):
    seen_any = np.zeros(len(xy), dtype=bool)
    for k, seen, pts, c in _frames(xy, cls, biases):
        seen_any |= seen
        dmap.add_frame(pts[:, 0], pts[:, 1], c, np.full(len(c), 0.8), np.full(len(c), 0.1),
                       1.5 * k)
    return seen_any


def test_a_revisit_under_a_wandering_bias_strengthens_entries_instead_of_duplicating():
    xy, cls = _field()
    # the bias walks 1.2 m east and 0.9 m south over the flight: the way back sees every
    # plant more than the gate away from where the way up put it
    biases = [(0.15 * k, -0.11 * k) for k in range(8)]
    dmap = DetectionMap()
    seen = _fly(dmap, xy, cls, biases)
    assert len(dmap) == int(seen.sum())
    assert len(dmap.positives()) == int((cls[seen] == 1).sum())
    # the map is rigid: every entry is its plant plus one common offset
    got = dmap.positions()
    nearest = np.argmin(np.linalg.norm(got[:, None] - xy[None], axis=2), axis=1)
    err = got - xy[nearest]
    assert len(set(nearest.tolist())) == len(dmap)
    assert np.linalg.norm(err - err.mean(axis=0), axis=1).max() < 0.2
    assert max(p.views for p in dmap.plants) >= 3

    # the same points merged one by one (no registration) duplicate the plants
    naive = DetectionMap()
    for k, _, pts, c in _frames(xy, cls, biases):
        for (e, n), ci in zip(pts, c, strict=True):
            naive.add(float(e), float(n), int(ci), 0.8, 0.1, 1.5 * k)
    assert len(naive) > 1.3 * len(dmap)


def test_the_map_is_anchored_on_the_mean_bias_not_the_first_frames():
    xy, cls = _field(2)
    biases = [(1.0, -0.8)] + [(0.0, 0.0)] * 7  # the first frame alone is off
    dmap = DetectionMap()
    seen = _fly(dmap, xy, cls, biases)
    got = dmap.positions()
    nearest = np.argmin(np.linalg.norm(got[:, None] - xy[None], axis=2), axis=1)
    common = (got - xy[nearest]).mean(axis=0)
    # anchored on the first frame the map would be 1.28 m off; on the mean, 1/8 of it
    assert np.linalg.norm(common) < 0.3
    assert len(dmap) == int(seen.sum())
    assert all(p.sigma_m >= dmap.anchor_sigma_m for p in dmap.plants)
    assert dmap.anchor_sigma_m == pytest.approx(1.5 / np.sqrt(1 + 10.5 / 60))


def test_a_positive_is_confirmed_only_with_enough_evidence():
    weak = CONFIRM_EVIDENCE * 0.6
    dmap = DetectionMap()
    first = dmap.add_frame(np.array([0.0, 3.5]), np.array([0.0, 0.0]), np.array([1, 0]),
                           np.array([weak, 0.9]), np.array([0.1, 0.1]), 0.0)
    assert first[0].class_name == "diseased" and not first[0].positive
    assert dmap.positives() == []
    again = dmap.add_frame(np.array([0.05, 3.5]), np.array([0.02, 0.0]), np.array([1, 0]),
                           np.array([weak, 0.9]), np.array([0.1, 0.1]), 1.5)
    assert again[0] is first[0] and again[0].views == 2
    assert [p.id for p in dmap.positives()] == [first[0].id]
    with pytest.raises(ValueError):
        dmap.add_frame(np.array([np.nan]), np.array([0.0]), np.array([1]), np.array([0.5]),
                       np.array([0.1]), 3.0)


def test_a_cut_view_joins_a_mapped_plant_but_starts_one_only_with_a_second_view():
    dmap = DetectionMap()
    one = np.ones(1)
    whole = dmap.add_frame(np.array([0.0]), np.array([0.0]), np.array([0]), 0.9 * one,
                           0.1 * one, 0.0)
    # a diseased view from a box cut by the frame edge, 0.3 m off (its centre estimated)
    joined = dmap.add_frame(np.array([0.3, 3.5]), np.array([0.0, 0.0]), np.array([1, 1]),
                            np.array([0.9, 0.9]), np.array([0.3, 0.3]), 1.5,
                            cut=np.array([True, True]))
    assert joined[0] is whole[0] and whole[0].views == 2
    assert joined[1] is None and len(dmap) == 1  # alone: waits, maps nothing
    # the same frame's cut views never confirm each other; another frame's does
    again = dmap.add_frame(np.array([3.4]), np.array([0.1]), np.array([2]), 0.8 * one,
                           0.3 * one, 3.0, cut=np.array([True]))
    assert again[0] is not None and again[0].views == 2 and len(dmap) == 2
    assert again[0].positive
    assert np.hypot(again[0].east - 3.45, again[0].north - 0.05) < 0.1


def test_refine_keeps_a_wandering_flight_rigid_and_anchored_on_its_bias():
    xy, cls = _field(3)
    # 1.9 m of wander over the flight, then back: the map's shape must not follow it
    biases = [(0.25 * k, -0.12 * k) for k in range(4)] + [(0.25 * (7 - k), -0.12 * (7 - k))
                                                           for k in range(4, 8)]
    dmap = DetectionMap()
    seen = _fly(dmap, xy, cls, biases)
    assert dmap.refine() == 0  # one entry per plant already: nothing to fold
    got = dmap.positions()
    assert len(got) == int(seen.sum())
    nearest = np.argmin(np.linalg.norm(got[:, None] - xy[None], axis=2), axis=1)
    err = got - xy[nearest]
    assert len(set(nearest.tolist())) == len(got)
    assert np.linalg.norm(err - err.mean(axis=0), axis=1).max() < 0.15
    # no reference but the GPS: the map sits within the bias's own spread of the truth
    mean_bias = np.asarray(biases).mean(axis=0)
    assert np.linalg.norm(err.mean(axis=0)) <= np.linalg.norm(mean_bias) + 0.2
    assert [p.id for p in dmap.positives()] == [p.id for p in dmap.plants if p.positive]


def test_the_refined_map_sits_at_the_flight_mean_pose_error_whatever_the_last_frames():
    """The map may be no farther off than the flight's mean pose error. The filter errs
    most at the route's ends (the turn for home: 5.9 m on a held-out field); the smoother's
    prior alone weights the end frames ~20x an inner one, which put such maps 1.2-1.3x
    the mean pose error off."""
    xy, cls = _field()
    biases = [(0.3, -0.2)] * 5 + [(1.2, 0.2), (2.0, 0.6), (2.8, 1.0)]  # the last frames off
    dmap = DetectionMap()
    _fly(dmap, xy, cls, biases)
    dmap.refine()
    got = dmap.positions()
    nearest = np.argmin(np.linalg.norm(got[:, None] - xy[None], axis=2), axis=1)
    offset = (got - xy[nearest]).mean(axis=0)
    mean_pose_error = np.mean(biases, axis=0)
    np.testing.assert_allclose(offset, mean_pose_error, atol=0.1)


def test_a_dense_planting_maps_one_entry_per_plant():
    """A 2.5 m x 0.7 m block (common in Brazil), the simulator's 0.15 m jitter, 0.1 m of
    noise per view: one entry per plant seen, every positive, no duplicate; gates scaled
    down with the spacing (0.33 m) instead of capped by it split the plants."""
    rng = np.random.default_rng(1)
    e, n = np.meshgrid(np.arange(4) * 2.5, np.arange(37) * 0.7, indexing="ij")
    xy = np.column_stack([e.ravel(), n.ravel()]) + rng.normal(0, 0.15, (148, 2))
    cls = np.where(np.arange(len(xy)) % 5 == 2, 1, 0)

    def fly(dmap):
        seen_any = np.zeros(len(xy), bool)
        starts = list(np.arange(0.0, 24.0, 3.0))
        for k, start in enumerate(starts + starts[::-1]):
            seen = (xy[:, 1] >= start) & (xy[:, 1] < start + 6.0)
            seen_any |= seen
            pts = xy[seen] + [0.06 * k, -0.04 * k] + rng.normal(0, 0.1, (int(seen.sum()), 2))
            dmap.add_frame(pts[:, 0], pts[:, 1], cls[seen], np.full(len(pts), 0.8),
                           np.full(len(pts), 0.1), 1.5 * k)
        dmap.refine()
        return dmap, seen_any

    dense, seen = fly(DetectionMap(plant_spacing_m=0.7))
    assert len(dense) == int(seen.sum())
    assert len(dense.positives()) == int((cls[seen] == 1).sum())
    # one to one within half the spacing, the map's common offset removed: every plant
    shape = score_map(dense.positions(), xy[seen], match_radius(0.7))["shape"]
    assert (shape["recall"], shape["precision"], shape["error_median_m"] < 0.1) == (1, 1, True)
    scaled, _ = fly(DetectionMap(gate_m=0.33))
    assert len(scaled) > int(seen.sum())

"""The map's honest score (SPEC "Real inputs"): one to one within min(1 m, spacing / 2),
duplicates false positives, the common offset and the shape score beside it."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from aqr_field.perception.scoring import map_offset, match_radius, score_map, score_positions


def _best_matching(det: np.ndarray, tru: np.ndarray, r: float) -> tuple[int, float]:
    """Brute force: the most pairs within ``r``, then the least total distance."""
    best = (0, 0.0)
    d = np.linalg.norm(det[:, None] - tru[None], axis=2)
    for perm in itertools.permutations(range(len(tru)), len(det)) if len(det) <= len(tru) else ():
        pairs = [(i, j) for i, j in enumerate(perm) if d[i, j] <= r]
        key = (len(pairs), -sum(d[i, j] for i, j in pairs))
        if key > (best[0], -best[1]):
            best = (len(pairs), -key[1])
    return best


def test_match_radius_is_half_the_spacing_at_most_one_metre():
    assert match_radius(1.5) == 0.75
    assert match_radius(0.7) == 0.35
    assert match_radius(3.0) == 1.0


def test_a_duplicate_is_a_false_positive():
    truth = np.array([[0.0, 0.0], [1.5, 0.0]])
    mapped = np.array([[0.1, 0.0], [-0.1, 0.1], [1.5, 0.2]])  # plant 0 mapped twice
    s = score_positions(mapped, truth, match_radius(1.5))
    assert (s.matched, s.detected, s.duplicates) == (2, 3, 1)
    assert s.precision == pytest.approx(2 / 3)  # a many-to-one scorer says 3 / 3
    assert s.recall == 1.0


def test_a_map_one_plant_off_is_not_a_hit():
    # sparse positives (every fourth plant of a row) mapped on the healthy neighbour 1.5 m
    # along: a 2 m tolerance counts them all; the capture drone would frame the neighbour
    truth = np.column_stack([np.arange(10) * 6.0, np.zeros(10)])
    mapped = truth + [0.0, 1.5]
    assert score_positions(mapped, truth, 2.0).recall == 1.0
    s = score_positions(mapped, truth, match_radius(1.5))
    assert (s.matched, s.recall, s.precision) == (0, 0.0, 0.0)
    out = score_map(mapped, truth, match_radius(1.5))
    assert out["offset_m"] == pytest.approx(1.5) and out["shape"]["recall"] == 1.0


def test_one_to_one_agrees_with_brute_force_on_random_maps():
    rng = np.random.default_rng(3)
    for _ in range(30):
        tru = rng.uniform(0, 4, (6, 2))
        det = np.vstack([tru[:4] + rng.normal(0, 0.3, (4, 2)), rng.uniform(0, 4, (1, 2))])
        s = score_positions(det, tru, 0.5)
        pairs, total = _best_matching(det, tru, 0.5)
        assert s.matched == pairs
        assert s.errors_m.sum() == pytest.approx(total)


def test_offset_and_shape_on_a_lattice():
    # a 10 x 20 lattice (3.5 m x 1.5 m), jittered; the map is the truth moved by (1.2, -0.5)
    # m with 0.05 m of noise: the offset is found (not the lattice alias 0.3 m off), the
    # absolute score misses almost everything, the shape score finds everything
    rng = np.random.default_rng(0)
    u, v = np.meshgrid(np.arange(10) * 3.5, np.arange(20) * 1.5)
    truth = np.column_stack([u.ravel(), v.ravel()]) + rng.normal(0, 0.15, (200, 2))
    shift = np.array([1.2, -0.5])
    mapped = truth + shift + rng.normal(0, 0.05, truth.shape)
    np.testing.assert_allclose(map_offset(mapped, truth, 0.75), shift, atol=0.03)
    out = score_map(mapped, truth, 0.75)
    assert out["offset_m"] == pytest.approx(float(np.hypot(*shift)), abs=0.03)
    assert out["recall"] < 0.2
    assert out["shape"]["recall"] == 1.0 and out["shape"]["precision"] == 1.0
    assert out["shape"]["error_median_m"] < 0.1

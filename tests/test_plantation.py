"""Plantation generator against Table I, the contagion model and an independent geodesy path."""

from __future__ import annotations

import json

import numpy as np
import pymap3d
import pytest

from sim_backend.plantation import (
    DEAD,
    DISEASED,
    STAGE_PROBABILITIES,
    STAGES,
    PlantMapError,
    _grid_pairs,
    _spread_contagion,
    from_geojson,
    generate_plantation,
)

N_SEEDS = 200


def test_layout_default_field():
    p = generate_plantation(0)
    assert len(p) == 1500 and (p.width_m, p.length_m) == (105.0, 75.0)
    # rows 3.5 m apart, plants 1.5 m apart, jitter sigma 0.15 m
    grid_u = 1.75 + 3.5 * p.row_index
    grid_v = 0.75 + 1.5 * p.plant_index
    du, dv = p.x_m - grid_u, p.y_m - grid_v
    assert abs(du.std() - 0.15) < 0.01 and abs(dv.std() - 0.15) < 0.01
    assert abs(du.mean()) < 0.02 and abs(dv.mean()) < 0.02


def test_field_size_derives_rows_and_plants():
    p = generate_plantation(1, width_m=40.0, length_m=20.0)
    assert p.row_index.max() + 1 == 11 and p.plant_index.max() + 1 == 13
    assert (p.x_m > 0).all() and (p.x_m < 40).all() and (p.y_m > 0).all() and (p.y_m < 20).all()


def test_seed_reproduces():
    a, b = generate_plantation(7), generate_plantation(np.random.default_rng(7))
    assert np.array_equal(a.x_m, b.x_m) and np.array_equal(a.stage, b.stage)
    assert not np.array_equal(a.stage, generate_plantation(8).stage)


def test_stage_frequencies_match_table_i_before_contagion():
    stages = np.concatenate([generate_plantation(s, contagion_p=0.0).stage for s in range(N_SEEDS)])
    freq = np.bincount(stages, minlength=7) / stages.size
    sd = np.sqrt(STAGE_PROBABILITIES * (1 - STAGE_PROBABILITIES) / stages.size)
    assert np.all(np.abs(freq - STAGE_PROBABILITIES) < 4 * sd), (freq, STAGE_PROBABILITIES)


def test_contagion_raises_diseased_share_as_the_model_predicts():
    """Each initially diseased plant infects each neighbour with p=0.25, once."""
    rows, per_row = 30, 50
    degree = np.bincount(_grid_pairs(rows, per_row).ravel(), minlength=rows * per_row)
    p_d, p_healthy = STAGE_PROBABILITIES[DISEASED], STAGE_PROBABILITIES[:DISEASED].sum()
    # P(final diseased) = p_d + P(healthy) * (1 - (1 - 0.25 p_d) ** degree)
    expected = p_d + p_healthy * (1 - (1 - 0.25 * p_d) ** degree)
    stages = np.stack([generate_plantation(s).stage for s in range(N_SEEDS)])
    got = (stages == DISEASED).mean()
    sd = np.sqrt(expected.mean() * (1 - expected.mean()) / stages.size) * 2  # clustered
    assert abs(got - expected.mean()) < 4 * sd, (got, expected.mean())
    assert abs((stages == DEAD).mean() - STAGE_PROBABILITIES[DEAD]) < 0.003  # dead never spreads
    # spatial clustering: a diseased plant's row neighbour is diseased far more often
    d = stages.reshape(N_SEEDS, rows, per_row) == DISEASED
    cond = (d[:, :, :-1] & d[:, :, 1:]).sum() / d[:, :, :-1].sum()
    assert cond > 2 * got


def test_contagion_mechanics_on_a_hand_made_row():
    # 0-1-2-3-4 in one row; plant 1 diseased, plant 3 dead
    stage = np.array([2, DISEASED, 2, DEAD, 2], dtype=np.int8)
    pairs = _grid_pairs(1, 5)
    out = _spread_contagion(stage, pairs, 1.0, np.random.default_rng(0))
    # neighbours 0 and 2 infected; 3 stays dead; 4 untouched (no chaining through 2)
    assert out.tolist() == [DISEASED, DISEASED, DISEASED, DEAD, 2]
    assert _spread_contagion(stage, pairs, 0.0, np.random.default_rng(0)).tolist() == stage.tolist()


def test_sizes_by_stage():
    p = generate_plantation(3)
    mature = p.height_m[p.stage == STAGES.index("mature")]
    seedling = p.height_m[p.stage == STAGES.index("seedling")]
    assert 1.4 < mature.mean() < 2.2 and seedling.max() < mature.min()
    assert (p.canopy_radius_m > 0).all() and (p.canopy_radius_m < 1.0).all()


def test_query_radius_matches_brute_force():
    p = generate_plantation(4)
    rng = np.random.default_rng(0)
    for _ in range(50):
        x, y, r = rng.uniform(0, 105), rng.uniform(0, 75), rng.uniform(0.5, 20)
        brute = np.flatnonzero(np.hypot(p.x_m - x, p.y_m - y) <= r)
        assert np.array_equal(p.query_radius(x, y, r), brute)


def test_in_enu_rotates_by_heading():
    p = generate_plantation(5, rows=3, plants_per_row=4)
    assert p.in_enu(0.0) is p
    q = p.in_enu(90.0)  # rows run east: v -> east, u -> south
    assert np.allclose(q.x_m, p.y_m) and np.allclose(q.y_m, -p.x_m)
    assert np.allclose(np.hypot(q.x_m, q.y_m), np.hypot(p.x_m, p.y_m))


def test_foci_concentrate_positives_and_stay_random():
    foci = [(20.0, 20.0, 8.0), (80.0, 55.0, 6.0)]
    ps = [generate_plantation(s, foci=foci) for s in range(40)]
    near = np.concatenate([np.hypot(p.x_m - 20, p.y_m - 20) < 8 for p in ps])
    pos = np.concatenate([p.positive for p in ps])
    far = np.concatenate(
        [(np.hypot(p.x_m - 20, p.y_m - 20) > 25) & (np.hypot(p.x_m - 80, p.y_m - 55) > 25)
         for p in ps]
    )
    assert pos[near].mean() > 4 * pos[far].mean()
    assert not np.array_equal(ps[0].stage, ps[1].stage)


def _write_map(path, origin, points):
    lat0, lon0 = origin
    feats = []
    for u, v, status in points:
        lat, lon, _ = pymap3d.enu2geodetic(u, v, 0.0, lat0, lon0, 0.0)
        feats.append(
            {"type": "Feature", "geometry": {"type": "Point", "coordinates": [lon, lat]},
             "properties": {"status": status}}
        )
    path.write_text(json.dumps({"type": "FeatureCollection", "features": feats}))


def test_from_geojson_places_plants_and_keeps_mapped_statuses(tmp_path):
    origin = (-21.23, -47.81)
    pts = [(1.75 + 3.5 * r, 0.75 + 1.5 * j, "healthy") for r in range(4) for j in range(6)]
    pts[7] = (pts[7][0], pts[7][1], "diseased")
    pts[20] = (pts[20][0], pts[20][1], "dead")
    path = tmp_path / "map.geojson"
    _write_map(path, origin, pts)
    p = from_geojson(path, *origin, width_m=14.0, length_m=9.0, rng_or_seed=0, contagion_p=0.0)
    assert np.allclose(p.x_m, [q[0] for q in pts], atol=1e-3)
    assert np.allclose(p.y_m, [q[1] for q in pts], atol=1e-3)
    assert p.stage[7] == DISEASED and p.stage[20] == DEAD and p.positive.sum() == 2
    # with certain contagion, plant 7's four grid neighbours fall sick
    q = from_geojson(path, *origin, width_m=14.0, length_m=9.0, rng_or_seed=0, contagion_p=1.0)
    assert set(np.flatnonzero(q.stage == DISEASED)) == {1, 6, 7, 8, 13}


@pytest.mark.parametrize(
    "doc, fragment",
    [
        ("not json", "not JSON"),
        ({"type": "Feature"}, "FeatureCollection"),
        ({"type": "FeatureCollection", "features": []}, "non-empty"),
        ({"type": "FeatureCollection", "features": [{"geometry": {"type": "LineString"}}]},
         "features[0].geometry must be a Point"),
        ({"type": "FeatureCollection", "features": [
            {"geometry": {"type": "Point", "coordinates": [-47.81, -21.23]}, "properties": {}}]},
         "status is missing"),
        ({"type": "FeatureCollection", "features": [
            {"geometry": {"type": "Point", "coordinates": [-47.81, -21.23]},
             "properties": {"status": "purple"}}]},
         "'purple' is not one of"),
        ({"type": "FeatureCollection", "features": [
            {"geometry": {"type": "Point", "coordinates": [-47.9, -21.23]},
             "properties": {"status": "dead"}}]},
         "outside the field"),
    ],
)
def test_from_geojson_refuses_bad_maps_in_one_line(tmp_path, doc, fragment):
    path = tmp_path / "bad.geojson"
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    with pytest.raises(PlantMapError) as err:
        from_geojson(path, -21.23, -47.81)
    assert fragment in str(err.value) and "\n" not in str(err.value)
    assert isinstance(err.value, ValueError)


def test_from_geojson_missing_file(tmp_path):
    with pytest.raises(PlantMapError, match="file not found"):
        from_geojson(tmp_path / "nope.geojson", 0.0, 0.0)

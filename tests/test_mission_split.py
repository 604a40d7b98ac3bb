"""A flight's dataset splits by place: every frame of a plant in one split, a field's cells
in the same split flight after flight (no plant trained on and validated on)."""

from __future__ import annotations

import json
from collections import defaultdict

import numpy as np
from exec_support import fly, plant_disease_under_region, write_small_mission

from aqr_field.dataset.layout import place_split
from aqr_field.field.geo import GridMap
from aqr_field.mission import load_mission


def test_every_frame_of_a_visited_plant_is_in_one_split(tmp_path):
    path = write_small_mission(tmp_path, policy="planner", scout_steps=25)
    fly(path, tmp_path / "run",
        setup=lambda fleet, m: plant_disease_under_region(fleet, m, 4.0))
    splits = defaultdict(set)
    records = [json.loads(x) for x in
               (tmp_path / "run" / "dataset" / "index.jsonl").read_text().splitlines()]
    for r in records:
        plant = r["frame_id"].split("-")[1]  # visit-m00012, orbit-m00012-w03
        splits[plant].add(r["split"])
        assert r["split_by"] == "caller"
    assert len(splits) >= 3 and len(records) >= 20
    assert all(len(s) == 1 for s in splits.values()), dict(splits)
    grid = load_mission(path).grid_map()
    visits = [json.loads(x) for x in (tmp_path / "run" / "journal.jsonl").read_text().splitlines()
              if '"visit_start"' in x]
    for v in visits:  # the split is the visited plant's place's
        e, n = v["mapped"]["enu"]
        assert splits[f"m{v['plant']:05d}"] == {place_split(grid, e, n, 0.2)}


def test_a_fields_cells_keep_their_split_and_about_val_frac_are_val():
    grid = GridMap.from_bounds(-20.5400, -47.4010, -20.5393, -47.4000, cols=10, rows=10)
    centres = [grid.cell_center_enu(c, r) for c in range(10) for r in range(10)]
    first = [place_split(grid, float(e), float(n), 0.2) for e, n in centres]
    rng = np.random.default_rng(0)
    # anywhere inside a cell (another flight's plant position) gives the cell's split
    for (e, n), split in zip(centres, first, strict=True):
        de, dn = rng.uniform(-0.45, 0.45, 2) * (grid.cell_width_m, grid.cell_length_m)
        assert place_split(grid, float(e + de), float(n + dn), 0.2) == split
    assert 10 <= first.count("val") <= 30
    other = GridMap.from_bounds(-20.6400, -47.4010, -20.6393, -47.4000, cols=10, rows=10)
    assert [place_split(other, float(e), float(n), 0.2)
            for e, n in (other.cell_center_enu(c, r) for c in range(10) for r in range(10))
            ] != first  # another field draws its own

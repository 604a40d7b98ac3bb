"""Field memory: past flights' detections.geojson -> training foci (`aqr-fly train --history`)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from aqr_field.cli import main
from aqr_field.errors import ConfigError
from aqr_field.mission import load_mission
from aqr_field.training.field_history import foci_from_points, history_foci, read_detections

MISSION = Path(__file__).resolve().parents[1] / "missions" / "demo.yaml"
FOCI = [(70.0, 55.0), (25.0, 20.0)]  # field-frame metres in the demo's 104 m x 78 m field


def flight_folder(root: Path, seed: int = 0) -> Path:
    """A flight's run folder as the scout writes it: mission.yaml + detections.geojson.

    Diseased/dead points gather (sigma 4 m) around FOCI over a thin uniform background;
    healthy detections lie everywhere and must not count.
    """
    rng = np.random.default_rng(seed)
    grid = load_mission(MISSION).grid_map()
    pts = [rng.normal(f, 4.0, (40, 2)) for f in FOCI]
    pts.append(rng.uniform((0, 0), (grid.width_m, grid.length_m), (30, 2)))
    healthy = rng.uniform((0, 0), (grid.width_m, grid.length_m), (200, 2))
    uv = np.concatenate([*pts, healthy])
    classes = ["diseased"] * 60 + ["dead"] * 50 + ["healthy"] * 200
    e, n = grid.field_to_enu(uv[:, 0], uv[:, 1])
    lat, lon, _ = grid.enu_to_geodetic(np.asarray(e), np.asarray(n))
    features = [
        {"type": "Feature", "geometry": {"type": "Point", "coordinates": [float(x), float(y)]},
         "properties": {"class": c, "confidence": 0.9, "views": 2, "sigma_m": 1.2}}
        for x, y, c in zip(lon, lat, classes, strict=True)
    ]
    run = root / f"flight{seed}"
    run.mkdir(parents=True)
    shutil.copyfile(MISSION, run / "mission.yaml")
    (run / "detections.geojson").write_text(
        json.dumps({"type": "FeatureCollection", "features": features}))
    return run


def test_foci_from_two_flights_sit_on_the_true_foci(tmp_path):
    runs = [flight_folder(tmp_path, s) for s in (0, 1)]
    foci = history_foci(runs)
    assert len(foci) == 2
    for fu, fv in FOCI:
        nearest = min(np.hypot(u - fu, v - fv) for u, v, _ in foci)
        assert nearest < 2.0
    assert all(4.0 <= r <= 15.0 for *_, r in foci)


def test_foci_from_points_without_a_dense_area_is_empty_and_cut_to_the_field():
    rng = np.random.default_rng(0)
    uniform = rng.uniform((0, 0), (100, 80), (400, 2))
    assert len(foci_from_points(uniform, 100, 80)) <= 1  # chance clumps, no real focus
    outside = np.full((50, 2), -30.0)
    assert foci_from_points(outside, 100, 80) == []


def test_train_history_puts_the_foci_in_the_run_config(tmp_path):
    runs = [flight_folder(tmp_path / "h", s) for s in (0, 1)]
    out = tmp_path / "train"
    code = main(["train", "--episodes", "2", "--seed", "0", "--quiet", "--out", str(out),
                 "--config", str(_tiny_config(tmp_path)), "--history", *map(str, runs)])
    assert code == 0
    config = json.loads((out / "config.json").read_text())
    grid = load_mission(MISSION).grid_map()
    assert config["field_width_m"] == pytest.approx(grid.width_m)
    assert sorted(round(f[0]) for f in config["foci"]) == pytest.approx([25, 70], abs=2)
    assert "--history" in (out / "command.txt").read_text()


def _tiny_config(tmp_path: Path) -> Path:
    path = tmp_path / "tiny.yaml"
    path.write_text("capture_dqn: false\nscout_steps: 20\ncapture_steps: 5\n")
    return path


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.update(type="Feature"), "not a GeoJSON FeatureCollection"),
        (lambda d: d["features"][3]["properties"].update({"class": "sick"}),
         "features[3].properties.class: 'sick' is not one of"),
        (lambda d: d["features"][0]["geometry"].update(coordinates=[1.0]),
         "features[0].geometry.coordinates: expected [lon, lat]"),
        (lambda d: d["features"][1]["geometry"].update(coordinates=[200.0, 10.0]),
         "features[1].geometry.coordinates: [200.0, 10.0] is not [lon, lat]"),
    ],
)
def test_bad_detection_maps_are_refused_with_the_feature_named(tmp_path, edit, message):
    run = flight_folder(tmp_path)
    doc = json.loads((run / "detections.geojson").read_text())
    edit(doc)
    (run / "detections.geojson").write_text(json.dumps(doc))
    with pytest.raises(ConfigError) as err:
        read_detections(run / "detections.geojson")
    assert message in str(err.value) and "\n" not in str(err.value)


def test_history_without_a_flight_folder_is_one_line_exit_2(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    code = main(["train", "--episodes", "1", "--out", str(tmp_path / "t"),
                 "--history", str(tmp_path / "empty")])
    err = capsys.readouterr().err
    assert code == 2 and "no mission.yaml" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "t").exists()


def test_prior_metrics_count_positives_in_the_top_cells():
    from aqr_field.policy.qtable import ScoutQTable
    from aqr_field.training.route_eval import prior_metrics
    from sim_backend.plantation import generate_plantation

    p = generate_plantation(3)  # 105 m x 75 m: cells 10.5 m x 7.5 m
    values = np.zeros((100, 5))
    top = [(0, 0), (1, 0), (7, 7), (8, 7), (7, 8)]  # two corner cells, three far away
    for c, r in top:
        values[r * 10 + c] = 1.0
    pos = p.positive
    col = (p.x_m[pos] // 10.5).astype(int)
    row = (p.y_m[pos] // 7.5).astype(int)
    want = np.mean([(int(c), int(r)) in set(top) for c, r in zip(col, row, strict=True)])
    got = prior_metrics(ScoutQTable(values), [p], foci=[(80.0, 57.0, 5.0), (50.0, 5.0, 5.0)],
                        k=5)
    assert got["prior_positive_share"] == pytest.approx(want)
    assert got["prior_enrichment"] == pytest.approx(want / 0.05)
    assert got["prior_foci_found"] == 0.5  # (80, 57) lies in cell (7, 7); (50, 5) in (4, 0)
    assert got["prior_corner_cells"] == 2

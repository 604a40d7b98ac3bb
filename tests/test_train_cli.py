"""``aqr-fly train`` end to end: the run folder contract and one-line refusals."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from aqr_field.cli import main
from aqr_field.policy.capture_net import CaptureNet
from aqr_field.policy.qtable import ScoutQTable


def test_train_writes_the_run_folder(tmp_path, capsys):
    out = tmp_path / "run"
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("checkpoint_every: 10\ndqn_learning_starts: 100\n")
    rc = main(["train", "--episodes", "20", "--seed", "3", "--out", str(out),
               "--config", str(cfg), "--quiet"])
    assert rc == 0
    table = ScoutQTable.load(out / "qtable.json")
    assert table.values.shape == (100, 5) and np.abs(table.values).sum() > 0
    arrays = dict(np.load(out / "capture.npz", allow_pickle=False))
    assert sorted(arrays) == sorted(f"fc{i}.{k}" for i in (1, 2, 3) for k in ("weight", "bias"))
    assert all(a.dtype == np.float32 for a in arrays.values())
    CaptureNet.from_npz(out / "capture.npz")
    config = json.loads((out / "config.json").read_text())
    assert config["episodes"] == 20 and config["seed"] == 3 and config["dqn_learning_starts"] == 100
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["episodes"] == 20 and metrics["seed"] == 3 and metrics["seconds"] > 0
    assert 0 < metrics["detection_rate"] <= 1 and "mean_aqr_early" in metrics
    assert (out / "command.txt").read_text().strip() == (
        f"aqr-fly train --episodes 20 --seed 3 --out {out} --config {cfg} --quiet"
    )
    rows = list(csv.DictReader((out / "episodes.csv").open()))
    assert len(rows) == 20 and [int(r["episode"]) for r in rows] == list(range(1, 21))
    for key in ("detection_rate", "positives_found", "dataset_yield", "mean_aqr",
                "mean_intrinsic", "epsilon", "steps"):
        assert key in rows[0]
    assert (out / "plots" / "learning_curves.png").stat().st_size > 10_000
    assert (out / "plots" / "qtable_heatmap.png").stat().st_size > 10_000
    assert ScoutQTable.load(out / "checkpoints" / "ep00010" / "qtable.json")
    assert (out / "checkpoints" / "ep00020" / "capture.npz").exists()


def test_same_seed_same_policy(tmp_path):
    for name in ("a", "b"):
        assert main(["train", "--episodes", "3", "--out", str(tmp_path / name), "--quiet"]) == 0
    a = ScoutQTable.load(tmp_path / "a" / "qtable.json").values
    assert np.array_equal(a, ScoutQTable.load(tmp_path / "b" / "qtable.json").values)


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err and "Traceback" not in err
    return err


def test_refuses_a_non_empty_out_unless_forced(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["train", "--episodes", "2", "--out", str(out), "--quiet"]) == 2
    assert "--force" in _one_line_error(capsys)
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]
    assert main(["train", "--episodes", "2", "--out", str(out), "--quiet", "--force"]) == 0


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("alpah: 0.2\n", "unknown key 'alpah'"),
        ("alpha: fast\n", "alpha:"),
        ("gamma: 1.5\n", "gamma:"),
        ("- 1\n- 2\n", "expected a mapping"),
        ("alpha: [unclosed\n", "not valid YAML"),
        ("plant_map: field.geojson\n", "plant_map: needs --mission"),
    ],
)
def test_bad_config_is_one_line_and_writes_nothing(tmp_path, capsys, text, fragment):
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(text)
    out = tmp_path / "run"
    assert main(["train", "--out", str(out), "--config", str(cfg), "--quiet"]) == 2
    assert fragment in _one_line_error(capsys)
    assert not out.exists()


def test_missing_config_file(tmp_path, capsys):
    assert main(["train", "--out", str(tmp_path / "r"), "--config", str(tmp_path / "no.yaml")]) == 2
    assert "not found" in _one_line_error(capsys)


def test_mission_field_becomes_the_training_field(tmp_path):
    from aqr_field.mission import load_mission

    mission = load_mission("missions/demo.yaml")
    grid = mission.grid_map()
    out = tmp_path / "run"
    assert main(["train", "--episodes", "2", "--out", str(out), "--quiet",
                 "--mission", "missions/demo.yaml"]) == 0
    config = json.loads((out / "config.json").read_text())
    assert config["field_width_m"] == pytest.approx(grid.width_m)
    assert config["field_length_m"] == pytest.approx(grid.length_m)
    assert config["capture_altitude_m"] == mission.altitudes.capture_m


def _plant_map(path, grid, statuses):
    feats = []
    for i, status in enumerate(statuses):
        u, v = 1.75 + 3.5 * (i % 20), 0.75 + 1.5 * (i // 20)
        lat, lon = grid.enu_to_geodetic(*grid.field_to_enu(u, v))[:2]
        feats.append({"type": "Feature", "properties": {"status": status},
                      "geometry": {"type": "Point", "coordinates": [float(lon), float(lat)]}})
    path.write_text(json.dumps({"type": "FeatureCollection", "features": feats}))


def test_trains_on_a_surveyed_plant_map(tmp_path, capsys):
    from aqr_field.mission import load_mission

    grid = load_mission("missions/demo.yaml").grid_map()
    statuses = ["healthy"] * 400
    statuses[45] = statuses[46] = "diseased"
    _plant_map(tmp_path / "field.geojson", grid, statuses)
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("plant_map: field.geojson\n")
    out = tmp_path / "run"
    assert main(["train", "--episodes", "2", "--out", str(out), "--quiet", "--config", str(cfg),
                 "--mission", "missions/demo.yaml"]) == 0
    rows = list(csv.DictReader((out / "episodes.csv").open()))
    assert all(2 <= int(r["n_positive"]) <= 2 + 8 for r in rows)  # the mapped 2 + contagion
    capsys.readouterr()

    statuses[3] = "purple"
    _plant_map(tmp_path / "field.geojson", grid, statuses)
    assert main(["train", "--episodes", "2", "--out", str(tmp_path / "r2"), "--quiet",
                 "--config", str(cfg), "--mission", "missions/demo.yaml"]) == 2
    assert "features[3].properties.status 'purple'" in _one_line_error(capsys)
    assert not (tmp_path / "r2").exists()


def test_interrupted_training_keeps_what_it_learned():
    from aqr_field.training.config import TrainConfig
    from aqr_field.training.run import train

    def stop_at_4(record):
        if record.episode == 4:
            raise KeyboardInterrupt

    result = train(TrainConfig(episodes=50, capture_dqn=False), on_episode=stop_at_4)
    assert result.interrupted and len(result.records) == 4
    assert result.qtable.metadata["episodes"] == 4

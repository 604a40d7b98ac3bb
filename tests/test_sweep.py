"""``aqr-fly sweep``: a tiny grid of real training trials on local Ray, resumed after a kill."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from aqr_field.cli import main
from aqr_field.errors import ConfigError
from aqr_field.sweep.code_version import code_version, sources_hash
from aqr_field.sweep.runner import RESULT_FILE, run_sweep
from aqr_field.sweep.spec import load_sweep
from aqr_field.training.config import TrainConfig
from aqr_field.training.run import train

ray = pytest.importorskip("ray")
ROOT = Path(__file__).resolve().parents[1]

# 4 trials of 4 episodes on a 6-row field: seconds each, but the real training loop
TINY = {
    "name": "tiny",
    "kind": "train",
    "params": {"episodes": 4, "field_rows": 6, "plants_per_row": 12, "scout_steps": 20,
               "capture_steps": 12, "capture_dqn": False},
    "grid": {
        "arm": {"random": {}, "spiral": {"capture_baseline": "spiral"}},
        "seed": [0, 1],
    },
    "report": {"baseline": "random",
               "plots": [{"kind": "bar", "metric": "converged_mean_aqr"},
                         {"kind": "curve", "column": "mean_aqr", "window": 2}]},
}


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def _write(tmp_path, doc) -> str:
    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return str(path)


def test_tiny_sweep_runs_every_trial_and_resumes_only_the_unfinished(tmp_path, local_ray, capsys):
    path = _write(tmp_path, TINY)
    out = tmp_path / "out"
    assert main(["sweep", path, "--out", str(out)]) == 0
    ids = ["arm=random,seed=0", "arm=random,seed=1", "arm=spiral,seed=0", "arm=spiral,seed=1"]
    with open(out / "trials.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["trial"] for r in rows] == ids

    # a trial's numbers are the training loop's own: rerun one in this process
    config = TrainConfig(**{**TINY["params"], "seed": 1, "capture_baseline": "spiral"})
    records = train(config).records
    row = rows[3]
    assert float(row["converged_mean_aqr"]) == pytest.approx(
        sum(r.mean_aqr for r in records) / len(records))
    assert float(row["converged_detection_rate"]) == pytest.approx(
        sum(r.detection_rate for r in records) / len(records))
    # each trial kept its own run folder
    assert (out / ids[0] / "run" / "qtable.json").is_file()
    summary = (out / "summary.md").read_text()
    assert "| spiral | 2 |" in summary
    assert (out / "plots" / "bar_converged_mean_aqr.png").stat().st_size > 1000
    assert (out / "plots" / "curve_episodes_mean_aqr.png").is_file()

    # "killed mid-way": one trial lost its result (and left a half folder behind)
    before = {i: (out / i / RESULT_FILE).read_text() for i in ids}
    (out / ids[2] / RESULT_FILE).unlink()
    (out / ids[2] / "run" / "episodes.csv").write_text("torn")
    ran = []
    spec = load_sweep(path)
    results = run_sweep(spec, out, tmp_path, on_result=lambda r: ran.append((r.trial.id,
                                                                            r.skipped)))
    assert sorted(ran) == sorted([(i, i != ids[2]) for i in ids])
    for i in ids:
        if i != ids[2]:  # untouched: not rerun, not rewritten
            assert (out / i / RESULT_FILE).read_text() == before[i]
    # the rerun trial came out the same (seeded), and its folder is whole again
    again = json.loads((out / ids[2] / RESULT_FILE).read_text())
    assert again["metrics"] == json.loads(before[ids[2]])["metrics"]
    assert (out / ids[2] / "run" / "episodes.csv").read_text().startswith("episode,")
    assert [r.trial.id for r in results] == ids

    # every result records the code it ran on: this checkout's sources and commit
    code = json.loads(before[ids[0]])["code"]
    assert code["sources"] == sources_hash()
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True,
                          text=True, check=False).stdout.strip()
    if head:
        assert code["commit"] == head and isinstance(code["dirty"], bool)
    assert f"code: sources {code['sources'][:12]}" in (out / "summary.md").read_text()

    # a finished trial of other code: refused in one line naming it, nothing runs
    stale = json.loads(before[ids[1]])
    stale["code"] = {**stale["code"], "sources": "0" * 64}
    (out / ids[1] / RESULT_FILE).write_text(json.dumps(stale))
    capsys.readouterr()
    assert main(["sweep", path, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"first {ids[1]}: sources 000000000000" in err[0]
    assert "--code-changed rerun" in err[0]
    assert json.loads((out / ids[1] / RESULT_FILE).read_text())["code"]["sources"] == "0" * 64
    # accept: tabled as it is, not rerun
    assert main(["sweep", path, "--out", str(out), "--report-only", "--code-changed",
                 "accept"]) == 0
    assert "code: sources 000000000000" in (out / "summary.md").read_text()
    # rerun: one line says so, and that trial alone runs again on this code
    ran.clear()
    run_sweep(spec, out, tmp_path, on_code_change="rerun", on_note=ran.append,
              on_result=lambda r: ran.append((r.trial.id, r.skipped)))
    assert ran[0].startswith(f"{ids[1]}: finished on sources 000000000000 (")
    assert ran[0].endswith("), running it again on this code")
    assert sorted(ran[1:]) == sorted([(i, i != ids[1]) for i in ids])
    again = json.loads((out / ids[1] / RESULT_FILE).read_text())
    assert again["code"]["sources"] == sources_hash()
    assert again["metrics"] == json.loads(before[ids[1]])["metrics"]

    # --report-only tables what is finished and starts nothing
    (out / ids[0] / RESULT_FILE).unlink()
    assert main(["sweep", path, "--out", str(out), "--report-only"]) == 0
    with open(out / "trials.csv", newline="") as fh:
        assert [r["trial"] for r in csv.DictReader(fh)] == ids[1:]
    assert not (out / ids[0] / RESULT_FILE).exists()


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"kind": "bake"}, "kind: Input should be"),
        ({"colour": 1}, "unknown key 'colour'"),
        ({"grid": {"seed": []}}, "axis 'seed' has no values"),
        ({"grid": {"arm": {"a b": {}}}}, "cannot name a folder"),
        ({"params": {"episodes": 0}}, "trial arm=random,seed=0: config: episodes:"),
        ({"params": {"alpah": 0.1}}, "unknown key 'alpah'"),
        ({"report": {"group_by": ["colour"]}}, "'colour' is not an axis"),
        ({"kind": "detector-train", "params": {}}, "parameter 'dataset' is required"),
        ({"kind": "fly", "params": {"mission": "m.yaml", "wind_speed": 3}},
         "unknown fly parameter 'wind_speed'"),
    ],
)
def test_bad_sweep_files_are_one_line_errors(tmp_path, capsys, change, message):
    doc = {**TINY, **change}
    assert main(["sweep", _write(tmp_path, doc), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_missing_sweep_file(tmp_path):
    with pytest.raises(ConfigError, match="sweep file not found"):
        load_sweep(tmp_path / "nope.yaml")


def test_code_version_outside_git_is_the_package_version_and_a_hash_of_its_sources(tmp_path):
    package = tmp_path / "aqr_field"  # a copy, not in any git work tree
    shutil.copytree(ROOT / "aqr_field", package, ignore=shutil.ignore_patterns("__pycache__"))
    version = code_version(package)
    assert set(version) == {"package", "sources"}
    assert version["sources"] == sources_hash(ROOT / "aqr_field")
    # one changed byte in one module is another code version; a non-source file is not
    (package / "notes.txt").write_text("not code")
    assert sources_hash(package) == version["sources"]
    target = package / "sweep" / "spec.py"
    target.write_bytes(target.read_bytes() + b"#")
    assert sources_hash(package) != version["sources"]

"""``aqr-fly sweep``: a tiny grid of real training trials on local Ray, resumed after a kill."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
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


def _rows_without_seconds(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return [{k: v for k, v in r.items() if k != "seconds"} for r in csv.DictReader(fh)]


def test_local_runs_the_same_trials_as_ray_in_the_same_folders(tmp_path, local_ray, capsys):
    doc = {**TINY, "grid": {"seed": [0, 1]}, "report": {}}
    path = _write(tmp_path, doc)
    by_ray, by_local = tmp_path / "ray", tmp_path / "local"
    assert main(["sweep", path, "--out", str(by_ray)]) == 0
    assert main(["sweep", path, "--out", str(by_local), "--local", "--cpus", "2"]) == 0
    rows = _rows_without_seconds(by_local / "trials.csv")
    assert [r["trial"] for r in rows] == ["seed=0", "seed=1"]
    # every metric and the code version, column by column, as Ray's run wrote them
    assert rows == _rows_without_seconds(by_ray / "trials.csv")
    for trial in ("seed=0", "seed=1"):
        assert (by_local / trial / "run" / "qtable.json").is_file()
        ray_doc = json.loads((by_ray / trial / RESULT_FILE).read_text())
        local_doc = json.loads((by_local / trial / RESULT_FILE).read_text())
        assert local_doc["metrics"] == ray_doc["metrics"]
        assert local_doc["code"]["sources"] == sources_hash()

    # the same resume: a lost result is the one trial that runs again
    before = (by_local / "seed=0" / RESULT_FILE).read_text()
    (by_local / "seed=1" / RESULT_FILE).unlink()
    ran = []
    run_sweep(load_sweep(path), by_local, tmp_path, local=True,
              on_result=lambda r: ran.append((r.trial.id, r.skipped)))
    assert ran == [("seed=0", True), ("seed=1", False)]
    assert (by_local / "seed=0" / RESULT_FILE).read_text() == before
    assert _rows_without_seconds(by_local / "trials.csv") == rows  # the CLI's table, unchanged
    again = json.loads((by_local / "seed=1" / RESULT_FILE).read_text())
    assert again["metrics"] == json.loads((by_ray / "seed=1" / RESULT_FILE).read_text())["metrics"]


def test_local_reports_a_trial_that_fails_in_one_line(tmp_path, capsys):
    # a mission path that does not exist: the trial's own error, raised in the worker
    doc = {**TINY, "grid": {"seed": [0]}, "report": {},
           "params": {**TINY["params"], "mission": "no_such_mission.yaml"}}
    assert main(["sweep", _write(tmp_path, doc), "--out", str(tmp_path / "o"), "--local"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: trial seed=0 failed: ")
    assert "no_such_mission.yaml" in err[0]
    assert not (tmp_path / "o" / "seed=0" / RESULT_FILE).exists()


def test_local_ray_that_does_not_start_is_one_line_naming_the_setting(tmp_path):
    """A real Ray start that fails: the sweep file gives it under a second, so Ray's wait
    for its GCS (RAY_gcs_server_port_wait_time_s, set from it) runs out at once."""
    doc = {**TINY, "grid": {"seed": [0]}, "report": {}, "ray_start_timeout_s": 0.5}
    code = "import sys; from aqr_field.cli import main; sys.exit(main(sys.argv[1:]))"
    done = subprocess.run([sys.executable, "-c", code, "sweep", _write(tmp_path, doc),
                           "--out", str(tmp_path / "o")], capture_output=True, text=True,
                          check=False, env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0"})
    assert done.returncode == 2
    err = done.stderr.strip().splitlines()
    assert len(err) == 1, done.stderr
    assert err[0].startswith("error: local Ray did not start (")
    assert "ray_start_timeout_s (--ray-start-timeout) is 0.5 s" in err[0]
    assert err[0].endswith("--local")
    assert not (tmp_path / "o" / "seed=0" / RESULT_FILE).exists()


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--local", "--address", "127.0.0.1:1"], "--local runs the trials without Ray: it takes "
                                                  "no --address"),
        (["--ray-start-timeout", "0"], "--ray-start-timeout: must be between 1 and 86400"),
    ],
)
def test_bad_run_flags_are_one_line_errors(tmp_path, capsys, flags, message):
    path = _write(tmp_path, {**TINY, "grid": {"seed": [0]}})
    try:
        status = main(["sweep", path, "--out", str(tmp_path / "o"), *flags])
    except SystemExit as exit_:  # argparse's own refusal
        status = exit_.code
    assert status == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()

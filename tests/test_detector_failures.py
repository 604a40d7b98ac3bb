"""A detector whose output is unusable (inf, NaN): refused by ``check`` and ``package`` on a
rendered frame; forced into a flight, an error the operator sees while the scout flies on."""

from __future__ import annotations

import json

import numpy as np
import pytest
from exec_support import write_small_mission
from test_detector import constant_model, ultralytics_output
from test_scout_camera import _package_with_detector, centre_box_model

import aqr_field.flight.executor as executor_module
import aqr_field.readiness as readiness_module
from aqr_field.cli import main
from aqr_field.flight.journal import read_journal
from aqr_field.perception.detector import OnnxDetector


def inf_model() -> bytes:
    """The right shape, one anchor of infinite confidence (a broken sigmoid)."""
    return constant_model(ultralytics_output([(32, 24, 8, 8, 1, np.inf)], nc=3))


def nan_model() -> bytes:
    return constant_model(np.full((1, 7, 20), np.nan, np.float32))


BAD = {"inf": (inf_model, "inf"), "all-NaN": (nan_model, "NaN")}


@pytest.mark.parametrize("case", BAD)
def test_check_and_package_refuse_a_model_whose_output_is_not_finite(tmp_path, capsys, case):
    model, word = BAD[case]
    mission = write_small_mission(tmp_path, detector="model", detector_model=centre_box_model())
    assert main(["check", str(mission)]) == 0  # the good model passes
    capsys.readouterr()
    _package_with_detector(tmp_path / "policy.aqrpkg", model())
    assert main(["check", str(mission)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not finite" in err[0] and f"({word})" in err[0], err
    (tmp_path / "bad.onnx").write_bytes(model())
    out = tmp_path / "new.aqrpkg"
    assert main(["package", "--qtable", str(tmp_path / "q.json"), "--capture",
                 str(tmp_path / "c.npz"), "--detector", str(tmp_path / "bad.onnx"),
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not finite" in err[0] and "bad.onnx" in err[0], err
    assert not out.exists()


@pytest.mark.parametrize("case", BAD)
def test_a_failing_detector_forced_into_a_flight_is_reported_and_the_scout_flies_on(
    tmp_path, capsys, monkeypatch, case
):
    model, word = BAD[case]
    mission = write_small_mission(
        tmp_path, detector="model", detector_model=centre_box_model(), scout_steps=8,
        camera="{width: 160, height: 90, period_s: 1.0}",
    )
    _package_with_detector(tmp_path / "policy.aqrpkg", model())

    def unchecked(mission, package):  # past every gate: the model flies as it is
        return OnnxDetector(package.detector, conf=mission.scout.confidence)

    monkeypatch.setattr(readiness_module, "load_scout_detector", unchecked)
    monkeypatch.setattr(executor_module, "load_scout_detector", unchecked)
    out = tmp_path / "run"
    code = main(["rehearse", str(mission), "--out", str(out), "--no-images", "--no-report"])
    assert code != 0
    captured = capsys.readouterr()
    shown = [line for line in captured.err.splitlines() if "scout camera failed" in line]
    assert len(shown) == 1 and word in shown[0]
    events = read_journal(out / "journal.jsonl")
    failed = [e for e in events if e["ev"] == "camera_failed"]
    assert len(failed) == 1 and "not finite" in failed[0]["error"] and failed[0]["frames"] == 0
    # the scout flew its whole route on, the run ended, every drone landed in the fence
    assert len([e for e in events if e["ev"] == "scout_step"]) == 8
    assert events[-1]["ev"] == "run_end" and events[-1]["summary"]["errors"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["errors"] == [f"scout camera: {failed[0]['error']}"]
    assert all(v["landed"] and v["inside_fence"] for v in summary["vehicles"].values())
    assert "error" in captured.out and "not finite" in captured.out  # the summary table


def test_an_oracle_sensor_that_dies_is_an_error_of_the_run(tmp_path):
    from exec_support import fly

    def breaking(fleet, mission):
        scout, calls = fleet.vehicles["scout"], []
        real = scout.detect_positives

        def sensor(radius):  # a stand-in defect: the third reading raises
            calls.append(radius)
            if len(calls) == 3:
                raise RuntimeError("stand-in sensor defect")
            return real(radius)

        scout.detect_positives = sensor

    mission = write_small_mission(tmp_path, scout_steps=8, capture_steps=2)
    notes: list[str] = []
    summary, _, _ = fly(mission, tmp_path / "run", setup=breaking, notify=notes.append)
    events = read_journal(tmp_path / "run" / "journal.jsonl")
    failed = [e for e in events if e["ev"] == "sensor_failed"]
    assert len(failed) == 1 and "stand-in sensor defect" in failed[0]["error"]
    assert summary["errors"] == ["scout sensor: RuntimeError: stand-in sensor defect"]
    assert any("sensor failed" in n for n in notes)
    assert len([e for e in events if e["ev"] == "scout_step"]) == 8

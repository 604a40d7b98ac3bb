"""A tiny detector training run: its ONNX export loads in onnxruntime and agrees with torch."""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import onnxruntime as ort
import pytest
import torch

from aqr_field.cli import main
from aqr_field.dataset.frames import list_frames
from aqr_field.dataset.scout_frames import generate_scout_frames
from aqr_field.perception.detector import OnnxDetector, letterbox
from aqr_field.training.detector_data import centernet_targets, input_size_for, load_frame
from aqr_field.training.detector_net import STRIDE, UltralyticsHead
from aqr_field.training.detector_train import DetectorConfig, export_onnx, train_detector


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("scout") / "set"
    generate_scout_frames(out, 2, frames_per_field=3, seed=1, width_px=160, height_px=90)
    return out


def test_export_loads_in_onnxruntime_and_matches_torch(tiny_set):
    size = input_size_for(160)
    assert size == (160, 96)
    config = DetectorConfig(epochs=1, imgsz=160, input_size=size, batch=2, warmup_frac=0.5)
    result = train_detector(list_frames([tiny_set], "train"), list_frames([tiny_set], "val"),
                            config)
    model = export_onnx(result.net, size, {"params": 1})
    detector = OnnxDetector(model)
    assert detector.input_size == size
    assert detector.names == {0: "healthy", 1: "diseased", 2: "dead"}
    assert detector.num_anchors == (160 // STRIDE) * (96 // STRIDE)

    image = load_frame(list_frames([tiny_set], "val")[0], size)[0][None]
    with torch.no_grad():
        expected = UltralyticsHead(result.net.eval())(torch.from_numpy(image)).numpy()
    session = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
    got = session.run(None, {"images": image})[0]
    assert got.shape == expected.shape == (1, 7, detector.num_anchors)
    np.testing.assert_allclose(got[0, :4], expected[0, :4], rtol=1e-4, atol=1e-3)
    # scores are the heatmap at its 3x3 peaks: where both runtimes see a peak, the same
    both = (got[0, 4:] > 0) & (expected[0, 4:] > 0)
    assert both.sum() > 0
    np.testing.assert_allclose(got[0, 4:][both], expected[0, 4:][both], rtol=1e-4, atol=1e-6)
    assert ((got[0, 4:] > 0) != (expected[0, 4:] > 0)).mean() < 0.01


def test_detector_train_cli_writes_model_and_run_folder(tiny_set, tmp_path, capsys):
    out, run_dir = tmp_path / "det.onnx", tmp_path / "run"
    code = main(["detector", "train", str(tiny_set), "--out", str(out), "--epochs", "1",
                 "--imgsz", "160", "--batch", "2", "--run-dir", str(run_dir), "--quiet"])
    assert code == 0
    assert OnnxDetector(out).input_size == (160, 96)
    rows = list(csv.DictReader((run_dir / "epochs.csv").open()))
    assert [r["epoch"] for r in rows] == ["1"]
    assert (run_dir / "plots" / "detector_curves.png").stat().st_size > 1000
    assert "aqr-fly detector train" in (run_dir / "command.txt").read_text()
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["params"] > 100_000
    # refuses to overwrite the model without --force, with one line
    capsys.readouterr()
    assert main(["detector", "train", str(tiny_set), "--out", str(out), "--quiet"]) == 2
    assert capsys.readouterr().err.count("\n") == 1
    # and eval scores it
    assert main(["detector", "eval", str(out), str(tiny_set), "--json"]) == 0
    scores = json.loads(capsys.readouterr().out)
    assert scores["frames"] == 3 and set(scores["classes"]) == {"healthy", "diseased", "dead"}


def test_centernet_targets_peak_at_box_centres():
    xyxy = np.array([[8.0, 8.0, 40.0, 24.0]])  # 4 x 2 cells, centre (3, 2)
    heat, box, mask = centernet_targets(xyxy, np.array([2]), (8, 6), STRIDE)
    assert heat[2].max() == 1.0 and np.argwhere(heat[2] == 1.0).tolist() == [[2, 3]]
    assert heat[:2].max() == 0.0
    assert mask.sum() == 1 and mask[2, 3]
    np.testing.assert_allclose(box[:, 2, 3], [0.0, 0.0, np.log(4), np.log(2)])


def test_letterbox_is_shared_by_training_and_flight(tiny_set):
    frame = list_frames([tiny_set], "train")[0]
    tensor, xyxy, _ = load_frame(frame, (160, 96))
    flight, scale, pad = letterbox(cv2.imread(str(frame.image)), (160, 96))
    np.testing.assert_array_equal(tensor, flight[0])
    assert pad == (0, 3) and scale == 1.0
    assert (xyxy[:, [1, 3]] >= 3 - 1e-3).all() and (xyxy[:, [1, 3]] <= 93 + 1e-3).all()


def test_detector_eval_refuses_a_bad_model_with_one_line(tiny_set, tmp_path, capsys):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x08\x01garbage")
    assert main(["detector", "eval", str(bad), str(tiny_set)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "not a readable ONNX model" in err
    assert err.count("\n") == 1

"""Fine-tuning and the run-relative schedule: ``--init`` starts from a model's weights,
warm-up and decay scale with the run, early stop, augmentation that keeps boxes on
their pixels, and the model's training envelope that ``check`` warns outside of."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch

from aqr_field.cli.check import _outside_envelope, trained_envelope
from aqr_field.cli.detector import training_envelope
from aqr_field.dataset.frames import list_frames
from aqr_field.dataset.scout_frames import generate_scout_frames
from aqr_field.mission import load_mission
from aqr_field.training.detector_data import Augment, random_crop
from aqr_field.training.detector_net import CenterNetTiny, UltralyticsHead, load_onnx_weights
from aqr_field.training.detector_train import DetectorConfig, train_detector

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = ROOT / "policies" / "detector.onnx"


@pytest.fixture(scope="module")
def sim_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "set"
    generate_scout_frames(out, 2, frames_per_field=2, seed=3, look="sim")
    return out


def test_onnx_weights_reproduce_the_model():
    net = CenterNetTiny(3)
    load_onnx_weights(net, SHIPPED)
    x = np.random.default_rng(0).random((1, 3, 368, 640), dtype=np.float32)
    expected = ort.InferenceSession(str(SHIPPED), providers=["CPUExecutionProvider"]).run(
        None, {"images": x})[0]
    with torch.no_grad():
        got = UltralyticsHead(net.eval())(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-3)


def test_init_starts_from_the_models_weights(sim_set):
    """The shipped model already detects the simulator's plants: its first loss on them
    is far below a fresh network's (both the same crops, same seed)."""
    frames = list_frames([sim_set], "train")
    first = {}
    for init in (None, str(SHIPPED)):
        config = DetectorConfig(epochs=1, batch=2, init=init, steps=1, lr=1e-9,
                                augment=Augment.none())
        train_detector(frames, [], config,
                       on_step=lambda step, loss, key=init: first.setdefault(key, loss))
    assert first[str(SHIPPED)] < 0.5 * first[None], first


def test_schedule_is_a_fraction_of_the_run():
    config = DetectorConfig(warmup_frac=0.1, lr=1e-3)
    for total in (4 * 10, 94 * 10):  # 30 tiles and 1,500 frames, 10 epochs, batch 16
        warmup = round(0.1 * total)
        assert config.lr_at(warmup - 1, total) == pytest.approx(1e-3)
        assert config.lr_at(0, total) == pytest.approx(1e-3 / warmup)
        middle = warmup + (total - warmup) // 2
        assert config.lr_at(middle, total) == pytest.approx(1e-3 * (0.02 + 0.49), rel=0.02)
    assert DetectorConfig(steps=7).total_steps(1000) == 7
    assert DetectorConfig(epochs=3, batch=16).total_steps(30) == 6


def test_early_stop_after_patience_epochs_without_gain(sim_set):
    frames = list_frames([sim_set], "train")
    val = list_frames([sim_set], "val")
    config = DetectorConfig(epochs=10, batch=2, lr=0.0, patience=2, eval_frames=1,
                            init=str(SHIPPED))
    result = train_detector(frames, val, config)
    # lr 0 and batch norm frozen (--init): the val score never moves, so epoch 1 stays
    # the best and 1 + 2 epochs run
    assert result.stopped_early and result.best_epoch == 1 and len(result.records) == 3


@pytest.mark.parametrize("seed", range(6))
def test_augmented_crop_keeps_boxes_on_their_pixels(seed):
    rng = np.random.default_rng(seed)
    tensor = np.zeros((3, 368, 640), np.float32)
    xyxy = np.array([[100.0, 80.0, 180.0, 130.0], [400.0, 200.0, 460.0, 300.0]])
    for x0, y0, x1, y1 in xyxy.astype(int):
        tensor[:, y0:y1, x0:x1] = 0.8
    aug = Augment(hue_deg=0.0, saturation=(1.0, 1.0), brightness=(1.0, 1.0), channel_gain=0.0)
    kept = 0
    for _ in range(20):
        crop, boxes, classes = random_crop(tensor, xyxy, np.array([0, 1]), (320, 192), 0.0,
                                           rng, aug)
        assert crop.shape == (3, 192, 320)
        bright = crop[0] > 0.6  # the boxes are 0.8, the pad grey 0.45
        for x0, y0, x1, y1 in boxes:
            if min(x1 - x0, y1 - y0) >= 6:
                inner = bright[int(y0) + 2:int(y1) - 2, int(x0) + 2:int(x1) - 2]
                assert inner.mean() > 0.95
                kept += 1
        # every bright pixel is inside some box
        covered = np.zeros_like(bright)
        for x0, y0, x1, y1 in boxes:
            covered[max(0, math.floor(y0) - 1):math.ceil(y1) + 1,
                    max(0, math.floor(x0) - 1):math.ceil(x1) + 1] = True
        assert not (bright & ~covered).any()
    assert kept > 0


def test_envelope_from_generate_json_and_the_check_warning(tmp_path):
    (tmp_path / "generate.json").write_text(json.dumps(
        {"altitude_m": 10.0, "altitude_min_m": 10.0, "altitude_max_m": 25.0, "hfov_deg": 60.0,
         "image": [640, 360]}))
    env = training_envelope([tmp_path], Augment())
    per_m = 2 * math.tan(math.radians(30)) / 640  # m per pixel per metre of altitude
    assert env["altitudes_m"] == [10.0, 25.0]
    assert env["gsd_m_per_px"] == pytest.approx([10 * per_m, 25 * per_m], rel=1e-3)
    meta = {k: json.dumps(v) for k, v in env.items()}
    assert trained_envelope(meta) == {"altitudes_m": [10.0, 25.0],
                                      "gsd_m_per_px": env["gsd_m_per_px"]}
    assert trained_envelope({"names": "{}"}) is None
    mission = load_mission(ROOT / "missions" / "demo.yaml")  # scout at 15 m, 640 px, 60 deg
    assert _outside_envelope(mission, trained_envelope(meta)) is None
    narrow = {"altitudes_m": [20.0, 25.0], "gsd_m_per_px": [20 * per_m, 25 * per_m]}
    warning = _outside_envelope(mission, narrow)
    assert warning.startswith("scout.detector: frames at 15 m") and "20-25 m" in warning

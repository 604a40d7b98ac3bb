"""Train the default scout detector (``CenterNetTiny``) on YOLO datasets and export it to ONNX.

The loop: AdamW with a linear warm-up and a cosine decay, both sized as fractions of
the run (so 30 tiles and 1,500 frames get the same schedule), batches of augmented random
crops of the train splits (``detector_data.Augment``); after every epoch the val splits
are scored (COCO mAP@0.5 through ``aqr_field.perception.evaluation``, the boxes decoded
by the flight-time ``postprocess``), the best epoch's weights are kept, and training stops
early after ``patience`` epochs without a better one. ``init`` starts from a compatible
ONNX model's weights (``detector_net.load_onnx_weights``; batch norm stays frozen at the
model's statistics, as detectors are fine-tuned). Export writes the
``UltralyticsHead`` graph with ``torch.onnx.export`` and Ultralytics-style metadata
(``names``, ``imgsz``, ``stride``), so ``OnnxDetector`` loads it like a YOLO export.
"""

from __future__ import annotations

import copy
import io
import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import onnx
import torch

from aqr_field.dataset.frames import Frame, read_frame
from aqr_field.perception.detections import CLASS_NAMES, Detections
from aqr_field.perception.detector import letterbox, postprocess
from aqr_field.perception.evaluation import coco_scores
from aqr_field.training.detector_data import (
    Augment,
    centernet_targets,
    load_frame,
    min_area_px,
    random_crop,
)
from aqr_field.training.detector_net import (
    STRIDE,
    CenterNetTiny,
    UltralyticsHead,
    centernet_loss,
    freeze_batchnorm,
    load_onnx_weights,
)

__all__ = ["DetectorConfig", "EpochRecord", "train_detector", "export_onnx", "torch_detect"]

EVAL_CONF = 0.001  # COCO scores rank every box down to here
OPERATING_CONF = 0.25
OPSET = 17


@dataclass(frozen=True)
class DetectorConfig:
    epochs: int = 30
    imgsz: int = 640
    input_size: tuple[int, int] = (640, 368)
    batch: int = 16
    lr: float = 3e-3
    weight_decay: float = 1e-4
    warmup_frac: float = 0.05  # of the run's steps: the schedule scales with the data
    box_weight: float = 1.0
    seed: int = 0
    threads: int = 1
    eval_frames: int = 200  # val frames scored per epoch (all of them at the end)
    patience: int = 0  # stop after this many epochs without a better val mAP (0: never)
    augment: Augment = field(default_factory=Augment)
    init: str | None = None  # ONNX model whose weights training starts from
    steps: int | None = None  # optimizer steps in all, overriding epochs x steps per epoch

    def total_steps(self, train_frames: int) -> int:
        """Optimizer steps of the run: ``steps``, else ``epochs`` passes over the frames."""
        if self.steps is not None:
            return self.steps
        return max(1, math.ceil(train_frames / self.batch)) * self.epochs

    def lr_at(self, step: int, total: int) -> float:
        """Linear warm-up over ``warmup_frac`` of the run, then cosine decay to 2 %."""
        warmup = max(1, round(self.warmup_frac * total))
        if step < warmup:
            return self.lr * (step + 1) / warmup
        done = (step - warmup) / max(1, total - warmup)
        return self.lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(done, 1.0))))

    @property
    def crop(self) -> tuple[int, int]:
        """Training crop (width, height): half the input each way, multiples of 16."""
        w, h = self.input_size
        return int(math.ceil(w / 32) * 16), int(math.ceil(h / 32) * 16)


@dataclass
class EpochRecord:
    epoch: int
    lr: float
    loss: float
    heat_loss: float
    box_loss: float
    val_map50: float
    val_map50_95: float
    val_precision: float
    val_recall: float
    seconds: float


@dataclass
class DetectorResult:
    net: CenterNetTiny
    records: list[EpochRecord] = field(default_factory=list)
    best_epoch: int = 0
    interrupted: bool = False
    stopped_early: bool = False
    steps: int = 0


def torch_detect(head: UltralyticsHead, image_bgr: np.ndarray, size: tuple[int, int],
                 conf: float, iou: float = 0.5) -> Detections:
    """The torch model through the flight-time steps (letterbox, decode, NMS, scale)."""
    tensor, scale, pad = letterbox(image_bgr, size)
    with torch.no_grad():
        output = head(torch.from_numpy(tensor)).numpy()
    return postprocess(output, scale, pad, image_bgr.shape, conf, iou)


def _batch(frames: Sequence[Frame], idx: np.ndarray, config: DetectorConfig, rng):
    grid = (config.crop[0] // STRIDE, config.crop[1] // STRIDE)
    images, heats, boxes, masks = [], [], [], []
    floor = min_area_px(config.input_size)
    for i in idx:
        tensor, xyxy, classes = load_frame(frames[i], config.input_size)
        crop, cxyxy, ccls = random_crop(tensor, xyxy, classes, config.crop, floor, rng,
                                        config.augment)
        heat, box, mask = centernet_targets(cxyxy, ccls, grid, STRIDE)
        images.append(crop)
        heats.append(heat)
        boxes.append(box)
        masks.append(mask)
    return (torch.from_numpy(np.stack(images)), torch.from_numpy(np.stack(heats)),
            torch.from_numpy(np.stack(boxes)), torch.from_numpy(np.stack(masks)))


def _score(head: UltralyticsHead, frames: Sequence[Frame], size: tuple[int, int]) -> dict:
    truths, dets = [], []
    for frame in frames:
        image, truth = read_frame(frame)
        truths.append(truth)
        dets.append(torch_detect(head, image, size, EVAL_CONF))
    return coco_scores(truths, dets, OPERATING_CONF)


def train_detector(
    train_frames: Sequence[Frame],
    val_frames: Sequence[Frame],
    config: DetectorConfig,
    on_step: Callable[[int, float], None] | None = None,
    on_epoch: Callable[[EpochRecord], None] | None = None,
) -> DetectorResult:
    """Train; returns the best epoch's network (by val mAP@0.5) and every epoch's record.

    Ctrl-C ends training after the current step and keeps the best network so far.
    """
    if not train_frames:
        raise ValueError("no training frames")
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    net = CenterNetTiny(len(CLASS_NAMES))
    if config.init:
        load_onnx_weights(net, config.init)
    head = UltralyticsHead(net)
    optimiser = torch.optim.AdamW(net.parameters(), lr=config.lr,
                                  weight_decay=config.weight_decay)
    steps_per_epoch = max(1, math.ceil(len(train_frames) / config.batch))
    total = config.total_steps(len(train_frames))
    epochs = math.ceil(total / steps_per_epoch)

    eval_rng = np.random.default_rng(config.seed + 1)
    per_epoch_val = (
        list(val_frames) if len(val_frames) <= config.eval_frames
        else [val_frames[i] for i in np.sort(eval_rng.choice(len(val_frames),
                                                             config.eval_frames, replace=False))]
    )
    result = DetectorResult(net)
    best_state, best_map, step = copy.deepcopy(net.state_dict()), -1.0, 0
    try:
        for epoch in range(1, epochs + 1):
            t0 = time.perf_counter()
            net.train()
            if config.init:
                freeze_batchnorm(net)
            order = rng.permutation(len(train_frames))
            sums = np.zeros(3)
            n_steps = min(steps_per_epoch, total - step)
            for k in range(n_steps):
                idx = order[k * config.batch:(k + 1) * config.batch]
                images, heat_t, box_t, mask = _batch(train_frames, idx, config, rng)
                for group in optimiser.param_groups:
                    group["lr"] = config.lr_at(step, total)
                heat_logits, box = net(images)
                heat_loss, box_loss = centernet_loss(heat_logits, box, heat_t, box_t, mask)
                loss = heat_loss + config.box_weight * box_loss
                optimiser.zero_grad()
                loss.backward()
                optimiser.step()
                sums += (loss.item(), heat_loss.item(), box_loss.item())
                step += 1
                if on_step:
                    on_step(step, loss.item())
            net.eval()
            scores = _score(head, per_epoch_val, config.input_size) if per_epoch_val else None
            overall = scores["overall"] if scores else {}
            record = EpochRecord(
                epoch, config.lr_at(step - 1, total), *(sums / max(1, n_steps)),
                *(float(overall.get(k) or 0.0)
                  for k in ("ap50", "ap50_95", "precision", "recall")),
                time.perf_counter() - t0,
            )
            result.records.append(record)
            if record.val_map50 > best_map or not per_epoch_val:
                best_map, result.best_epoch = record.val_map50, epoch
                best_state = copy.deepcopy(net.state_dict())
            if on_epoch:
                on_epoch(record)
            if config.patience and epoch - result.best_epoch >= config.patience:
                result.stopped_early = True
                break
    except KeyboardInterrupt:
        result.interrupted = True
    result.steps = step
    net.load_state_dict(best_state)
    net.eval()
    return result


def export_onnx(net: CenterNetTiny, input_size: tuple[int, int], metadata: dict) -> bytes:
    """The network in the Ultralytics layout as ONNX bytes, with ``names`` and ``metadata``.

    Input ``images`` [1, 3, H, W]; output ``output0`` [1, 4 + nc, H/8 * W/8].
    """
    head = UltralyticsHead(copy.deepcopy(net).eval())
    w, h = input_size
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        # the TorchScript exporter: plain convolutions need nothing more, and the newer
        # torch.export-based one would add onnxscript to the dependencies
        warnings.simplefilter("ignore")
        torch.onnx.export(head, (torch.zeros(1, 3, h, w),), buffer, dynamo=False,
                          input_names=["images"], output_names=["output0"],
                          opset_version=OPSET, do_constant_folding=True)
    model = onnx.load_from_string(buffer.getvalue())
    props = {"names": str(dict(enumerate(CLASS_NAMES))), "imgsz": str([h, w]),
             "stride": str(STRIDE), "task": "detect", "batch": "1",
             **{k: str(v) for k, v in metadata.items()}}
    onnx.helper.set_model_props(model, props)
    onnx.checker.check_model(model)
    return model.SerializeToString()

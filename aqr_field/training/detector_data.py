"""Detector training data: dataset frames as letterboxed arrays, crops and CenterNet targets.

Frames are letterboxed by ``aqr_field.perception.detector.letterbox``, the function
flight uses, so the network trains on exactly what it will see. Training takes random
crops (the network is fully convolutional: a crop is a quarter of the cost of a frame)
with the augmentation of ``Augment``: a random scale (other altitudes and lenses), colour
jitter (hue, saturation, brightness, per-channel gain: another camera, another day),
90-degree rotations and flips (a nadir view has no up). A box cut by a crop is kept while
it covers the scout frames' area floor (``SCOUT_MIN_AREA_FRAC`` of the whole frame, at
the frame's own scale), the rule the labels were made by.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from aqr_field.dataset.frames import Frame, read_frame
from aqr_field.dataset.scout_frames import SCOUT_MIN_AREA_FRAC
from aqr_field.perception.detections import CLASS_NAMES
from aqr_field.perception.detector import letterbox

__all__ = ["Augment", "load_frame", "random_crop", "centernet_targets", "input_size_for",
           "min_area_px", "jitter_colour"]

TTF_ALPHA = 0.54  # TTFNet's Gaussian size: sigma = alpha * box size / 6
MIN_SIGMA_CELLS = 0.5
PAD_VALUE = 114 / 255  # letterbox grey, for a scaled-down frame smaller than the crop


@dataclass(frozen=True)
class Augment:
    """Training augmentation ranges; ``Augment.none()`` keeps only the crop and the flips."""

    scale: tuple[float, float] = (0.6, 1.6)  # frame scale: altitude and lens differences
    hue_deg: float = 10.0  # +- hue shift
    saturation: tuple[float, float] = (0.6, 1.4)
    brightness: tuple[float, float] = (0.6, 1.4)
    channel_gain: float = 0.08  # +- per channel: white balance
    rot90: bool = True

    @classmethod
    def none(cls) -> Augment:
        return cls((1.0, 1.0), 0.0, (1.0, 1.0), (1.0, 1.0), 0.0, False)


def input_size_for(imgsz: int, aspect: float = 9 / 16) -> tuple[int, int]:
    """(width, height) of the network input: ``imgsz`` wide, the frame's aspect rounded up
    to a multiple of 16 (the network's coarsest stride), e.g. 640 -> 640 x 368."""
    return imgsz, int(np.ceil(imgsz * aspect / 16) * 16)


def load_frame(frame: Frame, size: tuple[int, int]):
    """The letterboxed frame and its boxes in input pixels.

    Returns ``tensor`` (3, H, W) float32 RGB in [0, 1], ``xyxy`` (n, 4) input pixels and
    ``classes`` (n,) int.
    """
    image, truth = read_frame(frame)
    tensor, scale, (left, top) = letterbox(image, size)
    xyxy = truth.xyxy * scale + np.array([left, top, left, top])
    return tensor[0], xyxy, truth.class_id


def jitter_colour(rgb_hwc: np.ndarray, rng, aug: Augment) -> np.ndarray:
    """Hue shift, saturation and brightness scale and per-channel gains on float RGB in [0, 1]."""
    if aug.hue_deg == 0 and aug.saturation == aug.brightness == (1.0, 1.0) \
            and aug.channel_gain == 0:
        return rgb_hwc
    hsv = cv2.cvtColor(np.ascontiguousarray(rgb_hwc, np.float32), cv2.COLOR_RGB2HSV)
    hsv[..., 0] = (hsv[..., 0] + rng.uniform(-aug.hue_deg, aug.hue_deg)) % 360.0
    hsv[..., 1] = np.clip(hsv[..., 1] * rng.uniform(*aug.saturation), 0.0, 1.0)
    hsv[..., 2] = hsv[..., 2] * rng.uniform(*aug.brightness)
    out = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    out *= rng.uniform(1 - aug.channel_gain, 1 + aug.channel_gain, 3).astype(np.float32)
    return np.clip(out, 0.0, 1.0)


def random_crop(tensor, xyxy, classes, crop: tuple[int, int], min_area_px: float, rng,
                aug: Augment | None = None):
    """A random ``crop`` (width, height) window of the frame, augmented by ``aug`` (default
    ``Augment.none()``: flips only); boxes clipped to it, dropped under ``min_area_px``
    (scaled with the frame). Shapes as :func:`load_frame`'s."""
    aug = aug or Augment.none()
    cw, ch = crop
    turns = int(rng.integers(0, 4)) if aug.rot90 else 0
    ww, wh = (ch, cw) if turns % 2 else (cw, ch)  # the window before it is turned
    s = float(np.exp(rng.uniform(*np.log(aug.scale))))
    hwc = tensor.transpose(1, 2, 0)
    if s != 1.0:
        h0, w0 = hwc.shape[:2]
        size = (max(1, round(w0 * s)), max(1, round(h0 * s)))
        s_x, s_y = size[0] / w0, size[1] / h0
        hwc = cv2.resize(hwc, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
        xyxy = xyxy * [s_x, s_y, s_x, s_y]
    h, w = hwc.shape[:2]
    if w < ww or h < wh:  # scaled below the window: pad with letterbox grey
        padded = np.full((max(h, wh), max(w, ww), 3), PAD_VALUE, np.float32)
        padded[:h, :w] = hwc
        hwc, (h, w) = padded, padded.shape[:2]
    x0, y0 = int(rng.integers(0, w - ww + 1)), int(rng.integers(0, h - wh + 1))
    out = jitter_colour(hwc[y0:y0 + wh, x0:x0 + ww], rng, aug)
    boxes = (xyxy - [x0, y0, x0, y0]).clip(0, [ww, wh, ww, wh])
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    keep = area >= min_area_px * s * s
    boxes, classes = boxes[keep], classes[keep]
    for _ in range(turns):  # 90 degrees counter-clockwise: (x, y) -> (y, W - x)
        width_now = out.shape[1]
        out = np.rot90(out)
        boxes = np.column_stack([boxes[:, 1], width_now - boxes[:, 2], boxes[:, 3],
                                 width_now - boxes[:, 0]])
    if rng.random() < 0.5:
        out = out[:, ::-1]
        boxes = np.column_stack([cw - boxes[:, 2], boxes[:, 1], cw - boxes[:, 0], boxes[:, 3]])
    if rng.random() < 0.5:
        out = out[::-1]
        boxes = np.column_stack([boxes[:, 0], ch - boxes[:, 3], boxes[:, 2], ch - boxes[:, 1]])
    return (np.ascontiguousarray(out.transpose(2, 0, 1), dtype=np.float32),
            boxes.reshape(-1, 4), classes)


def centernet_targets(xyxy: np.ndarray, classes: np.ndarray, grid: tuple[int, int],
                      stride: int, num_classes: int = len(CLASS_NAMES)):
    """CenterNet targets on a ``grid`` (width, height) of cells ``stride`` pixels wide.

    Returns ``heat`` (nc, gh, gw) float32: an elliptical Gaussian per box (TTFNet sizes),
    exactly 1 at its centre cell; ``box`` (4, gh, gw) float32: the centre's offset in its
    cell (x, y in [0, 1)) and log size in cells (w, h); ``mask`` (gh, gw) bool: centre cells.
    """
    gw, gh = grid
    heat = np.zeros((num_classes, gh, gw), np.float32)
    box = np.zeros((4, gh, gw), np.float32)
    mask = np.zeros((gh, gw), bool)
    ys, xs = np.mgrid[0:gh, 0:gw].astype(np.float32)
    for (x0, y0, x1, y1), cls in zip(np.asarray(xyxy), np.asarray(classes), strict=True):
        w, h = (x1 - x0) / stride, (y1 - y0) / stride
        if w <= 0 or h <= 0:
            continue
        cx, cy = (x0 + x1) / 2 / stride, (y0 + y1) / 2 / stride
        ix, iy = min(int(cx), gw - 1), min(int(cy), gh - 1)
        sx, sy = max(TTF_ALPHA * w / 6, MIN_SIGMA_CELLS), max(TTF_ALPHA * h / 6, MIN_SIGMA_CELLS)
        g = np.exp(-((xs - ix) ** 2 / (2 * sx**2) + (ys - iy) ** 2 / (2 * sy**2)))
        np.maximum(heat[int(cls)], g, out=heat[int(cls)])
        box[:, iy, ix] = (cx - ix, cy - iy, np.log(w), np.log(h))
        mask[iy, ix] = True
    return heat, box, mask


def min_area_px(size: tuple[int, int]) -> float:
    """The scout frames' area floor in input pixels."""
    return SCOUT_MIN_AREA_FRAC * size[0] * size[1]

"""Detector training data: dataset frames as letterboxed arrays, crops and CenterNet targets.

Frames are letterboxed by ``aqr_field.perception.detector.letterbox``, the function
flight uses, so the network trains on exactly what it will see. Training takes random
crops (the network is fully convolutional: a crop is a quarter of the cost of a frame
and object sizes are unchanged) with horizontal and vertical flips (a nadir view has no
up). A box cut by a crop is kept while it covers the scout frames' area floor
(``SCOUT_MIN_AREA_FRAC`` of the whole frame), the rule the labels were made by.
"""

from __future__ import annotations

import numpy as np

from aqr_field.dataset.frames import Frame, read_frame
from aqr_field.dataset.scout_frames import SCOUT_MIN_AREA_FRAC
from aqr_field.perception.detections import CLASS_NAMES
from aqr_field.perception.detector import letterbox

__all__ = ["load_frame", "random_crop", "centernet_targets", "input_size_for", "min_area_px"]

TTF_ALPHA = 0.54  # TTFNet's Gaussian size: sigma = alpha * box size / 6
MIN_SIGMA_CELLS = 0.5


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


def random_crop(tensor, xyxy, classes, crop: tuple[int, int], min_area_px: float, rng):
    """A random ``crop`` (width, height) window with random flips; boxes clipped to it,
    dropped under ``min_area_px``. Shapes as :func:`load_frame`'s."""
    _, h, w = tensor.shape
    cw, ch = crop
    x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
    out = tensor[:, y0:y0 + ch, x0:x0 + cw]
    boxes = (xyxy - [x0, y0, x0, y0]).clip(0, [cw, ch, cw, ch])
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    keep = area >= min_area_px
    boxes, classes = boxes[keep], classes[keep]
    if rng.random() < 0.5:
        out = out[:, :, ::-1]
        boxes = np.column_stack([cw - boxes[:, 2], boxes[:, 1], cw - boxes[:, 0], boxes[:, 3]])
    if rng.random() < 0.5:
        out = out[:, ::-1, :]
        boxes = np.column_stack([boxes[:, 0], ch - boxes[:, 3], boxes[:, 2], ch - boxes[:, 1]])
    return np.ascontiguousarray(out), boxes.reshape(-1, 4), classes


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

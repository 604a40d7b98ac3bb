"""Labelled frames of a YOLO dataset read back: image paths, YOLO boxes, pixels and truth.

What the detector's trainer and ``aqr-fly detector eval`` read; the writer is
``aqr_field.dataset.writer``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from aqr_field.bounded_read import FileRefused, read_bounded
from aqr_field.dataset.check import MAX_LABEL_BYTES, label_line_problem
from aqr_field.dataset.layout import label_relpath, read_data_yaml
from aqr_field.errors import DatasetError
from aqr_field.perception.detections import CLASS_NAMES
from aqr_field.perception.evaluation import FrameTruth

__all__ = ["Frame", "list_frames", "read_frame"]

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


@dataclass(frozen=True)
class Frame:
    """One labelled image on disk; ``labels`` (n, 5) rows ``class cx cy w h`` normalised."""

    image: Path
    labels: np.ndarray


def _read_labels(path: Path) -> np.ndarray:
    """A label file's rows, each line held to ``dataset check``'s rules: a box outside the
    image, of NaN or negative size, or a fractional class was trained on and scored."""
    if not path.is_file():
        return np.zeros((0, 5))
    try:
        text = read_bounded(path, MAX_LABEL_BYTES).decode("utf-8")
    except (OSError, FileRefused, UnicodeDecodeError) as err:
        raise DatasetError(f"{path}: cannot read the label file ({err})") from None
    rows, seen = [], set()
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        problem = label_line_problem(line, len(CLASS_NAMES), seen)
        if isinstance(problem, str):
            raise DatasetError(f"{path}:{number}: {problem} (aqr-fly dataset check lists all)")
        rows.append(line.split())
    return np.array(rows, dtype=float).reshape(-1, 5)


def list_frames(roots: Sequence[str | Path], split: str) -> list[Frame]:
    """Every image of ``split`` in the datasets ``roots`` (sorted), with its labels.

    Each dataset's ``data.yaml`` must name the project's classes (healthy, diseased, dead).
    """
    frames = []
    for root in map(Path, roots):
        names = read_data_yaml(root).get("names")
        if names not in ({i: n for i, n in enumerate(CLASS_NAMES)}, list(CLASS_NAMES)):
            raise DatasetError(f"{root}/data.yaml: names {names} are not {list(CLASS_NAMES)}")
        folder = root / "images" / split
        for image in sorted(folder.iterdir()) if folder.is_dir() else []:
            if image.suffix.lower() in IMAGE_SUFFIXES:
                labels = _read_labels(root / label_relpath(split, image.stem))
                frames.append(Frame(image, labels))
    return frames


def read_frame(frame: Frame) -> tuple[np.ndarray, FrameTruth]:
    """The BGR image as a camera delivers it, and its boxes in its own pixels."""
    image = cv2.imread(str(frame.image), cv2.IMREAD_COLOR)
    if image is None:
        raise DatasetError(f"{frame.image}: not a readable image")
    h, w = image.shape[:2]
    cls, cx, cy, bw, bh = frame.labels.T
    xyxy = np.column_stack([(cx - bw / 2) * w, (cy - bh / 2) * h, (cx + bw / 2) * w,
                            (cy + bh / 2) * h])
    return image, FrameTruth(w, h, xyxy, cls.astype(int))

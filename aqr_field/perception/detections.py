"""One typed container for a frame's detections, passed between the detector and the map."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CLASS_NAMES", "POSITIVE_CLASSES", "Detections"]

CLASS_NAMES = ("healthy", "diseased", "dead")  # the project's classes, as YOLO ids 0, 1, 2
POSITIVE_CLASSES = (1, 2)


@dataclass(frozen=True)
class Detections:
    """Boxes found in one image.

    Attributes
    ----------
    xyxy : (N, 4) float array
        Corners ``x0, y0, x1, y1`` in pixels of the source image (not the letterboxed input).
    confidence : (N,) float array
        The detector's score of the box's class, in [0, 1].
    class_id : (N,) int array
        The project's class: 0 healthy, 1 diseased, 2 dead.
    """

    xyxy: np.ndarray
    confidence: np.ndarray
    class_id: np.ndarray

    @classmethod
    def empty(cls) -> Detections:
        return cls(np.zeros((0, 4)), np.zeros(0), np.zeros(0, dtype=int))

    def __len__(self) -> int:
        return len(self.confidence)

    def __getitem__(self, index: np.ndarray | slice) -> Detections:
        return Detections(self.xyxy[index], self.confidence[index], self.class_id[index])

    @property
    def positive(self) -> np.ndarray:
        """Mask of diseased and dead boxes."""
        return np.isin(self.class_id, POSITIVE_CLASSES)

    @property
    def centres(self) -> np.ndarray:
        """(N, 2) box centres, pixels."""
        return (self.xyxy[:, :2] + self.xyxy[:, 2:]) / 2.0

"""A large labelled photo (an orthophoto) cut into detector-sized tiles, boxes cut with it.

The tiles are the windows sliced detection runs on (``perception.slicing.slice_windows``),
so a model trained on them sees plants at the size it will meet them. A box a tile's edge
cuts is kept by its visible part (clipped to the tile), and dropped when that part is
under the project's small-box floor (``SCOUT_MIN_AREA_FRAC`` of the tile, the rule the
scout's own labels follow): a sliver is no plant a detector can learn.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aqr_field.dataset.scout_frames import SCOUT_MIN_AREA_FRAC
from aqr_field.perception.slicing import slice_windows

__all__ = ["Tile", "tile_boxes"]


@dataclass(frozen=True)
class Tile:
    """One window ``(x0, y0, x1, y1)`` of the image and its boxes in the tile's pixels."""

    window: tuple[int, int, int, int]
    xyxy: np.ndarray  # (n, 4)
    class_id: np.ndarray  # (n,)
    dropped: int  # boxes the edge cut below the floor


def tile_boxes(
    width: int, height: int, xyxy: np.ndarray, class_id: np.ndarray, tile: tuple[int, int],
    overlap: float, min_area_frac: float = SCOUT_MIN_AREA_FRAC,
) -> list[Tile]:
    """The tiles of a ``width x height`` image and the boxes each holds.

    ``xyxy`` (n, 4) image pixels. A box meeting a tile is clipped to it; a clipped box
    (one the tile's edge cuts) under ``min_area_frac`` of the tile's area is dropped.
    """
    xyxy = np.asarray(xyxy, dtype=np.float64).reshape(-1, 4)
    class_id = np.asarray(class_id, dtype=int)
    tiles = []
    for x0, y0, x1, y1 in slice_windows(width, height, tile, overlap):
        clipped = np.column_stack([xyxy[:, 0].clip(x0, x1), xyxy[:, 1].clip(y0, y1),
                                   xyxy[:, 2].clip(x0, x1), xyxy[:, 3].clip(y0, y1)])
        area = (clipped[:, 2] - clipped[:, 0]) * (clipped[:, 3] - clipped[:, 1])
        meets = (clipped[:, 2] > clipped[:, 0]) & (clipped[:, 3] > clipped[:, 1])
        cut = np.any(clipped != xyxy, axis=1)
        floor = min_area_frac * (x1 - x0) * (y1 - y0)
        keep = meets & ~(cut & (area < floor))
        tiles.append(Tile((x0, y0, x1, y1), clipped[keep] - [x0, y0, x0, y0], class_id[keep],
                          int(np.sum(meets & ~keep))))
    return tiles

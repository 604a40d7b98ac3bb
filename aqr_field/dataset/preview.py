"""Contact sheets: thumbnails of a dataset's frames with their boxes and AQR, in one PNG."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from aqr_field.atomic_io import write_atomic
from aqr_field.dataset.layout import member_path, read_index
from aqr_field.errors import DatasetError

__all__ = [
    "PREVIEW_ORDERS",
    "CLASS_COLOURS",
    "draw_boxes",
    "pick_frames",
    "contact_sheet",
    "write_contact_sheet",
]

PREVIEW_ORDERS = ("spread", "positives", "best", "index")
CLASS_COLOURS = {0: (80, 200, 60), 1: (0, 165, 255), 2: (220, 60, 220)}  # BGR per class id
_CAPTION_PX = 22


def draw_boxes(image: np.ndarray, boxes: list, thickness: int = 2) -> np.ndarray:
    """A copy of ``image`` with index-style boxes ``[class, cx, cy, w, h, ...]`` drawn."""
    out = image.copy()
    h, w = out.shape[:2]
    for cls, cx, cy, bw, bh, *_ in boxes:
        p0 = (int(round((cx - bw / 2) * w)), int(round((cy - bh / 2) * h)))
        p1 = (int(round((cx + bw / 2) * w)) - 1, int(round((cy + bh / 2) * h)) - 1)
        cv2.rectangle(out, p0, p1, CLASS_COLOURS.get(int(cls), (255, 255, 255)), thickness)
    return out


def pick_frames(records: list[dict], n: int, order: str = "spread") -> list[dict]:
    """Up to ``n`` frames with images: ``spread`` (evenly over AQR, low to high), ``positives``
    (spread over the frames with a positive, topped up with others when too few), ``best``
    (highest AQR first) or ``index`` (first written)."""
    if order not in PREVIEW_ORDERS:
        raise DatasetError(f"--order: {order!r} is not one of {', '.join(PREVIEW_ORDERS)}")
    with_image = [r for r in records if r.get("image") is not None]
    if order == "positives":
        positive = [r for r in with_image if (r.get("aqr") or 0) > 0]
        if len(positive) >= n:
            return pick_frames(positive, n, "spread")
        rest = [r for r in with_image if not (r.get("aqr") or 0) > 0]
        return pick_frames(rest, n - len(positive), "spread") + pick_frames(positive, n, "spread")
    if order == "index":
        return with_image[:n]
    ranked = sorted(with_image, key=lambda r: (-float(r.get("aqr") or 0), r["frame_id"]))
    if order == "best":
        return ranked[:n]
    picks = np.unique(np.linspace(0, len(ranked) - 1, min(n, len(ranked))).round().astype(int))
    return [ranked[i] for i in picks][::-1]


def contact_sheet(root: Path, records: list[dict], cols: int = 6, thumb_w: int = 320) -> np.ndarray:
    """A BGR grid of thumbnails, each with its boxes and a caption (id, source, AQR)."""
    if not records:
        raise DatasetError(f"{root}: no frames with images to preview")
    thumb_h = int(round(thumb_w * 9 / 16))
    cell_h = thumb_h + _CAPTION_PX
    rows = -(-len(records) // cols)
    sheet = np.full((rows * cell_h, min(cols, len(records)) * thumb_w, 3), 32, np.uint8)
    for k, record in enumerate(records):
        image = cv2.imread(str(member_path(root, record["image"])), cv2.IMREAD_COLOR)
        if image is None:
            raise DatasetError(f"{record['image']}: unreadable image")
        scale = min(thumb_w / image.shape[1], thumb_h / image.shape[0])
        size = (max(1, int(image.shape[1] * scale)), max(1, int(image.shape[0] * scale)))
        thumb = draw_boxes(cv2.resize(image, size, interpolation=cv2.INTER_AREA), record["boxes"])
        y, x = (k // cols) * cell_h, (k % cols) * thumb_w
        sheet[y : y + size[1], x : x + size[0]] = thumb
        caption = f"{record['frame_id']}  {record.get('source', '?')}  AQR {record['aqr']:.2f}"
        cv2.putText(
            sheet,
            caption,
            (x + 4, y + thumb_h + 16),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.45,
            (235, 235, 235),
            1,
            cv2.LINE_AA,
        )
    return sheet


def write_contact_sheet(
    root: str | Path, out: str | Path, n: int = 24, cols: int = 6, order: str = "spread"
) -> Path:
    """Render ``n`` frames of the dataset at ``root`` into the PNG ``out``; return its path."""
    root, out = Path(root), Path(out)
    sheet = contact_sheet(root, pick_frames(read_index(root), n, order), cols=cols)
    ok, png = cv2.imencode(".png", sheet)
    if not ok:
        raise DatasetError(f"{out}: OpenCV could not encode the sheet")
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out, png.tobytes())
    return out

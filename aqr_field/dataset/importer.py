"""A user's own labelled photos into the project's YOLO dataset (``aqr-fly dataset import``).

Everything is read and checked before anything is written: the annotation files
(``annotations``), the class names (the detector's word map, ``class_id_of_name``, plus
the user's ``--map``), every image (found, readable, of the size its labels declare) and
every box (inside its image). Then large images are tiled (``tiling``) and each image or
tile becomes a frame of source ``import``, its id the image's name (``scout-000012.jpg``
is frame ``scout-000012``; its tiles ``scout-000012-x640-y0``). Importing an image again
replaces its frames, so corrected labels of an exported flight (``export``) take the
place of the old ones instead of adding copies. All of an image's tiles go to one split,
so no photo is in both train and val.
"""

from __future__ import annotations

import json
import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from aqr_field.atomic_io import write_atomic
from aqr_field.bounded_read import FileRefused, read_bounded
from aqr_field.dataset.annotations import image_key, image_size, read_annotations
from aqr_field.dataset.layout import (
    DATA_YAML,
    INDEX,
    SPLITS,
    member_path,
    read_data_yaml,
    read_index,
    split_of,
)
from aqr_field.dataset.tiling import tile_boxes
from aqr_field.dataset.writer import DatasetWriter
from aqr_field.errors import DatasetError
from aqr_field.field.camera import Box
from aqr_field.perception.detections import CLASS_NAMES, POSITIVE_CLASSES
from aqr_field.perception.detector import class_id_of_name

__all__ = ["import_annotations", "class_map_of", "IMPORT_SOURCE"]

IMPORT_SOURCE = "import"
MAX_IMAGE_BYTES = 1 << 30  # an orthophoto of a few hectares; /dev/zero is refused
MAX_IMAGE_PIXELS = 20_000 * 20_000
_UPLOAD_PREFIX = re.compile(r"^[0-9a-f]{8}-")  # Label Studio's prefix on an uploaded file
_NOT_ID = re.compile(r"[^A-Za-z0-9._-]+")


@dataclass
class _Planned:
    source: Path  # the annotation file (or folder) it came from
    path: Path  # the image
    stem: str  # its frame id (tiles add -xX-yY)
    width: int
    height: int
    xyxy: np.ndarray
    class_id: np.ndarray


def class_map_of(names: list[str], overrides: dict[str, int], ignore_unknown: bool
                 ) -> tuple[dict[str, int | None], Counter]:
    """Each class name's project id (None: left out) and the left-out names' box counts.

    ``overrides`` (``--map``, names compared without case) win over the word map; a name
    neither knows is refused in one line, unless ``ignore_unknown``.
    """
    lowered = {k.lower(): v for k, v in overrides.items()}
    mapping = {n: lowered.get(n.lower(), class_id_of_name(n)) for n in set(names)}
    unknown = Counter(n for n in names if mapping[n] is None)
    if unknown and not ignore_unknown:
        listed = ", ".join(f"{n} ({c})" for n, c in unknown.most_common(8))
        more = f" and {len(unknown) - 8} more" if len(unknown) > 8 else ""
        first = unknown.most_common(1)[0][0]
        raise DatasetError(
            f"class names the detector's word map does not know: {listed}{more}; map them "
            f"(--map {first}=healthy|diseased|dead) or leave their boxes out (--ignore-unknown)")
    return mapping, unknown


def _find_image(name: str, bases: list[Path]) -> Path | None:
    """The image an annotation names: as a relative path, then by its file name, under each
    of ``bases`` (``--images``, else beside the annotation file and in its ``images/``, the
    layout ``export`` writes); a name that is absolute or climbs out (``..``) is looked up
    by its file name only."""
    key = image_key(name)
    relative = name.replace("\\", "/")
    tries = [key, _UPLOAD_PREFIX.sub("", key)]
    if not relative.startswith("/") and ".." not in relative.split("/"):
        tries.insert(0, relative)
    for base in bases:
        for rel in tries:
            path = base / rel
            if path.is_file():
                return path
    return None


def _frame_stem(name: str) -> str:
    stem = _NOT_ID.sub("_", Path(image_key(name)).stem).strip("._-")[:100]
    return stem or "image"


def _plan(sources: list[Path], fmt: str | None, images_dir: Path | None,
          overrides: dict[str, int], ignore_unknown: bool) -> tuple[list[_Planned], Counter]:
    read = [(src, labels) for src in sources for labels in read_annotations([src], fmt)]
    mapping, unknown = class_map_of([b.name for _, lab in read for b in lab.boxes], overrides,
                                    ignore_unknown)
    planned, stems = [], {}
    for src, labels in read:
        beside = src if src.is_dir() else src.parent
        bases = [images_dir] if images_dir else [beside, beside / "images"]
        path = _find_image(labels.image, bases)
        if path is None:
            raise DatasetError(f"{labels.where}: image {labels.image!r} not found in "
                               f"{' or '.join(map(str, bases))} (pass --images DIR)")
        width, height = image_size(path)
        if width * height > MAX_IMAGE_PIXELS:
            raise DatasetError(f"{path}: {width}x{height} px is over the {MAX_IMAGE_PIXELS:,} "
                               "pixels one image may hold; cut it first")
        if labels.width is not None and (labels.width, labels.height) != (width, height):
            raise DatasetError(f"{labels.where}: size {labels.width}x{labels.height} is not the "
                               f"image's {width}x{height} ({path})")
        stem = _frame_stem(path.name)
        if stem in stems and stems[stem] != path.resolve():
            raise DatasetError(f"{labels.where}: image {labels.image!r} has the name of "
                               f"{stems[stem]}; one frame id per image")
        if stem in stems:
            raise DatasetError(f"{labels.where}: image {labels.image!r} is labelled twice")
        stems[stem] = path.resolve()
        kept = [b for b in labels.boxes if mapping[b.name] is not None]
        xyxy = np.array([[b.x0, b.y0, b.x1, b.y1] for b in kept], dtype=np.float64).reshape(-1, 4)
        clipped = xyxy.copy()
        clipped[:, [0, 2]] = clipped[:, [0, 2]].clip(0, width)
        clipped[:, [1, 3]] = clipped[:, [1, 3]].clip(0, height)
        empty = (clipped[:, 2] <= clipped[:, 0]) | (clipped[:, 3] <= clipped[:, 1])
        outside = np.flatnonzero(empty)
        if outside.size:
            b = kept[outside[0]]
            raise DatasetError(f"{labels.where}: box {b.name} {b.x0:g},{b.y0:g}..{b.x1:g},"
                               f"{b.y1:g} lies outside the {width}x{height} image")
        planned.append(_Planned(src, path, stem, width, height, clipped,
                                np.array([mapping[b.name] for b in kept], dtype=int)))
    return planned, unknown


def _replace(out: Path, stems: set[str]) -> int:
    """Take the frames of these images out of the dataset at ``out``: its index rewritten
    atomically without them, then their files removed. Returns how many went."""
    records = read_index(out)
    tile_of = re.compile(r"^(.*)-x\d+-y\d+$")

    def ours(fid: str) -> bool:
        m = tile_of.match(fid)
        return fid in stems or (m is not None and m.group(1) in stems)

    gone = [r for r in records if ours(r["frame_id"])]
    if not gone:
        return 0
    kept = b"".join(json.dumps(r, separators=(",", ":")).encode() + b"\n"
                    for r in records if not ours(r["frame_id"]))
    write_atomic(out / INDEX, kept)
    for record in gone:
        for key in ("image", "label"):
            if record.get(key):
                member_path(out, record[key]).unlink(missing_ok=True)
    return len(gone)


def _decode(path: Path) -> np.ndarray:
    try:
        data = read_bounded(path, MAX_IMAGE_BYTES)
    except (OSError, FileRefused) as err:
        raise DatasetError(f"{path}: cannot read ({err})") from None
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)  # GeoTIFF tags: noise
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    finally:
        cv2.utils.logging.setLogLevel(level)
    if image is None:
        raise DatasetError(f"{path}: OpenCV cannot decode the image")
    return image


def _boxes(xyxy: np.ndarray, class_id: np.ndarray, width: int, height: int) -> list[Box]:
    return [Box(int(c), (x0 + x1) / 2 / width, (y0 + y1) / 2 / height, (x1 - x0) / width,
                (y1 - y0) / height, None, int(c) in POSITIVE_CLASSES)
            for (x0, y0, x1, y1), c in zip(xyxy, class_id, strict=True)]


def import_annotations(
    sources: list[str | Path], out: str | Path, *, fmt: str | None = None,
    images_dir: str | Path | None = None, tile: tuple[int, int] | None = None,
    overlap: float = 0.2, class_map: dict[str, int] | None = None,
    ignore_unknown: bool = False, split: str | None = None, val_frac: float = 0.2,
    seed: int = 0,
) -> dict:
    """Import labelled images into the YOLO dataset at ``out`` (made if missing).

    ``tile = (w, h)`` cuts every image larger than it into overlapping tiles
    (``overlap`` of a side); ``split`` puts every frame in train or val (default: a hash
    of the image's name, ``val_frac`` of them in val). Returns counts for the summary.
    """
    out = Path(out)
    if split is not None and split not in SPLITS:
        raise DatasetError(f"--split: {split!r} is not one of {', '.join(SPLITS)}")
    if out.exists() and not (out / DATA_YAML).exists() and (not out.is_dir()
                                                              or any(out.iterdir())):
        raise DatasetError(f"{out}: exists and is not a dataset folder (no {DATA_YAML})")
    if out.exists():
        read_data_yaml(out)
        read_index(out)  # a malformed index is refused before anything changes
    planned, unknown = _plan([Path(s) for s in sources], fmt,
                             Path(images_dir) if images_dir else None, class_map or {},
                             ignore_unknown)
    if not planned:
        raise DatasetError(f"{', '.join(map(str, sources))}: no labelled images to import")
    DatasetWriter(out, seed=seed, val_frac=val_frac).close()  # refuses a foreign dataset
    replaced = _replace(out, {p.stem for p in planned})
    counts = Counter()
    dropped = tiles = written = 0
    with DatasetWriter(out, seed=seed, val_frac=val_frac) as writer:
        for item in planned:
            image = _decode(item.path)
            if image.shape[:2] != (item.height, item.width):
                raise DatasetError(f"{item.path}: decoded as {image.shape[1]}x{image.shape[0]}, "
                                   f"its header says {item.width}x{item.height}")
            where = split or split_of(item.stem, seed, val_frac)
            cut = tile is not None and (item.width > tile[0] or item.height > tile[1])
            parts = (tile_boxes(item.width, item.height, item.xyxy, item.class_id, tile, overlap)
                     if cut else None)
            for part in parts or [None]:
                if part is None:
                    frame_id, pixels, xyxy, cls = item.stem, image, item.xyxy, item.class_id
                else:
                    x0, y0, x1, y1 = part.window
                    frame_id = f"{item.stem}-x{x0}-y{y0}"
                    pixels, xyxy, cls = image[y0:y1, x0:x1], part.xyxy, part.class_id
                    dropped += part.dropped
                    tiles += 1
                h, w = pixels.shape[:2]
                writer.write_frame(np.ascontiguousarray(pixels), _boxes(xyxy, cls, w, h),
                                   source=IMPORT_SOURCE, pose=None, lat=None, lon=None,
                                   alt_rel=None, time_s=None, aqr=None, mission=item.source.name,
                                   frame_id=frame_id, split=where)
                counts.update(CLASS_NAMES[c] for c in cls)
                written += 1
        frames = len(writer)
    return {
        "images": len(planned),
        "frames_written": written,
        "tiles": tiles,
        "boxes": {name: counts[name] for name in CLASS_NAMES},
        "dropped_slivers": dropped,
        "ignored": dict(unknown),
        "replaced": replaced,
        "frames_in_dataset": frames,
    }

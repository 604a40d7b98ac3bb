"""Write captured frames as an Ultralytics YOLO dataset that survives a crash mid-mission.

Each frame is committed in three steps, each one atomic (temp file in the same folder,
fsync, ``os.replace``): its label, then its image, then its line in ``index.jsonl``
(appended, flushed, fsynced). The index line is the commit: a crash before it leaves
files that no index line names, and reopening the folder deletes them (they are listed
in ``DatasetWriter.discarded``), so the frame counts as not written and a resumed
mission writes it again. An image never exists without its label.

Frames without pixels (image-less simulation, or a camera that delivered nothing) are
recorded in the index only (``image: null``, ``label: null``, boxes kept in the line):
Ultralytics' loader lists images and ignores a label without one, so such frames could
not train a detector, but curation and statistics still see them.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from aqr_field.atomic_io import TMP_SUFFIX, fsync_dir, write_atomic
from aqr_field.dataset.layout import (
    DATA_YAML,
    FRAME_ID_PATTERN,
    INDEX,
    INDEX_VERSION,
    SOURCES,
    SPLITS,
    data_yaml_document,
    image_relpath,
    label_relpath,
    read_data_yaml,
    read_index,
    split_of,
)
from aqr_field.errors import DatasetError
from aqr_field.field.aqr import frame_aqr
from aqr_field.field.camera import CLASS_NAMES

__all__ = ["DatasetWriter", "SOURCES", "IMAGE_FORMATS"]

IMAGE_FORMATS = {"jpg": [cv2.IMWRITE_JPEG_QUALITY, 95], "png": [cv2.IMWRITE_PNG_COMPRESSION, 1]}


def _plain(value: Any) -> Any:
    """JSON-ready copy: numpy scalars to Python numbers, non-finite floats to None."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = dataclasses.asdict(value)
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


class DatasetWriter:
    """Append frames to the dataset at ``root``; reopen the same folder to resume.

    Parameters
    ----------
    root : path
        Dataset folder; created if missing.
    seed : int
        Seeds the train/val assignment (a hash of seed and frame id).
    val_frac : float
        Expected share of frames in ``val``, in [0, 1).
    image_format : {"jpg", "png"}
        Encoding of the images (JPEG quality 95 by default, the usual for YOLO sets).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        seed: int = 0,
        val_frac: float = 0.2,
        image_format: str = "jpg",
    ):
        if not 0.0 <= val_frac < 1.0:
            raise DatasetError(f"val_frac: {val_frac} is outside [0, 1)")
        if image_format not in IMAGE_FORMATS:
            raise DatasetError(
                f"image_format: {image_format!r} is not one of {', '.join(IMAGE_FORMATS)}"
            )
        self.root = Path(root)
        self.seed = int(seed)
        self.val_frac = float(val_frac)
        self.image_format = image_format
        self.names = dict(enumerate(CLASS_NAMES))
        self.discarded: list[str] = []
        self._lock = threading.Lock()
        try:
            for split in SPLITS:
                (self.root / "images" / split).mkdir(parents=True, exist_ok=True)
                (self.root / "labels" / split).mkdir(parents=True, exist_ok=True)
        except OSError as err:  # a file where a folder should be, a read-only disk
            raise DatasetError(f"{self.root}: cannot make the dataset folders "
                               f"({err.strerror or err}: {err.filename})") from None
        self._write_data_yaml()
        self._ids: set[str] = set()
        self._resume()
        self._index = open(self.root / INDEX, "ab")  # held open until close()

    # -- opening ---------------------------------------------------------------------

    def _write_data_yaml(self) -> None:
        wanted = data_yaml_document(self.root, self.names)
        if (self.root / DATA_YAML).exists():
            found = read_data_yaml(self.root)
            if found.get("names") != self.names:
                raise DatasetError(
                    f"{self.root / DATA_YAML}: names {found.get('names')} differ from "
                    f"{self.names}; not a dataset of this tool, or written by another version"
                )
            if found == wanted:
                return
        # new folder, or the folder moved (its absolute path changed): write it afresh
        write_atomic(self.root / DATA_YAML, yaml.safe_dump(wanted, sort_keys=False).encode())

    def _resume(self) -> None:
        index_path = self.root / INDEX
        records = read_index(self.root)
        if index_path.exists():
            raw = index_path.read_bytes()
            if raw and not raw.endswith(b"\n"):  # torn last line: cut it off
                with open(index_path, "r+b") as f:
                    f.truncate(raw.rfind(b"\n") + 1)
                    f.flush()
                    os.fsync(f.fileno())
        for record in records:
            frame_id = record["frame_id"]
            expected = split_of(frame_id, self.seed, self.val_frac)
            if record.get("split_by") != "caller" and record.get("split") != expected:
                raise DatasetError(
                    f"{index_path}: frame {frame_id} is in split {record.get('split')!r}, but "
                    f"seed={self.seed}, val_frac={self.val_frac} put it in {expected!r}; "
                    "resume with the seed and val_frac the dataset was written with"
                )
            self._ids.add(frame_id)
        committed = {
            path
            for record in records
            for path in (record.get("image"), record.get("label"))
            if path is not None
        }
        for kind in ("images", "labels"):
            for split in SPLITS:
                folder = self.root / kind / split
                for path in sorted(folder.iterdir()):
                    rel = f"{kind}/{split}/{path.name}"
                    if path.name.endswith(TMP_SUFFIX):
                        path.unlink()
                    elif path.is_file() and rel not in committed:
                        path.unlink()
                        if path.stem not in self.discarded:
                            self.discarded.append(path.stem)
                fsync_dir(folder)

    # -- writing ---------------------------------------------------------------------

    def frame_ids(self) -> set[str]:
        """Ids of the frames committed so far (a resumed mission skips these)."""
        with self._lock:
            return set(self._ids)

    def __len__(self) -> int:
        return len(self._ids)

    def _next_id(self, source: str) -> str:
        n = len(self._ids) + 1
        while f"{source}-{n:06d}" in self._ids:
            n += 1
        return f"{source}-{n:06d}"

    def write_frame(
        self,
        image: np.ndarray | None,
        boxes: Sequence,
        *,
        source: str,
        pose: Any,
        lat: float,
        lon: float,
        alt_rel: float,
        time_s: float,
        aqr: float | None,
        mission: str,
        projected: bool = False,
        frame_id: str | None = None,
        split: str | None = None,
    ) -> str:
        """Commit one frame; return its id.

        Parameters
        ----------
        image : (H, W, 3) or (H, W) uint8 array, or None
            BGR pixels; None records the frame in the index only.
        boxes : sequence of ``aqr_field.field.camera.Box``
            The frame's labels (normalised ``cx, cy, w, h``).
        source : {"scout", "capture", "orbit"}
            Which flight phase took the frame.
        pose : CameraPoseStamp or dict
            Camera pose, ENU metres and degrees.
        lat, lon : float
            Degrees. ``alt_rel`` metres above home. ``time_s`` seconds (mission clock).
        aqr : float or None
            The frame's AQR; None computes it from ``boxes`` (best positive box, Eq. 4).
        mission : str
            Mission name or training episode (e.g. ``"episode-0042"``).
        projected : bool
            True when the labels were projected from the plant map and the filtered pose
            (real flights) rather than taken from the simulator's true pose.
        frame_id : str, optional
            Letters, digits, ``.``, ``_``, ``-``; default ``{source}-{n:06d}``.
        split : {"train", "val"}, optional
            The caller's split (e.g. by field, so no field is in both); default a hash
            of the seed and frame id.
        """
        if source not in SOURCES:
            raise DatasetError(f"source: {source!r} is not one of {', '.join(SOURCES)}")
        if split is not None and split not in SPLITS:
            raise DatasetError(f"split: {split!r} is not one of {', '.join(SPLITS)}")
        if image is not None:
            image = np.asarray(image)
            if image.dtype != np.uint8 or not (
                image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)
            ):
                raise DatasetError(
                    f"image: expected HxWx3 or HxW uint8, got {image.dtype} {image.shape}"
                )
        with self._lock:
            if self._index.closed:
                raise DatasetError(f"{self.root}: writer is closed")
            frame_id = self._next_id(source) if frame_id is None else str(frame_id)
            if not FRAME_ID_PATTERN.match(frame_id):
                raise DatasetError(
                    f"frame_id: {frame_id!r} must be 1-128 letters, digits, '.', '_' or '-'"
                )
            if frame_id in self._ids:
                raise DatasetError(f"frame_id: {frame_id!r} is already in {self.root / INDEX}")
            split_by = "hash" if split is None else "caller"
            split = split_of(frame_id, self.seed, self.val_frac) if split is None else split
            image_rel = label_rel = None
            if image is not None:
                label_rel = label_relpath(split, frame_id)
                image_rel = image_relpath(split, frame_id, self.image_format)
                text = "".join(box.yolo_line() + "\n" for box in boxes)
                write_atomic(self.root / label_rel, text.encode())
                ok, encoded = cv2.imencode(
                    f".{self.image_format}", image, IMAGE_FORMATS[self.image_format]
                )
                if not ok:
                    raise DatasetError(f"image: OpenCV could not encode frame {frame_id}")
                write_atomic(self.root / image_rel, encoded.tobytes())
            counts = {name: 0 for name in CLASS_NAMES}
            for box in boxes:
                counts[CLASS_NAMES[int(box.class_id)]] += 1
            record = {
                "v": INDEX_VERSION,
                "frame_id": frame_id,
                "split": split,
                "split_by": split_by,
                "image": image_rel,
                "label": label_rel,
                "width": None if image is None else int(image.shape[1]),
                "height": None if image is None else int(image.shape[0]),
                "source": source,
                "mission": mission,
                "time_s": time_s,
                "pose": pose,
                "lat": lat,
                "lon": lon,
                "alt_rel": alt_rel,
                "aqr": frame_aqr(boxes) if aqr is None else aqr,
                "projected": projected,
                "class_counts": counts,
                "boxes": [
                    [int(b.class_id), b.cx, b.cy, b.w, b.h, getattr(b, "plant_id", None)]
                    for b in boxes
                ],
            }
            line = json.dumps(_plain(record), separators=(",", ":"), allow_nan=False) + "\n"
            self._index.write(line.encode())
            self._index.flush()
            os.fsync(self._index.fileno())
            self._ids.add(frame_id)
            return frame_id

    def close(self) -> None:
        with self._lock:
            if not self._index.closed:
                self._index.close()

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

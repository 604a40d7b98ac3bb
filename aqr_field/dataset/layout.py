"""Where things live in a dataset folder, and how its index and data.yaml are read.

Shared by the writer, the checker, curation, statistics and previews so that all of
them agree on one layout (Ultralytics YOLO: ``images/{split}/ID.ext`` pairs with
``labels/{split}/ID.txt``).
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from pathlib import Path

import numpy as np
import yaml

from aqr_field.bounded_read import FileRefused, read_bounded
from aqr_field.errors import DatasetError
from aqr_field.field.camera import CLASS_NAMES
from aqr_field.yaml_depth import load_yaml

__all__ = [
    "DATA_YAML",
    "INDEX",
    "SPLITS",
    "SOURCES",
    "FRAME_ID_PATTERN",
    "split_of",
    "image_relpath",
    "label_relpath",
    "read_index",
    "record_problems",
    "member_path",
    "short_repr",
    "read_data_yaml",
    "data_yaml_document",
]

DATA_YAML = "data.yaml"
INDEX = "index.jsonl"
SPLITS = ("train", "val")
SOURCES = ("scout", "capture", "orbit", "import")  # flight phase that took a frame, or import
FRAME_ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
# the only paths an index may name: a file directly in one split folder, no "..", not absolute
_MEMBER = re.compile(r"^(images|labels)/(train|val)/[A-Za-z0-9][A-Za-z0-9._-]{0,140}$")
INDEX_VERSION = 1
MAX_DATA_YAML_BYTES = 1 << 20  # data.yaml is a few lines


def split_of(frame_id: str, seed: int, val_frac: float) -> str:
    """``"val"`` or ``"train"`` from a hash of seed and frame id.

    A hash rather than a random draw, so a resumed or re-curated dataset puts every frame
    in the split it had before, whatever order the frames arrive in.
    """
    digest = hashlib.blake2b(f"{seed}:{frame_id}".encode(), digest_size=8).digest()
    return "val" if int.from_bytes(digest, "big") / 2.0**64 < val_frac else "train"


def place_split(grid, east_m: float, north_m: float, val_frac: float) -> str:
    """The split of a mission frame by the place it shows: the scout-grid cell of that
    ground point (ENU metres) on its field, hashed with the field's origin.

    Every frame of one plant lands in one split, and so do the plants of one cell; the
    same field flown again puts each cell in the same split as before, so no plant is
    trained on in one flight and validated on in the next. (``dataset generate`` splits
    by whole simulated field; a mission flies one field, so it splits by its cells.)
    """
    cols, rows = grid.field_cell_of_enu(np.atleast_1d(float(east_m)), np.atleast_1d(float(north_m)))
    u, v = grid.enu_to_field(float(east_m), float(north_m))
    col = int(cols[0]) if cols[0] >= 0 else int(np.clip(u // grid.cell_width_m, 0, grid.cols - 1))
    row = int(rows[0]) if rows[0] >= 0 else int(np.clip(v // grid.cell_length_m, 0, grid.rows - 1))
    key = f"field {grid.origin_lat:.5f},{grid.origin_lon:.5f} cell {col},{row}"
    return split_of(key, 0, val_frac)


def image_relpath(split: str, frame_id: str, ext: str) -> str:
    return f"images/{split}/{frame_id}.{ext}"


def label_relpath(split: str, frame_id: str) -> str:
    return f"labels/{split}/{frame_id}.txt"


def record_problems(record: dict) -> list[str]:
    """What is wrong with one index record's fields, one phrase each (empty: none).

    Every reader relies on these types (a string ``aqr`` broke ``stats``, a list
    ``frame_id`` broke ``check``), so they are checked once, here, for all of them.
    """
    problems = []
    frame_id = record.get("frame_id")
    if not isinstance(frame_id, str) or not FRAME_ID_PATTERN.match(frame_id):
        problems.append(f"frame_id {frame_id!r} is not 1-128 letters, digits, '.', '_' or '-'")
    split = record.get("split")
    if split not in SPLITS:
        problems.append(f"split {split!r} is not train or val")
    if record.get("source") not in SOURCES:
        problems.append(f"source {record.get('source')!r} is not one of {', '.join(SOURCES)}")
    aqr = record.get("aqr")
    if not _is_number(aqr) or not 0.0 <= aqr <= 4.0:
        problems.append(f"aqr {aqr!r} is not a number in [0, 4]")
    if not isinstance(record.get("projected"), bool):
        problems.append(f"projected {record.get('projected')!r} is not true/false")
    boxes = record.get("boxes")
    if not isinstance(boxes, list):
        problems.append("boxes is not a list")
    else:
        for k, box in enumerate(boxes):
            if not (isinstance(box, list) and len(box) == 6 and _is_int(box[0])
                    and 0 <= box[0] < len(CLASS_NAMES)
                    and all(_is_number(v) for v in box[1:5])
                    and (box[5] is None or _is_int(box[5]))):
                top = len(CLASS_NAMES) - 1
                problems.append(f"boxes[{k}] {short_repr(box)} is not [class 0-{top}, cx, cy, "
                                "w, h, plant id or null]")
                break
    counts = record.get("class_counts")
    if counts is not None and not (
        isinstance(counts, dict) and all(isinstance(n, int) for n in counts.values())
    ):
        problems.append(f"class_counts {short_repr(counts)} is not a mapping of counts")
    image, label = record.get("image"), record.get("label")
    if (image is None) != (label is None):
        problems.append("image and label must both be set or both be null")
    for key, rel in (("image", image), ("label", label)):
        if rel is not None and (problem := _member_problem(key, rel, split)):
            problems.append(problem)
    return problems


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def short_repr(value: object) -> str:
    """``repr`` cut to 60 characters: a bad value shown in one line, however large."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _member_problem(key: str, rel: object, split: object) -> str | None:
    """Why an index path cannot be a file of this dataset (None when it can)."""
    m = _MEMBER.match(rel) if isinstance(rel, str) else None
    if m is None:
        return (f"{key} {short_repr(rel)} is not a path {key}s/{{train,val}}/NAME inside the "
                "dataset")
    if m.group(1) != f"{key}s":
        return f"{key} {rel!r} is not under {key}s/"
    if m.group(2) != split:
        return f"{key} {rel} is not in split {split!r}"
    if key == "label" and not rel.endswith(".txt"):
        return f"label {rel!r} is not a .txt file"
    return None


def member_path(root: Path, rel: str) -> Path:
    """``root / rel`` for a path an index names, refused unless it stays inside ``root``.

    The index's paths are checked by :func:`record_problems` (no ``..``, not absolute);
    this also refuses a symlinked folder or file that leads out of the dataset.
    """
    root = Path(root).resolve()
    path = (root / rel).resolve()
    if not path.is_relative_to(root):
        raise DatasetError(f"{root / INDEX}: {rel} leads outside the dataset (to {path}); "
                           "refusing to read it")
    return path


def read_index(root: Path, *, drop_torn_tail: bool = True, strict: bool = True) -> list[dict]:
    """Every frame record of ``root/index.jsonl``, in the order written.

    A last line without its newline is the torn tail of a write a crash interrupted (its
    files may exist, but the frame was never committed); it is skipped when
    ``drop_torn_tail``. A line that is not a JSON object with a ``frame_id`` is a
    ``DatasetError`` naming its number; with ``strict`` so is a record whose fields are
    malformed (:func:`record_problems`; ``dataset check`` lists them all instead).
    The file is read line by line, so its size costs only the records it holds.
    """
    path = Path(root) / INDEX
    if not path.exists():
        return []
    records = []
    torn = False
    with open(path, "rb") as f:
        for number, raw in enumerate(f, start=1):
            if not raw.endswith(b"\n"):
                torn = bool(raw.strip())
                break
            if not raw.strip():
                continue
            try:
                record = json.loads(raw)
            except (json.JSONDecodeError, UnicodeDecodeError) as err:
                reason = getattr(err, "msg", None) or "not UTF-8"
                raise DatasetError(f"{path}: line {number} is not JSON ({reason})") from None
            except RecursionError:
                raise DatasetError(f"{path}: line {number} is nested too deeply") from None
            if not isinstance(record, dict) or "frame_id" not in record:
                raise DatasetError(f"{path}: line {number} has no frame_id")
            if strict and (problems := record_problems(record)):
                raise DatasetError(f"{path}: line {number}: {problems[0]} (`aqr-fly dataset "
                                   f"check {root}` lists every problem)")
            records.append(record)
    if torn and not drop_torn_tail:
        raise DatasetError(f"{path}: last line {number} is incomplete (torn write)")
    return records


def data_yaml_document(root: Path, names: dict[int, str]) -> dict:
    """The data.yaml Ultralytics reads: split folders and class names.

    No ``path``: without one Ultralytics roots the dataset at data.yaml's own folder
    (``check_det_dataset``), so a dataset moved or copied elsewhere still loads.
    """
    return {
        "train": "images/train",
        "val": "images/val",
        "nc": len(names),
        "names": dict(names),
    }


def read_data_yaml(root: Path) -> dict:
    """``root/data.yaml`` as a dict, or a ``DatasetError`` saying why it cannot be read."""
    path = Path(root) / DATA_YAML
    if not path.exists():
        raise DatasetError(f"{path}: missing (not a dataset folder?)")
    try:
        doc = load_yaml(read_bounded(path, MAX_DATA_YAML_BYTES).decode("utf-8"))
    except (OSError, FileRefused, UnicodeDecodeError) as err:
        reason = err.strerror if isinstance(err, OSError) and err.strerror else err
        raise DatasetError(f"{path}: cannot read ({reason})") from None
    except yaml.YAMLError as err:
        raise DatasetError(f"{path}: not valid YAML ({str(err).splitlines()[0]})") from None
    except RecursionError:
        raise DatasetError(f"{path}: not valid YAML (nested too deeply)") from None
    if not isinstance(doc, dict):
        raise DatasetError(f"{path}: expected a mapping, found {type(doc).__name__}")
    return doc

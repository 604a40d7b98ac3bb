"""Where things live in a dataset folder, and how its index and data.yaml are read.

Shared by the writer, the checker, curation, statistics and previews so that all of
them agree on one layout (Ultralytics YOLO: ``images/{split}/ID.ext`` pairs with
``labels/{split}/ID.txt``).
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import yaml

from aqr_field.errors import DatasetError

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
    "read_data_yaml",
    "data_yaml_document",
]

DATA_YAML = "data.yaml"
INDEX = "index.jsonl"
SPLITS = ("train", "val")
SOURCES = ("scout", "capture", "orbit")  # flight phase that took a frame
FRAME_ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
INDEX_VERSION = 1


def split_of(frame_id: str, seed: int, val_frac: float) -> str:
    """``"val"`` or ``"train"`` from a hash of seed and frame id.

    A hash rather than a random draw, so a resumed or re-curated dataset puts every frame
    in the split it had before, whatever order the frames arrive in.
    """
    digest = hashlib.blake2b(f"{seed}:{frame_id}".encode(), digest_size=8).digest()
    return "val" if int.from_bytes(digest, "big") / 2.0**64 < val_frac else "train"


def image_relpath(split: str, frame_id: str, ext: str) -> str:
    return f"images/{split}/{frame_id}.{ext}"


def label_relpath(split: str, frame_id: str) -> str:
    return f"labels/{split}/{frame_id}.txt"


def read_index(root: Path, *, drop_torn_tail: bool = True) -> list[dict]:
    """Every frame record of ``root/index.jsonl``, in the order written.

    A last line without its newline is the torn tail of a write a crash interrupted (its
    files may exist, but the frame was never committed); it is skipped when
    ``drop_torn_tail``. Any other unreadable line is a ``DatasetError`` naming its number.
    """
    path = Path(root) / INDEX
    if not path.exists():
        return []
    text = path.read_text(encoding="utf-8")
    lines = text.split("\n")
    torn = lines.pop()  # "" when the file ends with a newline
    records = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as err:
            raise DatasetError(f"{path}: line {number} is not JSON ({err.msg})") from None
        if not isinstance(record, dict) or "frame_id" not in record:
            raise DatasetError(f"{path}: line {number} has no frame_id")
        records.append(record)
    if torn.strip() and not drop_torn_tail:
        raise DatasetError(f"{path}: last line {len(lines) + 1} is incomplete (torn write)")
    return records


def data_yaml_document(root: Path, names: dict[int, str]) -> dict:
    """The data.yaml Ultralytics reads: dataset root, split folders, class names."""
    return {
        "path": str(Path(root).resolve()),
        "train": "images/train",
        "val": "images/val",
        "nc": len(names),
        "names": dict(names),
    }


def read_data_yaml(root: Path) -> dict:
    """``root/data.yaml`` as a dict, or a ``DatasetError`` saying why it cannot be read."""
    path = Path(root) / DATA_YAML
    if not path.is_file():
        raise DatasetError(f"{path}: missing (not a dataset folder?)")
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as err:
        raise DatasetError(f"{path}: not valid YAML ({err})") from None
    if not isinstance(doc, dict):
        raise DatasetError(f"{path}: expected a mapping, found {type(doc).__name__}")
    return doc

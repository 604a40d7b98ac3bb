"""Is a dataset folder something Ultralytics will train on, and does its index tell the truth?

The label rules are Ultralytics' own (``ultralytics.data.utils.verify_image_label``: five
fields, integer class below ``nc``, normalised coordinates) made strict where a tolerance
would hide a bug of ours: no 1 % slack past the image edge, no zero-size box, no
duplicate line. Every problem is one line naming the file (and line) and what is wrong.
"""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

from PIL import Image, UnidentifiedImageError

from aqr_field.atomic_io import TMP_SUFFIX
from aqr_field.dataset.layout import (
    DATA_YAML,
    INDEX,
    SOURCES,
    SPLITS,
    read_data_yaml,
    read_index,
)
from aqr_field.errors import DatasetError
from aqr_field.field.camera import CLASS_NAMES

__all__ = ["check_dataset", "check_label_text", "IMAGE_SUFFIXES"]

# the image formats Ultralytics lists (IMG_FORMATS) that OpenCV and Pillow both read
IMAGE_SUFFIXES = {".bmp", ".jpeg", ".jpg", ".png", ".tif", ".tiff", ".webp"}
EDGE_TOL = 1e-5  # labels carry six decimals: allow their rounding, nothing more


def check_label_text(text: str, where: str, n_classes: int = len(CLASS_NAMES)) -> list[str]:
    """Problems in the text of one YOLO label file (detection format), one line each."""
    problems = []
    seen: set[tuple] = set()
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        at = f"{where}:{number}"
        fields = line.split()
        if len(fields) != 5:
            problems.append(f"{at}: expected 5 fields 'class cx cy w h', found {len(fields)}")
            continue
        try:
            cls = int(fields[0])
        except ValueError:
            problems.append(f"{at}: class {fields[0]!r} is not an integer")
            continue
        if not 0 <= cls < n_classes:
            problems.append(f"{at}: class {cls} is not one of 0..{n_classes - 1}")
        try:
            cx, cy, w, h = (float(v) for v in fields[1:])
        except ValueError:
            problems.append(f"{at}: coordinates {' '.join(fields[1:])!r} are not numbers")
            continue
        values = {"cx": cx, "cy": cy, "w": w, "h": h}
        bad = [k for k, v in values.items() if not (math.isfinite(v) and 0.0 <= v <= 1.0)]
        if bad:
            problems.append(f"{at}: {', '.join(bad)} outside [0, 1]")
            continue
        if w <= 0 or h <= 0:
            problems.append(f"{at}: box has zero size (w={w}, h={h})")
            continue
        if cx - w / 2 < -EDGE_TOL or cx + w / 2 > 1 + EDGE_TOL:
            problems.append(
                f"{at}: box spans x {cx - w / 2:.6f}..{cx + w / 2:.6f}, outside the image"
            )
        if cy - h / 2 < -EDGE_TOL or cy + h / 2 > 1 + EDGE_TOL:
            problems.append(
                f"{at}: box spans y {cy - h / 2:.6f}..{cy + h / 2:.6f}, outside the image"
            )
        key = (cls, *fields[1:])
        if key in seen:
            problems.append(f"{at}: duplicate of an earlier line")
        seen.add(key)
    return problems


def _check_image(path: Path, rel: str) -> tuple[list[str], tuple[int, int] | None]:
    """Pillow's verify plus Ultralytics' checks: >= 10 px a side, JPEG end-of-image marker."""
    try:
        with Image.open(path) as im:
            size = im.size
            fmt = (im.format or "").lower()
            im.verify()
    except (UnidentifiedImageError, OSError, SyntaxError) as err:
        return [f"{rel}: unreadable image ({err})"], None
    problems = []
    if min(size) < 10:
        problems.append(f"{rel}: image is {size[0]}x{size[1]}, under 10 px a side")
    if fmt in ("jpeg", "jpg"):
        with open(path, "rb") as f:
            f.seek(-2, 2)
            if f.read() != b"\xff\xd9":
                problems.append(f"{rel}: JPEG is truncated (no end-of-image marker)")
    return problems, size


def _check_data_yaml(root: Path) -> list[str]:
    where = DATA_YAML
    try:
        doc = read_data_yaml(root)
    except DatasetError as err:
        return [str(err)]
    problems = []
    for key, expected in (("train", "images/train"), ("val", "images/val")):
        if doc.get(key) != expected:
            problems.append(f"{where}: {key} is {doc.get(key)!r}, expected {expected!r}")
    names = doc.get("names")
    if isinstance(names, list):
        names = dict(enumerate(names))
    if names != dict(enumerate(CLASS_NAMES)):
        problems.append(
            f"{where}: names {doc.get('names')!r}, expected {dict(enumerate(CLASS_NAMES))}"
        )
    if "nc" in doc and doc["nc"] != len(CLASS_NAMES):
        problems.append(f"{where}: nc is {doc['nc']!r}, expected {len(CLASS_NAMES)}")
    path = doc.get("path")
    if path is None:
        problems.append(f"{where}: path is missing")
    else:
        try:
            same = Path(path).resolve() == root.resolve()
        except (TypeError, OSError):
            same = False
        if not same:
            problems.append(
                f"{where}: path {path!r} is not this folder (moved?); "
                f"set it to {str(root.resolve())!r}"
            )
    return problems


def _check_record(record: dict, number: int) -> list[str]:
    at = f"{INDEX}:{number}"
    problems = []
    if record.get("split") not in SPLITS:
        problems.append(f"{at}: split {record.get('split')!r} is not train or val")
    if record.get("source") not in SOURCES:
        problems.append(f"{at}: source {record.get('source')!r} is not one of {', '.join(SOURCES)}")
    aqr = record.get("aqr")
    if not isinstance(aqr, (int, float)) or isinstance(aqr, bool) or not 0.0 <= aqr <= 4.0:
        problems.append(f"{at}: aqr {aqr!r} is not a number in [0, 4]")
    if not isinstance(record.get("projected"), bool):
        problems.append(f"{at}: projected {record.get('projected')!r} is not true/false")
    if not isinstance(record.get("boxes"), list):
        problems.append(f"{at}: boxes is not a list")
    if (record.get("image") is None) != (record.get("label") is None):
        problems.append(f"{at}: image and label must both be set or both be null")
    return problems


def check_dataset(root: str | Path) -> tuple[list[str], dict]:
    """All problems of the dataset at ``root`` (one line each) and a count summary.

    Checks data.yaml, every image (readable, has a label), every label (has an image,
    every line valid), and the index against the files (every file indexed, every
    indexed file present in its split, label boxes as the index records them).
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: no such folder")
    problems = _check_data_yaml(root)
    files: dict[str, Path] = {}
    for kind in ("images", "labels"):
        for split in SPLITS:
            folder = root / kind / split
            if not folder.is_dir():
                problems.append(f"{kind}/{split}: folder missing")
                continue
            for path in sorted(folder.iterdir()):
                rel = f"{kind}/{split}/{path.name}"
                if path.name.endswith(TMP_SUFFIX):
                    problems.append(f"{rel}: leftover temp file of an interrupted write")
                elif path.is_file():
                    files[rel] = path
    images = {rel: p for rel, p in files.items() if rel.startswith("images/")}
    labels = {rel: p for rel, p in files.items() if rel.startswith("labels/")}
    label_of = {rel: "labels" + rel[len("images") :].rsplit(".", 1)[0] + ".txt" for rel in images}
    for rel, path in images.items():
        if path.suffix.lower() not in IMAGE_SUFFIXES:
            problems.append(f"{rel}: {path.suffix!r} is not an image format Ultralytics reads")
            continue
        if label_of[rel] not in labels:
            problems.append(f"{rel}: no label file {label_of[rel]}")
        problems += _check_image(path, rel)[0]
    paired = set(label_of.values())
    label_text = {}
    for rel, path in labels.items():
        if rel not in paired:
            problems.append(f"{rel}: label without an image")
        label_text[rel] = path.read_text(encoding="utf-8", errors="replace")
        problems += check_label_text(label_text[rel], rel)

    try:
        records = read_index(root, drop_torn_tail=False)
    except DatasetError as err:
        problems.append(str(err))
        records = read_index(root) if "incomplete" in str(err) else []
    if not (root / INDEX).exists():
        problems.append(f"{INDEX}: missing")
    ids = Counter(r["frame_id"] for r in records)
    problems += [f"{INDEX}: frame {fid} appears {n} times" for fid, n in ids.items() if n > 1]
    indexed = set()
    for number, record in enumerate(records, start=1):
        problems += _check_record(record, number)
        at = f"{INDEX}:{number}"
        for key in ("image", "label"):
            rel = record.get(key)
            if rel is None:
                continue
            indexed.add(rel)
            if rel not in files:
                problems.append(f"{at}: {key} {rel} does not exist")
            elif not rel.startswith(f"{key}s/{record.get('split')}/"):
                problems.append(f"{at}: {key} {rel} is not in split {record.get('split')!r}")
        label = record.get("label")
        if label in label_text and isinstance(record.get("boxes"), list):
            in_file = sorted(
                int(line.split()[0]) for line in label_text[label].split("\n") if line.strip()
            )
            in_index = sorted(int(b[0]) for b in record["boxes"])
            if in_file != in_index:
                problems.append(f"{at}: {label} holds classes {in_file}, the index {in_index}")
    problems += [f"{rel}: not in {INDEX}" for rel in sorted(files) if rel not in indexed]
    per_split = Counter(rel.split("/")[1] for rel in images)
    if images:
        problems += [
            f"images/{split}: no images; Ultralytics needs both train and val"
            for split in SPLITS
            if per_split[split] == 0
        ]
    summary = {
        "frames": len(records),
        "images": {split: per_split[split] for split in SPLITS},
        "index_only": sum(1 for r in records if r.get("image") is None),
        "boxes": sum(len(r.get("boxes") or ()) for r in records),
    }
    return problems, summary

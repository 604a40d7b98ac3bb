"""Is a dataset folder something Ultralytics will train on, and does its index tell the truth?

The label rules are Ultralytics' own (``ultralytics.data.utils.verify_image_label``: five
fields, integer class below ``nc``, normalised coordinates) made strict where a tolerance
would hide a bug of ours: no 1 % slack past the image edge, no zero-size box, no
duplicate line. Every problem is one line naming the file (and line) and what is wrong.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable
from pathlib import Path

from PIL import Image, UnidentifiedImageError

from aqr_field.atomic_io import TMP_SUFFIX
from aqr_field.dataset.layout import (
    DATA_YAML,
    INDEX,
    SPLITS,
    read_data_yaml,
    read_index,
    record_problems,
)
from aqr_field.errors import DatasetError
from aqr_field.field.camera import CLASS_NAMES

__all__ = ["check_dataset", "check_label_text", "IMAGE_SUFFIXES"]

# the image formats Ultralytics lists (IMG_FORMATS) that OpenCV and Pillow both read
IMAGE_SUFFIXES = {".bmp", ".jpeg", ".jpg", ".png", ".tif", ".tiff", ".webp"}
EDGE_TOL = 1e-5  # labels carry six decimals: allow their rounding, nothing more
MAX_PROBLEMS_PER_FILE = 10  # then one line counting the rest
MAX_LABEL_BYTES = 1 << 20  # ~26,000 boxes; a frame holds at most a few hundred plants


def _few(values: list[int], n: int = 20) -> str:
    return str(values) if len(values) <= n else f"{values[:n]}... ({len(values)} in all)"


def check_label_text(text: str, where: str, n_classes: int = len(CLASS_NAMES)) -> list[str]:
    """Problems in the text of one YOLO label file (detection format), one line each."""
    return _check_label_lines(text.splitlines(), where, n_classes)[0]


def _check_label_lines(
    lines: Iterable[str], where: str, n_classes: int = len(CLASS_NAMES)
) -> tuple[list[str], list[int]]:
    """Problems (the first ``MAX_PROBLEMS_PER_FILE``, then one line counting the rest) and
    the class ids of the well-formed lines."""
    problems: list[str] = []
    classes: list[int] = []
    more = 0
    seen: set[tuple] = set()
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        found = label_line_problem(line, n_classes, seen)
        if isinstance(found, int):
            classes.append(found)
        elif len(problems) < MAX_PROBLEMS_PER_FILE:
            problems.append(f"{where}:{number}: {found}")
        else:
            more += 1
    if more:
        problems.append(f"{where}: {more} more problem line(s) not listed")
    return problems, classes


def label_line_problem(line: str, n_classes: int, seen: set[tuple]) -> int | str:
    """The class id of a valid label line, or what is wrong with it."""
    fields = line.split()
    if len(fields) != 5:
        return f"expected 5 fields 'class cx cy w h', found {len(fields)}"
    try:
        cls = int(fields[0])
    except ValueError:
        return f"class {fields[0][:20]!r} is not an integer"
    if not 0 <= cls < n_classes:
        return f"class {cls} is not one of 0..{n_classes - 1}"
    try:
        cx, cy, w, h = (float(v) for v in fields[1:])
    except ValueError:
        return f"coordinates {' '.join(fields[1:])[:60]!r} are not numbers"
    values = {"cx": cx, "cy": cy, "w": w, "h": h}
    bad = [k for k, v in values.items() if not (math.isfinite(v) and 0.0 <= v <= 1.0)]
    if bad:
        return f"{', '.join(bad)} outside [0, 1]"
    if w <= 0 or h <= 0:
        return f"box has zero size (w={w}, h={h})"
    if cx - w / 2 < -EDGE_TOL or cx + w / 2 > 1 + EDGE_TOL:
        return f"box spans x {cx - w / 2:.6f}..{cx + w / 2:.6f}, outside the image"
    if cy - h / 2 < -EDGE_TOL or cy + h / 2 > 1 + EDGE_TOL:
        return f"box spans y {cy - h / 2:.6f}..{cy + h / 2:.6f}, outside the image"
    key = (cls, *fields[1:])
    if key in seen:
        return "duplicate of an earlier line"
    seen.add(key)
    return cls


def _check_label_file(path: Path, rel: str) -> tuple[list[str], list[int]]:
    """A label file's problems and classes, read line by line; an absurdly large file is
    one problem, not millions of lines of output or gigabytes of memory."""
    size = path.stat().st_size
    if size > MAX_LABEL_BYTES:
        return [f"{rel}: {size} bytes, over the {MAX_LABEL_BYTES} a label file can hold "
                f"(about {MAX_LABEL_BYTES // 40} boxes); not read"], []
    with open(path, encoding="utf-8", errors="replace") as f:
        return _check_label_lines(f, rel)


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
    if path is not None:  # an older writer's absolute root: right only where it was written
        try:
            same = (root / Path(path)).resolve() == root.resolve()
        except (TypeError, OSError):
            same = False
        if not same:
            problems.append(
                f"{where}: path {path!r} is not this folder (moved?); delete the path line "
                "(without it Ultralytics reads the folder data.yaml is in)"
            )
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
    label_classes = {}
    for rel, path in labels.items():
        if rel not in paired:
            problems.append(f"{rel}: label without an image")
        found, label_classes[rel] = _check_label_file(path, rel)
        problems += found

    try:
        records = read_index(root, drop_torn_tail=False, strict=False)
    except DatasetError as err:
        problems.append(str(err))
        torn = "incomplete" in str(err)
        records = read_index(root, strict=False) if torn else []
    if not (root / INDEX).exists():
        problems.append(f"{INDEX}: missing")
    good = []
    for number, record in enumerate(records, start=1):
        found = record_problems(record)
        problems += [f"{INDEX}:{number}: {p}" for p in found]
        if not found:
            good.append((number, record))
    ids = Counter(r["frame_id"] for _, r in good)
    problems += [f"{INDEX}: frame {fid} appears {n} times" for fid, n in ids.items() if n > 1]
    # a malformed record's paths are still the index's claim on those files
    indexed = {r.get(k) for r in records for k in ("image", "label") if isinstance(r.get(k), str)}
    for number, record in good:
        at = f"{INDEX}:{number}"
        for key in ("image", "label"):
            rel = record.get(key)
            if rel is not None and rel not in files:
                problems.append(f"{at}: {key} {rel} does not exist")
        label = record.get("label")
        if label in label_classes:
            in_file = sorted(label_classes[label])
            in_index = sorted(b[0] for b in record["boxes"])
            if in_file != in_index:
                problems.append(f"{at}: {label} holds classes {_few(in_file)}, the index "
                                f"{_few(in_index)}")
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
        "index_only": sum(1 for _, r in good if r.get("image") is None),
        "boxes": sum(len(r["boxes"]) for _, r in good),
    }
    return problems, summary

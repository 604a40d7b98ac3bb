"""The paper's Table III training sets: AQR quartiles Q1..Q4, the full set, a random sample.

Only the training split is curated. The pool is every training frame that has an image
and a positive (diseased or dead) box, i.e. AQR > 0: Table III's split means (Q1 2.11 ..
Q4 3.12) leave no room for zero-AQR frames, and its Full set is exactly four quartiles
(2,256 = 4 x 564). The pool, ordered by AQR (ties by frame id), is cut into four
quarters of sizes as equal as they can be; ``random`` draws as many frames as Q4 holds,
with a seed. Every curated dataset keeps the source's *whole* val split unchanged, so
detectors trained on different splits are measured on the same held-out frames (a Q4
val set of its own would flatter Q4).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import yaml

from aqr_field.atomic_io import fsync_dir, write_atomic
from aqr_field.dataset.layout import (
    DATA_YAML,
    INDEX,
    SPLITS,
    data_yaml_document,
    member_path,
    read_data_yaml,
    read_index,
    short_repr,
)
from aqr_field.errors import DatasetError
from aqr_field.field.camera import CLASS_NAMES

__all__ = ["CURATED_SPLITS", "CURATION", "curate", "select_train"]

CURATED_SPLITS = ("q1", "q2", "q3", "q4", "full", "random")
CURATION = "curation.json"


def _quartile_bounds(n: int) -> list[int]:
    return [round(i * n / 4) for i in range(5)]


def select_train(records: list[dict], split: str, seed: int = 0) -> list[dict]:
    """The training records of curated ``split`` (see module docstring), pool order kept."""
    split = split.lower()
    if split not in CURATED_SPLITS:
        raise DatasetError(f"--split: {split!r} is not one of {', '.join(CURATED_SPLITS)}")
    pool = [
        r
        for r in records
        if r.get("split") == "train" and r.get("image") is not None and (r.get("aqr") or 0) > 0
    ]
    pool.sort(key=lambda r: (float(r["aqr"]), r["frame_id"]))
    bounds = _quartile_bounds(len(pool))
    if split == "full":
        return pool
    if split == "random":
        size = bounds[4] - bounds[3]
        picks = np.random.default_rng(seed).choice(len(pool), size=size, replace=False)
        return [pool[i] for i in sorted(picks)]
    q = int(split[1]) - 1
    return pool[bounds[q] : bounds[q + 1]]


def _copy(src: Path, dst: Path) -> None:
    shutil.copyfile(src, dst)
    with open(dst, "rb") as f:
        os.fsync(f.fileno())


def curate(src: str | Path, out: str | Path, split: str, seed: int = 0) -> dict:
    """Write curated dataset ``out`` from ``src``; return the curation summary.

    Refuses to write into an existing path. The new folder is built beside ``out`` under
    a temporary name and renamed into place at the end, so an interrupted run leaves
    no half dataset under ``out``.
    """
    src, out = Path(src), Path(out)
    names = read_data_yaml(src).get("names")
    if isinstance(names, list):
        names = dict(enumerate(names))
    if names != dict(enumerate(CLASS_NAMES)):
        raise DatasetError(f"{src / DATA_YAML}: names {short_repr(names)} are not "
                           f"{dict(enumerate(CLASS_NAMES))}; not a dataset of this tool")
    records = read_index(src)
    if not records:
        raise DatasetError(f"{src / INDEX}: no frames to curate")
    if out.exists():
        raise DatasetError(f"--out: {out} already exists; choose a new folder")
    train = select_train(records, split, seed)
    val = [r for r in records if r.get("split") == "val" and r.get("image") is not None]
    if not train:
        raise DatasetError(
            f"{src}: split {split} is empty (no training frames with an image and AQR > 0)"
        )
    sources = {}  # every file to copy, checked before anything is written
    for record in [*train, *val]:
        for key in ("image", "label"):
            path = member_path(src, record[key])
            if not path.is_file():
                raise DatasetError(f"{src / INDEX}: frame {record['frame_id']}: {key} "
                                   f"{record[key]} does not exist; run `aqr-fly dataset check "
                                   f"{src}`")
            sources[record[key]] = path
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.curating")
    if tmp.exists():
        shutil.rmtree(tmp)
    for kind in ("images", "labels"):
        for s in SPLITS:
            (tmp / kind / s).mkdir(parents=True)
    lines = []
    for record in [*train, *val]:
        for key in ("image", "label"):
            _copy(sources[record[key]], tmp / record[key])  # record_problems: a plain name
        lines.append(json.dumps(record, separators=(",", ":"), allow_nan=False) + "\n")
    write_atomic(tmp / INDEX, "".join(lines).encode())
    doc = data_yaml_document(out, names)
    write_atomic(tmp / DATA_YAML, yaml.safe_dump(doc, sort_keys=False).encode())
    aqr = np.array([r["aqr"] for r in train], float)
    summary = {
        "split": split.lower(),
        "source": str(src.resolve()),
        "seed": seed,
        "train_frames": len(train),
        "val_frames": len(val),
        "aqr_mean": float(aqr.mean()),
        "aqr_min": float(aqr.min()),
        "aqr_max": float(aqr.max()),
    }
    write_atomic(tmp / CURATION, (json.dumps(summary, indent=2) + "\n").encode())
    os.replace(tmp, out)
    fsync_dir(out.parent)
    return summary

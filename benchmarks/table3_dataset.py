"""Table III, step 2: one dataset from the flights, split by field, curated Q1-Q4 / full / random.

Reads the ``table3_flights`` sweep's finished run folders (``<sweep>/seed=N/run/dataset``,
those with a ``result.json``: a cut-short sweep gives the fields it finished): every
frame of a field with seed < ``--val-from`` goes to train, every frame of the others to
val (held-out fields: no field in both). Writes ``OUT/pool`` and, through
``aqr_field.dataset.curate``, ``OUT/q1 .. q4, full, random`` (each with the pool's whole
val split), and prints how saturated the pool's AQR is. ``OUT/q4ns`` is Q4 ranked by the
non-saturating variant (``aqr_score_unsaturated``; Full and Random do not depend on it).

    python benchmarks/table3_dataset.py runs/sweeps/table3_flights --out runs/table3
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
import yaml

from aqr_field.atomic_io import write_atomic
from aqr_field.dataset.curate import CURATED_SPLITS, curate
from aqr_field.dataset.layout import (
    DATA_YAML,
    INDEX,
    data_yaml_document,
    read_data_yaml,
    read_index,
)
from aqr_field.field.aqr import aqr_score_unsaturated
from aqr_field.sweep.runner import RESULT_FILE


def build_pool(flights: Path, out: Path, val_from: int) -> dict[str, list[int]]:
    """The pool of every finished flight's frames; returns the field seeds of each split."""
    counts = {"train": 0, "val": 0}
    fields: dict[str, list[int]] = {"train": [], "val": []}

    def split_of(seed: int) -> str:
        return "val" if seed >= val_from else "train"

    lines, names = [], None
    for kind in ("images", "labels"):
        for split in counts:
            (out / kind / split).mkdir(parents=True, exist_ok=True)
    for trial in sorted(flights.glob("seed=*"), key=lambda t: int(t.name.split("=", 1)[1])):
        if not (trial / RESULT_FILE).is_file():  # an unfinished flight of a cut-short sweep
            continue
        seed = int(trial.name.split("=", 1)[1])
        fields[split_of(seed)].append(seed)
        src = trial / "run" / "dataset"
        names = names or read_data_yaml(src).get("names")
        split = split_of(seed)
        for r in read_index(src):
            if r.get("image") is None:
                continue
            fid = f"f{seed:03d}-{r['frame_id']}"
            image = f"images/{split}/{fid}{Path(r['image']).suffix}"
            label = f"labels/{split}/{fid}.txt"
            shutil.copyfile(src / r["image"], out / image)
            shutil.copyfile(src / r["label"], out / label)
            rec = {**r, "frame_id": fid, "split": split, "split_by": "caller", "image": image,
                   "label": label, "field_seed": seed}
            lines.append(json.dumps(rec, separators=(",", ":")) + "\n")
            counts[split] += 1
    write_atomic(out / INDEX, "".join(lines).encode())
    doc = data_yaml_document(out, {int(k): v for k, v in dict(names).items()})
    write_atomic(out / DATA_YAML, yaml.safe_dump(doc, sort_keys=False).encode())
    print(f"pool: {counts['train']} train frames from fields {fields['train']}, "
          f"{counts['val']} val frames from fields {fields['val']}")
    return fields


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("flights", help="the table3_flights sweep folder")
    ap.add_argument("--out", required=True)
    ap.add_argument("--val-from", type=int, default=100, help="fields with this seed or more: val")
    args = ap.parse_args()
    out = Path(args.out)
    if out.exists():
        raise SystemExit(f"--out {out} exists; choose a new folder")
    build_pool(Path(args.flights), out / "pool", args.val_from)
    records = read_index(out / "pool")
    aqr = np.array([r["aqr"] for r in records if r["split"] == "train" and r["aqr"] > 0])
    print(f"positive train frames: {aqr.size}; AQR >= 3.75: {np.mean(aqr >= 3.75):.0%}; "
          f"quartile edges {np.round(np.quantile(aqr, [0, .25, .5, .75, 1]), 3).tolist()}")
    splits = [(split, out / "pool", split) for split in CURATED_SPLITS]
    splits.append(("q4", unsaturated_pool(out / "pool", out / "pool-ns"), "q4ns"))
    for split, pool, name in splits:
        s = curate(pool, out / name, split, seed=0)
        print(f"{name}: {s['train_frames']} train frames, AQR {s['aqr_min']:.3f}-"
              f"{s['aqr_max']:.3f} (mean {s['aqr_mean']:.3f}), {s['val_frames']} val frames")


def unsaturated_pool(pool: Path, out: Path) -> Path:
    """The pool with each frame's AQR re-scored by the non-saturating variant (same files)."""
    shutil.copytree(pool, out)
    lines = []
    for r in read_index(out):
        pos = [b for b in r.get("boxes") or [] if int(b[0]) in (1, 2)]
        score = max((aqr_score_unsaturated(*b[1:5]) for b in pos), default=0.0)
        lines.append(json.dumps({**r, "aqr": float(score), "aqr_eq4": r["aqr"]},
                                separators=(",", ":")) + "\n")
    write_atomic(out / INDEX, "".join(lines).encode())
    return out


if __name__ == "__main__":
    main()

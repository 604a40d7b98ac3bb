"""Real airborne photos: the detector from scratch and fine-tuned from the shipped model.

Run: ``nice python benchmarks/bench_real_photos.py [--steps 240] [--init policies/detector.onnx]
[--wheel deepforest-*.whl] [--json FILE]``

The images: NEON airborne RGB (10 cm/px) with Pascal VOC boxes of tree crowns, as the
``deepforest`` wheel on PyPI ships them in ``deepforest/data/`` (read from the wheel
with ``zipfile``; without ``--wheel`` it is fetched with ``pip download --no-deps
deepforest``; deepforest itself is not installed or imported). Training uses only
``2019_YELL_2_528000_4978000_image_crop2`` (2,299 x 2,472 px), validation only
``2019_YELL_2_541000_4977000_image_crop`` (1,249 x 1,035 px); the package's other images
are left for an independent check and were not looked at.

Both images are cut into 640 x 360 tiles (the scout frame's size; training tiles overlap
by 25 %, validation tiles by none); a box cut by a tile is kept, clipped, while half of
it is inside. The same budget of optimizer steps and the same recipe (``aqr-fly
detector train``: augmentation, warm-up and cosine as fractions of the run) trains the
detector from random weights and from ``--init``; the training set has no val split, so
the last step's weights are exported (nothing is chosen on the validation crop). The
two runs train side by side, one process and one torch thread each. Scores:
class-agnostic COCO mAP@0.5 on the validation tiles (every box a "tree", pycocotools),
beside the shipped model as it is.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import cv2
import numpy as np

from aqr_field.dataset.frames import list_frames, read_frame
from aqr_field.perception.detections import Detections
from aqr_field.perception.detector import OnnxDetector
from aqr_field.perception.evaluation import FrameTruth, coco_scores

ROOT = Path(__file__).resolve().parent.parent
TRAIN_IMAGE = "2019_YELL_2_528000_4978000_image_crop2"
VAL_IMAGE = "2019_YELL_2_541000_4977000_image_crop"
TILE = (640, 360)
MIN_VISIBLE = 0.5  # a cut box is kept while this share of it is inside the tile


def wheel_path(given: str | None, tmp: Path) -> Path:
    """The deepforest wheel: ``--wheel``, else ``pip download --no-deps deepforest``."""
    if given:
        return Path(given)
    subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps", "--quiet",
                    "deepforest", "-d", str(tmp)], check=True)
    return next(tmp.glob("deepforest-*.whl"))


def read_sample(wheel: zipfile.ZipFile, stem: str) -> tuple[np.ndarray, np.ndarray]:
    """A sample image (BGR) and its VOC boxes (n, 4) xyxy pixels, from the wheel."""
    data = np.frombuffer(wheel.read(f"deepforest/data/{stem}.png"), np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_COLOR)
    root = ET.fromstring(wheel.read(f"deepforest/data/{stem}.xml"))
    boxes = [[float(o.findtext(f"bndbox/{k}")) for k in ("xmin", "ymin", "xmax", "ymax")]
             for o in root.iter("object")]
    return image, np.array(boxes, float).reshape(-1, 4)


def tiles(image: np.ndarray, boxes: np.ndarray, size: tuple[int, int], overlap: float):
    """Tiles ``size`` (w, h) covering the image (the last row and column flush with its
    edge), each with its boxes clipped and kept while ``MIN_VISIBLE`` of them is inside."""
    h, w = image.shape[:2]
    tw, th = size

    def starts(n: int, t: int) -> list[int]:
        if n <= t:
            return [0]
        step = max(1, int(t * (1 - overlap)))
        out = list(range(0, n - t, step))
        return out + [n - t]

    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    for y0 in starts(h, th):
        for x0 in starts(w, tw):
            clip = (boxes - [x0, y0, x0, y0]).clip(0, [tw, th, tw, th])
            inside = (clip[:, 2] - clip[:, 0]) * (clip[:, 3] - clip[:, 1])
            keep = inside >= MIN_VISIBLE * area
            yield f"x{x0}-y{y0}", image[y0:y0 + th, x0:x0 + tw], clip[keep]


def write_yolo(out: Path, split: str, parts) -> int:
    """Tiles as a YOLO dataset (PNG, class 0 = healthy: "Tree" maps to it)."""
    (out / "images" / split).mkdir(parents=True, exist_ok=True)
    (out / "labels" / split).mkdir(parents=True, exist_ok=True)
    (out / "data.yaml").write_text("path: .\ntrain: images/train\nval: images/val\n"
                                   "names:\n  0: healthy\n  1: diseased\n  2: dead\n")
    n = 0
    for name, tile, boxes in parts:
        th, tw = tile.shape[:2]
        cv2.imwrite(str(out / "images" / split / f"{name}.png"), tile)
        lines = [f"0 {(a + c) / 2 / tw:.6f} {(b + d) / 2 / th:.6f} {(c - a) / tw:.6f} "
                 f"{(d - b) / th:.6f}" for a, b, c, d in boxes]
        (out / "labels" / split / f"{name}.txt").write_text("\n".join(lines) + "\n" * bool(lines))
        n += 1
    return n


def agnostic_scores(model: Path, dataset: Path) -> dict:
    """Class-agnostic COCO scores of ``model`` on ``dataset``'s val tiles."""
    detector = OnnxDetector(model, conf=0.001, threads=1)
    truths, dets = [], []
    for frame in list_frames([dataset], "val"):
        image, truth = read_frame(frame)
        truths.append(FrameTruth(truth.width, truth.height, truth.xyxy,
                                 np.zeros(len(truth.xyxy), int)))
        d = detector.detect(image)
        dets.append(Detections(d.xyxy, d.confidence, np.zeros(len(d.xyxy), int)))
    return coco_scores(truths, dets, 0.25)["overall"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--wheel", help="deepforest wheel (default: pip download it)")
    p.add_argument("--init", default=str(ROOT / "policies" / "detector.onnx"))
    p.add_argument("--steps", type=int, default=240, help="optimizer steps of each run")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--keep", metavar="DIR", help="keep the tiles and models here")
    p.add_argument("--json", metavar="FILE", help="also write the figures here")
    args = p.parse_args()

    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(args.keep or tmp_name)
        tmp.mkdir(parents=True, exist_ok=True)
        with zipfile.ZipFile(wheel_path(args.wheel, tmp)) as wheel:
            train_img, train_boxes = read_sample(wheel, TRAIN_IMAGE)
            val_img, val_boxes = read_sample(wheel, VAL_IMAGE)
        train_set, val_set = tmp / "train-tiles", tmp / "val-tiles"
        n_train = write_yolo(train_set, "train", tiles(train_img, train_boxes, TILE, 0.25))
        n_val = write_yolo(val_set, "val", tiles(val_img, val_boxes, TILE, 0.0))
        print(f"train: {TRAIN_IMAGE} {train_img.shape[1]}x{train_img.shape[0]}, "
              f"{len(train_boxes)} boxes -> {n_train} tiles; val: {VAL_IMAGE} "
              f"{val_img.shape[1]}x{val_img.shape[0]}, {len(val_boxes)} boxes -> {n_val} tiles")

        rows = {"shipped model, as it is": {"model": args.init, "seconds": 0.0}}
        runs = {}
        for name, init in (("from scratch", None), ("fine-tuned from --init", args.init)):
            out = tmp / f"{'scratch' if init is None else 'finetuned'}.onnx"
            argv = ["detector", "train", str(train_set), "--out", str(out), "--steps",
                    str(args.steps), "--batch", str(args.batch), "--lr", str(args.lr),
                    "--seed", str(args.seed), "--run-dir", str(out.with_suffix("")),
                    "--quiet", "--force"]
            if init:
                argv += ["--init", init]
            # the two runs side by side, each its own process (one torch thread each)
            runs[name] = (out, argv, time.perf_counter(),
                          subprocess.Popen([str(Path(sys.executable).parent / "aqr-fly"), *argv],
                                           stdout=subprocess.DEVNULL))
        for name, (out, argv, t0, proc) in runs.items():
            if proc.wait() != 0:
                raise SystemExit(f"{name}: aqr-fly {' '.join(argv)} exited {proc.returncode}")
            rows[name] = {"model": str(out), "seconds": round(time.perf_counter() - t0, 1),
                          "command": "aqr-fly " + " ".join(argv)}
        for row in rows.values():
            row.update(agnostic_scores(Path(row["model"]), val_set))

    print(f"\nclass-agnostic scores on the {n_val} validation tiles ({args.steps} optimizer "
          f"steps of {args.batch} crops each; load {os.getloadavg()[0]:.1f})")
    print(f"{'run':<26} {'mAP@0.5':>8} {'mAP@.5:.95':>10} {'P@0.25':>7} {'R@0.25':>7} "
          f"{'wall s':>7}")
    for name, r in rows.items():
        def f(v):
            return "-" if v is None else f"{v:.3f}"
        print(f"{name:<26} {f(r['ap50']):>8} {f(r['ap50_95']):>10} {f(r['precision']):>7} "
              f"{f(r['recall']):>7} {r['seconds']:>7.0f}")
    scratch, tuned = rows["from scratch"]["ap50"], rows["fine-tuned from --init"]["ap50"]
    print(f"fine-tuned - from scratch: {tuned - scratch:+.3f} mAP@0.5 "
          f"(goals: >= 0.4, and fine-tuned >= scratch + 0.05)")
    if args.json:
        Path(args.json).write_text(json.dumps({"steps": args.steps, "rows": rows,
                                               "train_tiles": n_train, "val_tiles": n_val},
                                              indent=2))


if __name__ == "__main__":
    main()

"""Sliced detection (SAHI) against one whole-frame pass, on frames larger than the model's input.

A camera with more pixels than the detector's 640 x 368 input (a 1280 x 720 stream, an
orthophoto) is shrunk to fit when detected in one pass, and its plants shrink with it.
Here rendered frames of fresh fields at twice the scout's altitude and twice its width
(30 m, 1280 x 720: the plants the size in pixels the model was trained on at 15 m, 640 x
360) are scored three ways with pycocotools: the whole frame in one pass (the baseline),
sliced into 640 x 360 windows (``perception.slicing.detect_sliced``, 0.2 overlap) with
the whole-frame pass merged in (SAHI's default) and without it (ours).

    nice python benchmarks/bench_sliced_detection.py [--fields 3] [--frames-per-field 8]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from aqr_field.dataset.frames import list_frames, read_frame
from aqr_field.dataset.scout_frames import generate_scout_frames
from aqr_field.perception.detector import OnnxDetector
from aqr_field.perception.evaluation import coco_scores
from aqr_field.perception.slicing import detect_sliced

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=str(ROOT / "policies" / "detector.onnx"))
    parser.add_argument("--fields", type=int, default=3)
    parser.add_argument("--frames-per-field", type=int, default=8)
    parser.add_argument("--altitude", type=float, default=30.0)
    parser.add_argument("--width", type=int, default=1280)
    parser.add_argument("--seed", type=int, default=3000, help="fresh fields (default 3000)")
    args = parser.parse_args()
    height = round(args.width * 9 / 16)
    detector = OnnxDetector(args.model, conf=0.001, threads=1)
    with tempfile.TemporaryDirectory() as tmp:
        generate_scout_frames(Path(tmp) / "set", args.fields, altitude_m=args.altitude,
                              frames_per_field=args.frames_per_field, seed=args.seed,
                              width_px=args.width, height_px=height, val_frac=0.0)
        frames = [read_frame(f) for split in ("train", "val")
                  for f in list_frames([Path(tmp) / "set"], split)]
    ways = {
        "whole frame, one pass (baseline)": lambda im: detector.detect(im),
        "sliced 640x360, overlap 0.2, + whole frame (SAHI's default)": lambda im: detect_sliced(
            detector, im, (640, 360), 0.2, full_frame=True),
        "sliced 640x360, overlap 0.2, windows only (ours)": lambda im: detect_sliced(
            detector, im, (640, 360), 0.2),
    }
    print(f"{len(frames)} frames {args.width}x{height} at {args.altitude:g} m, fields "
          f"{args.seed}..{args.seed + args.fields - 1}; model {args.model}")
    print("| detection | mAP@0.5 | diseased AP50 | dead AP50 | diseased + dead P / R @ 0.25 "
          "| CPU ms / frame |")
    print("|---|---|---|---|---|---|")
    base = None
    for name, run in ways.items():
        t0 = time.process_time()
        dets = [run(image) for image, _ in frames]
        ms = 1000 * (time.process_time() - t0) / len(frames)
        s = coco_scores([truth for _, truth in frames], dets, 0.25)
        ap = s["overall"]["ap50"]
        base = ap if base is None else base
        pos = s["positives"]
        print(f"| {name} | {ap:.3f} ({ap / base:.2f}x) | {s['classes']['diseased']['ap50']:.3f} "
              f"| {s['classes']['dead']['ap50']:.3f} | {pos['precision']:.3f} / "
              f"{pos['recall']:.3f} | {ms:.0f} |")


if __name__ == "__main__":
    main()

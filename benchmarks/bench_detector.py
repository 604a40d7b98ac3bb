"""The scout detector on held-out fields: COCO mAP and ms per frame beside the rate the scout needs.

Run: ``taskset -c 0 nice python benchmarks/bench_detector.py [--model policies/detector.onnx]
[--fields 20 --frames-per-field 10 --seed 1000] [--look sim|random] [--robustness]``

Quality: frames of ``--fields`` fresh plantations drawn from a seed training never used
(the default set is drawn from seed 0), rendered at the scout's altitude as ``aqr-fly
dataset generate`` renders them, scored with pycocotools (``aqr-fly detector eval``'s
code). Speed: the whole flight-time call (letterbox, onnxruntime on one thread, NMS,
scaling) per frame, pinned to one core. Baseline: the frame rate the mission's scout
route needs so every plant is in at least two frames (the along-track footprint at
scout altitude, half of it per frame, at cruise speed), read from ``--mission``.

``--robustness`` (issue 24): the same frames with their colours changed as another camera
or day would (saturation x0.6 / x1.4, hue -10 / +10 deg, brightness x0.6 / x1.4), the
diseased + dead AP@0.5 of each as a ratio of the unchanged frames' (goal >= 0.9); and
fresh fields rendered at 10, 15, 20 and 25 m (``--alt-fields``), mAP@0.5 each (goal >=
0.85). ``--look`` picks the held-out frames' look: the simulator's field (``sim``, the
default, what flights see) or every field its own (``random``).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core, as the target says

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from aqr_field.cli.detector import print_scores  # noqa: E402
from aqr_field.dataset.frames import list_frames, read_frame  # noqa: E402
from aqr_field.dataset.scout_frames import generate_scout_frames  # noqa: E402
from aqr_field.field.camera import Camera  # noqa: E402
from aqr_field.mission import load_mission  # noqa: E402
from aqr_field.perception.detector import OnnxDetector  # noqa: E402
from aqr_field.perception.evaluation import coco_scores  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def needed_rate_hz(mission_path: Path, camera: Camera) -> tuple[float, dict]:
    """Frames per second for every plant to be in two frames along the scout's track."""
    mission = load_mission(mission_path)
    altitude, speed = mission.altitudes.scout_m, mission.speeds.cruise_m_s
    footprint = 2 * altitude * math.tan(math.radians(camera.vfov_deg) / 2)
    rate = speed / (footprint / 2)
    return rate, {"altitude_m": altitude, "cruise_m_s": speed,
                  "along_track_footprint_m": round(footprint, 2)}


PERTURBATIONS = {  # name: (saturation gain, hue shift deg, brightness gain)
    "saturation x0.6": (0.6, 0, 1.0), "saturation x1.4": (1.4, 0, 1.0),
    "hue -10 deg": (1.0, -10, 1.0), "hue +10 deg": (1.0, 10, 1.0),
    "brightness x0.6": (1.0, 0, 0.6), "brightness x1.4": (1.0, 0, 1.4),
}


def perturb(image: np.ndarray, saturation: float, hue_deg: float, brightness: float):
    """The frame's colours changed in HSV (OpenCV's 8-bit hue: 2 degrees a step)."""
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV).astype(np.float32)
    hsv[..., 0] = (hsv[..., 0] + hue_deg / 2) % 180
    hsv[..., 1] = np.clip(hsv[..., 1] * saturation, 0, 255)
    hsv[..., 2] = np.clip(hsv[..., 2] * brightness, 0, 255)
    return cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2BGR)


def robustness(model: str, images, truths, args, camera: Camera) -> dict:
    """Colour perturbations (positives' AP ratio) and altitudes (mAP) on held-out fields."""
    ranked = OnnxDetector(model, conf=0.001, threads=1)
    base = coco_scores(truths, [ranked.detect(im) for im in images], args.conf)
    ref = base["positives"]["ap50"]
    out = {"unchanged": {"positives_ap50": ref, "map50": base["overall"]["ap50"]}}
    print(f"\n{'frames':<22} {'dis+dead AP50':>13} {'ratio':>6} {'mAP50':>6}")
    print(f"{'unchanged':<22} {ref:>13.3f} {1.0:>6.2f} {base['overall']['ap50']:>6.3f}")
    for name, (sat, hue, val) in PERTURBATIONS.items():
        dets = [ranked.detect(perturb(im, sat, hue, val)) for im in images]
        s = coco_scores(truths, dets, args.conf)
        pos = s["positives"]["ap50"]
        out[name] = {"positives_ap50": pos, "ratio": pos / ref, "map50": s["overall"]["ap50"]}
        print(f"{name:<22} {pos:>13.3f} {pos / ref:>6.2f} {s['overall']['ap50']:>6.3f}")
    for altitude in (10.0, 15.0, 20.0, 25.0):
        with tempfile.TemporaryDirectory() as tmp:
            generate_scout_frames(Path(tmp) / "alt", args.alt_fields, altitude_m=altitude,
                                  frames_per_field=args.frames_per_field, seed=args.seed + 500,
                                  width_px=camera.width_px, height_px=camera.height_px,
                                  look=args.look)
            frames = [f for split in ("train", "val")
                      for f in list_frames([Path(tmp) / "alt"], split)]
            pairs = [read_frame(f) for f in frames]
        s = coco_scores([t for _, t in pairs], [ranked.detect(im) for im, _ in pairs],
                        args.conf)
        out[f"{altitude:g} m"] = {"map50": s["overall"]["ap50"],
                                  "positives_ap50": s["positives"]["ap50"],
                                  "dead_ap50": s["classes"]["dead"]["ap50"]}
        print(f"{f'{altitude:g} m (+-10 %)':<22} {s['positives']['ap50']:>13.3f} {'':>6} "
              f"{s['overall']['ap50']:>6.3f}   dead AP50 {s['classes']['dead']['ap50']:.3f}")
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=str(ROOT / "policies" / "detector.onnx"))
    p.add_argument("--mission", default=str(ROOT / "missions" / "demo.yaml"))
    p.add_argument("--fields", type=int, default=20)
    p.add_argument("--frames-per-field", type=int, default=10)
    p.add_argument("--seed", type=int, default=1000, help="field seed (training used 0)")
    p.add_argument("--conf", type=float, default=0.25)
    p.add_argument("--core", type=int, default=0, help="pin to this core (-1: do not pin)")
    p.add_argument("--look", choices=["sim", "random"], default="sim",
                   help="held-out frames: the simulator's field (default) or random looks")
    p.add_argument("--robustness", action="store_true",
                   help="also colour perturbations and altitudes 10-25 m")
    p.add_argument("--alt-fields", type=int, default=6, help="fields per altitude")
    p.add_argument("--json", metavar="FILE", help="also write the figures here")
    args = p.parse_args()
    if args.core >= 0:
        os.sched_setaffinity(0, {args.core})

    camera = Camera(640, 360)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        generate_scout_frames(Path(tmp) / "held-out", args.fields,
                              frames_per_field=args.frames_per_field, seed=args.seed,
                              width_px=camera.width_px, height_px=camera.height_px,
                              look=args.look)
        render_s = time.perf_counter() - t0
        frames = [f for split in ("train", "val")
                  for f in list_frames([Path(tmp) / "held-out"], split)]
        images, truths = zip(*(read_frame(f) for f in frames), strict=True)

    ranked = OnnxDetector(args.model, conf=0.001, threads=1)  # COCO ranks boxes down to here
    scores = coco_scores(truths, [ranked.detect(image) for image in images], args.conf)
    scores.update(model=args.model, dataset=f"{args.fields} held-out fields (seed {args.seed}, "
                  f"{args.look} look)", split="all")
    print_scores(scores)
    robust = robustness(args.model, images, truths, args, camera) if args.robustness else None

    # speed at the operating threshold, as flight runs it; wall and this thread's CPU time
    detector = OnnxDetector(args.model, conf=args.conf, threads=1)
    detector.detect(images[0])  # warm up
    ms, cpu_ms = [], []
    for image in images:
        t0, c0 = time.perf_counter(), time.thread_time()
        detector.detect(image)
        ms.append(1000 * (time.perf_counter() - t0))
        cpu_ms.append(1000 * (time.thread_time() - c0))

    rate, route = needed_rate_hz(Path(args.mission), camera)
    median, p95 = float(np.median(ms)), float(np.percentile(ms, 95))
    cpu_median = float(np.median(cpu_ms))
    detector_hz = 1000 / median
    print(f"frames: {len(frames)} from {args.fields} fields ({render_s:.0f} s to render)")
    print(f"model: {args.model}, input {detector.input_size[0]}x{detector.input_size[1]}, "
          f"{detector.model_bytes / 1024:.0f} KiB")
    print(f"inference (letterbox + onnxruntime 1 thread + NMS), one core: median "
          f"{median:.1f} ms, p95 {p95:.1f} ms wall per 640x360 frame ({cpu_median:.1f} ms CPU) "
          f"= {detector_hz:.0f} frames/s")
    print(f"needed by the scout ({route['cruise_m_s']} m/s at {route['altitude_m']} m, "
          f"{route['along_track_footprint_m']} m footprint, two views per plant): "
          f"{rate:.2f} frames/s")
    print(f"ratio: detector / needed = {detector_hz / rate:.0f}x")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "scores": scores, "ms_median": median, "ms_p95": p95, "cpu_ms_median": cpu_median,
            "needed_hz": rate,
            "ratio": detector_hz / rate, "route": route, "frames": len(frames),
            "robustness": robust}, indent=2))


if __name__ == "__main__":
    main()

"""The scout detector on held-out fields: COCO mAP and ms per frame beside the rate the scout needs.

Run: ``taskset -c 0 nice python benchmarks/bench_detector.py [--model policies/detector.onnx]
[--fields 20 --frames-per-field 10 --seed 1000]``

Quality: frames of ``--fields`` fresh plantations drawn from a seed training never used
(the default set is drawn from seed 0), rendered at the scout's altitude as ``aqr-fly
dataset generate`` renders them, scored with pycocotools (``aqr-fly detector eval``'s
code). Speed: the whole flight-time call (letterbox, onnxruntime on one thread, NMS,
scaling) per frame, pinned to one core. Baseline: the frame rate the mission's scout
route needs so every plant is in at least two frames (the along-track footprint at
scout altitude, half of it per frame, at cruise speed), read from ``--mission``.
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


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=str(ROOT / "policies" / "detector.onnx"))
    p.add_argument("--mission", default=str(ROOT / "missions" / "demo.yaml"))
    p.add_argument("--fields", type=int, default=20)
    p.add_argument("--frames-per-field", type=int, default=10)
    p.add_argument("--seed", type=int, default=1000, help="field seed (training used 0)")
    p.add_argument("--conf", type=float, default=0.25)
    p.add_argument("--core", type=int, default=0, help="pin to this core (-1: do not pin)")
    p.add_argument("--json", metavar="FILE", help="also write the figures here")
    args = p.parse_args()
    if args.core >= 0:
        os.sched_setaffinity(0, {args.core})

    camera = Camera(640, 360)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        generate_scout_frames(Path(tmp) / "held-out", args.fields,
                              frames_per_field=args.frames_per_field, seed=args.seed,
                              width_px=camera.width_px, height_px=camera.height_px)
        render_s = time.perf_counter() - t0
        frames = [f for split in ("train", "val")
                  for f in list_frames([Path(tmp) / "held-out"], split)]
        images, truths = zip(*(read_frame(f) for f in frames), strict=True)

    ranked = OnnxDetector(args.model, conf=0.001, threads=1)  # COCO ranks boxes down to here
    scores = coco_scores(truths, [ranked.detect(image) for image in images], args.conf)
    scores.update(model=args.model, dataset=f"{args.fields} held-out fields (seed {args.seed})",
                  split="all")
    print_scores(scores)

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
            "ratio": detector_hz / rate, "route": route, "frames": len(frames)}, indent=2))


if __name__ == "__main__":
    main()

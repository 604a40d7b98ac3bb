"""Frames per second: render + label at 1920x1080 and 640x360, and label-only, on one core.

A frame is what a rehearsal produces per capture: the renderer's image of a 30 x 50
plantation (1,500 plants) and the camera module's YOLO boxes, over a mix of poses
(capture at 4 m nadir, orbit passes at 0.5 m and 2.0 m, scout at 15 m). Label-only
is the image-less mode (boxes from ``project_plants``, no pixels). JPEG encoding (the
dataset writer's cost on top) is timed too. All measured in one run; ratios printed.

    python benchmarks/bench_render.py [--frames 40]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from aqr_field.field.camera import Camera, camera_extrinsics, project_plants  # noqa: E402
from aqr_field.vehicles.base import CameraPoseStamp  # noqa: E402
from sim_backend.plantation import generate_plantation  # noqa: E402
from sim_backend.renderer import render  # noqa: E402


def poses(plants, n: int, rng: np.random.Generator) -> list[CameraPoseStamp]:
    out = []
    positive = np.flatnonzero(plants.positive)
    for k in range(n):
        i = int(rng.choice(positive))
        x, y, h = float(plants.x_m[i]), float(plants.y_m[i]), float(plants.height_m[i])
        kind = k % 4
        if kind == 0:  # capture, nadir at 4 m
            out.append(CameraPoseStamp(x + rng.normal(0, 1), y + rng.normal(0, 1), 4.0, 0.0, -90.0))
        elif kind in (1, 2):  # orbit passes: 1.2 m out, aimed at the plant centroid
            up = 0.5 if kind == 1 else 2.0
            az = rng.uniform(0, 2 * math.pi)
            pitch = -math.degrees(math.atan2(up - h / 2, 1.2))
            out.append(
                CameraPoseStamp(
                    x + 1.2 * math.sin(az),
                    y + 1.2 * math.cos(az),
                    up,
                    (math.degrees(az) + 180) % 360,
                    pitch,
                )
            )
        else:  # scout at 15 m
            out.append(CameraPoseStamp(x, y, 15.0, 0.0, -90.0))
    return out


def fps(fn, items) -> float:
    fn(items[0])  # warm caches (ground texture, sensor noise)
    t0 = time.perf_counter()
    for item in items:
        fn(item)
    return len(items) / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40, help="frames per measurement")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    rng = np.random.default_rng(0)
    plants = generate_plantation(0)
    frames = poses(plants, args.frames, rng)
    results = {}
    for w, h in ((1920, 1080), (640, 360)):
        cam = Camera(w, h)
        K = cam.intrinsics()

        def render_and_label(pose, cam=cam, K=K, w=w, h=h):
            R, t = camera_extrinsics(pose)
            image = render(K, R, t, w, h, plants, rng)
            return image, project_plants(cam, pose, plants)

        results[f"render+label {w}x{h}"] = fps(render_and_label, frames)
        image = render_and_label(frames[0])[0]
        results[f"JPEG q95 encode {w}x{h}"] = fps(
            lambda _, im=image: cv2.imencode(".jpg", im, [cv2.IMWRITE_JPEG_QUALITY, 95]), frames
        )
    cam = Camera()
    results["label-only (any size)"] = fps(lambda pose: project_plants(cam, pose, plants), frames)

    print(
        f"plantation: {len(plants)} plants; {args.frames} frames (capture/orbit/scout mix); "
        f"one core (cv2.setNumThreads(1), BLAS threads 1)"
    )
    base = results["render+label 1920x1080"]
    for name, value in results.items():
        print(f"  {name:28s} {value:9.1f} frames/s   x{value / base:7.2f} vs render+label 1080p")
    print(
        f"  640x360 is x{results['render+label 640x360'] / base:.2f} the 1080p rate; label-only "
        f"is x{results['label-only (any size)'] / results['render+label 640x360']:.1f} the "
        "640x360 rate"
    )


if __name__ == "__main__":
    main()

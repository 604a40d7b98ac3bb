"""Scout-altitude training frames rendered from fresh simulated plantations, split by field.

The default detector learns from these (SPEC "Perception"): each field is a new
plantation (Table I stages, contagion), photographed from random poses over it at the
scout's altitude (+-10 %), any yaw, the gimbal near the mission's pitch, with the
renderer's images and the simulator's labels (``aqr_field.vehicles.sim.label_view``).
Whole fields go to train or val, never both, so validation measures plantations the
detector never saw. ``look="random"`` (the default) gives every field its own ground,
plants and camera (``sim_backend.looks.FieldLook.random``) and bends each frame and its
labels through a slightly different lens; ``look="sim"`` draws the simulator's own field.
Altitudes are drawn in ``[altitude_m, altitude_max_m]`` when a maximum is given.

Area floor: at 15 m a dead plant's box is about 0.5 % of the frame, so the capture
frames' 0.5 % floor would drop half of them; scout frames keep boxes down to
``SCOUT_MIN_AREA_FRAC`` (0.1 %, about 15 x 15 px at 640 x 360): every whole plant but
the smallest seedlings, and plants cut by the frame's edge down to a sliver.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pymap3d

from aqr_field.atomic_io import write_atomic
from aqr_field.dataset.writer import DatasetWriter
from aqr_field.errors import DatasetError
from aqr_field.field.camera import CLASS_NAMES, Camera, camera_extrinsics
from aqr_field.vehicles.base import CameraPoseStamp
from aqr_field.vehicles.sim import label_view, view_reach_m
from sim_backend.looks import FieldLook, lens_distort
from sim_backend.plantation import generate_plantation
from sim_backend.renderer import render

__all__ = ["SCOUT_MIN_AREA_FRAC", "generate_scout_frames", "val_fields"]

SCOUT_MIN_AREA_FRAC = 0.001
ALTITUDE_JITTER = 0.10  # +- share of the altitude: baro, terrain and mission differences
PITCH_JITTER_DEG = 3.0
# frames are placed in the demo's part of the world so their lat/lon are plausible
ORIGIN_LAT, ORIGIN_LON, ORIGIN_ALT = -20.5400, -47.4010, 1000.0


def val_fields(fields: int, val_frac: float) -> list[int]:
    """The field numbers that go to val: the last ``round(fields * val_frac)``, at least one
    when there are two fields or more (fields are drawn independently, so the last are as
    random as any)."""
    n_val = round(fields * val_frac)
    if fields >= 2:
        n_val = min(max(n_val, 1), fields - 1)
    return list(range(fields - n_val, fields))


LOOKS = ("random", "sim")


def scout_pose(field, altitude_m: float, pitch_deg: float, rng,
               altitude_max_m: float | None = None) -> CameraPoseStamp:
    """A random scout camera pose over ``field`` (ENU metres, degrees): at ``altitude_m``
    +- ``ALTITUDE_JITTER``, or uniform up to ``altitude_max_m`` when given."""
    if altitude_max_m is None:
        up = altitude_m * rng.uniform(1 - ALTITUDE_JITTER, 1 + ALTITUDE_JITTER)
    else:
        up = rng.uniform(altitude_m, altitude_max_m)
    pitch = float(np.clip(pitch_deg + rng.uniform(-PITCH_JITTER_DEG, PITCH_JITTER_DEG), -90, 0))
    return CameraPoseStamp(
        float(rng.uniform(0, field.width_m)), float(rng.uniform(0, field.length_m)),
        float(up), float(rng.uniform(0, 360)), pitch,
    )


def generate_scout_frames(
    out: str | Path,
    fields: int,
    *,
    altitude_m: float = 15.0,
    altitude_max_m: float | None = None,
    look: str = "random",
    frames_per_field: int = 30,
    seed: int = 0,
    width_px: int = 640,
    height_px: int = 360,
    hfov_deg: float = 60.0,
    pitch_deg: float = -90.0,
    val_frac: float = 0.2,
    min_area_frac: float = SCOUT_MIN_AREA_FRAC,
    on_frame: Callable[[int], None] | None = None,
) -> dict:
    """Render ``fields * frames_per_field`` labelled scout frames into a new YOLO dataset.

    Field ``i`` is ``generate_plantation(default_rng([seed, i]))``; its frames' poses and
    light come from ``default_rng([seed, i, 1])``, its look from ``[seed, i, 2]`` and
    each frame's lens from ``[seed, i, 3]``. Returns a summary (frames, boxes per class
    and split, the val fields), also written as ``generate.json``.
    """
    if look not in LOOKS:
        raise DatasetError(f"--look: {look!r} is not one of {', '.join(LOOKS)}")
    if altitude_max_m is not None and altitude_max_m < altitude_m:
        raise DatasetError(f"--altitude-max: {altitude_max_m:g} m is below --altitude "
                           f"{altitude_m:g} m")
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise DatasetError(f"--out: {out} exists and is not an empty folder (nothing "
                           "overwritten)")
    if fields < 1 or frames_per_field < 1:
        raise DatasetError("--fields and --frames-per-field: need at least 1 each")
    camera = Camera(int(width_px), int(height_px), float(hfov_deg))
    K = camera.intrinsics()
    held_out = set(val_fields(fields, val_frac))
    boxes_per = {split: [0, 0, 0] for split in ("train", "val")}
    frames_per = {"train": 0, "val": 0}
    with DatasetWriter(out, seed=seed, val_frac=val_frac, image_format="jpg") as writer:
        for i in range(fields):
            split = "val" if i in held_out else "train"
            plants = generate_plantation(np.random.default_rng([seed, i]))
            rng = np.random.default_rng([seed, i, 1])
            field_look = (FieldLook.random(np.random.default_rng([seed, i, 2]))
                          if look == "random" else None)
            lens_rng = np.random.default_rng([seed, i, 3])
            for k in range(frames_per_field):
                pose = scout_pose(plants, altitude_m, pitch_deg, rng, altitude_max_m)
                near = plants.query_radius(pose.east_m, pose.north_m, view_reach_m(camera, pose))
                view = plants.subset(near)
                boxes, _ = label_view(camera, pose, view, min_area_frac)
                R, t = camera_extrinsics(pose)
                image = render(K, R, t, camera.width_px, camera.height_px, view,
                               int(rng.integers(2**63)), look=field_look)
                if field_look is not None and field_look.distortion_k1 > 0:
                    image, boxes = _through_lens(image, boxes, K, field_look.distortion_k1
                                                 * lens_rng.uniform(-1.0, 1.0), min_area_frac)
                lat, lon, _ = pymap3d.enu2geodetic(
                    pose.east_m, pose.north_m, pose.up_m, ORIGIN_LAT, ORIGIN_LON, ORIGIN_ALT
                )
                writer.write_frame(
                    image, boxes, source="scout", pose=pose, lat=float(lat), lon=float(lon),
                    alt_rel=pose.up_m, time_s=float(k), aqr=None,
                    mission=f"generated-field{i:04d}", frame_id=f"field{i:04d}-{k:04d}",
                    split=split,
                )
                frames_per[split] += 1
                for b in boxes:
                    boxes_per[split][b.class_id] += 1
                if on_frame:
                    on_frame(i * frames_per_field + k + 1)
    summary = {
        "fields": fields,
        "frames_per_field": frames_per_field,
        "seed": seed,
        "altitude_m": altitude_m,
        "altitude_min_m": (altitude_m * (1 - ALTITUDE_JITTER) if altitude_max_m is None
                           else altitude_m),
        "altitude_max_m": (altitude_m * (1 + ALTITUDE_JITTER) if altitude_max_m is None
                           else altitude_max_m),
        "look": look,
        "pitch_deg": pitch_deg,
        "image": [camera.width_px, camera.height_px],
        "hfov_deg": hfov_deg,
        "min_area_frac": min_area_frac,
        "val_fields": sorted(held_out),
        "frames": frames_per,
        "boxes": {s: dict(zip(CLASS_NAMES, v, strict=True)) for s, v in boxes_per.items()},
    }
    write_atomic(out / "generate.json", (json.dumps(summary, indent=2) + "\n").encode())
    return summary


def _through_lens(image, boxes, K, k1: float, min_area_frac: float):
    """The frame and its labels through a radial lens (``lens_distort``); a label the lens
    shrinks under the area floor is dropped, as ``label_view`` would have."""
    h, w = image.shape[:2]
    xyxy = np.array([[(b.cx - b.w / 2) * w, (b.cy - b.h / 2) * h, (b.cx + b.w / 2) * w,
                      (b.cy + b.h / 2) * h] for b in boxes]).reshape(-1, 4)
    image, bent = lens_distort(image, xyxy, K, k1)
    bent_boxes = [dataclasses.replace(b, cx=(x0 + x1) / 2 / w, cy=(y0 + y1) / 2 / h,
                                      w=(x1 - x0) / w, h=(y1 - y0) / h)
                  for b, (x0, y0, x1, y1) in zip(boxes, bent, strict=True)]
    return image, [b for b in bent_boxes if b.w * b.h >= min_area_frac]

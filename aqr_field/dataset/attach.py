"""The camera's own photos (its SD card) put into a run's dataset, matched to its frames.

On a real drone a capture frame carries pixels only when the camera serves an http(s)
URL; otherwise the dataset holds the frame's pose, time and projected labels, and the
photo stays on the card. Matching, by EXIF (read with exifread):

* each frame's time is the flight clock's: its segment's ``run_start`` / ``resume``
  wall time plus the frame's ``time_s`` (the journal's ``frame`` events say which
  segment took it); each photo's is ``DateTimeOriginal`` + ``SubSecTimeOriginal``, on
  the camera's clock, whose offset (time zone, drift) is unknown;
* the offset is the one that pairs the most photos with frames within ``tolerance_s``,
  among pairs whose EXIF GPS (when the photo has one) lies within ``gps_gate_m`` of the
  frame's position; then photos and frames are paired one to one (Hungarian, scipy)
  on their time residual, and the offset re-estimated as the median residual of the
  pairs, twice;
* a matched photo's bytes are copied unchanged (EXIF kept) to the frame's image path,
  its label written from the index's boxes, and the index rewritten atomically with
  the image, its size and the photo it came from. Unmatched photos and frames are
  reported, never guessed.
"""

from __future__ import annotations

import calendar
import json
import math
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import cv2
import exifread
import numpy as np
from scipy.optimize import linear_sum_assignment

from aqr_field.atomic_io import write_atomic
from aqr_field.dataset.layout import INDEX, image_relpath, label_relpath, read_index
from aqr_field.errors import DatasetError
from aqr_field.field.camera import Box
from aqr_field.flight.journal import JOURNAL, read_journal

__all__ = ["Photo", "AttachResult", "read_photo", "match_photos", "attach_photos"]

PHOTO_SUFFIXES = (".jpg", ".jpeg")
TOLERANCE_S = 1.0  # trigger-to-exposure latency and the two clocks' jitter
GPS_GATE_M = 15.0  # a photo's own GPS fix against the frame's position (two receivers)
_EARTH_R_M = 6_371_000.0


@dataclass(frozen=True)
class Photo:
    """One camera file: its path, EXIF time (camera clock, s since the epoch) and GPS."""

    path: Path
    time_s: float | None
    lat: float | None
    lon: float | None


@dataclass
class AttachResult:
    """What matched: frame id -> photo, the camera clock's offset, what did not match."""

    pairs: dict[str, Photo] = field(default_factory=dict)
    offset_s: float | None = None  # camera clock minus flight clock
    unmatched_photos: list[Photo] = field(default_factory=list)
    unmatched_frames: list[str] = field(default_factory=list)
    residual_s: float | None = None  # the largest |time residual| of a pair


def _ratio(value) -> float:
    return float(value.num) / float(value.den) if value.den else math.nan


def _degrees(tags: dict, key: str) -> float | None:
    value, ref = tags.get(f"GPS {key}"), tags.get(f"GPS {key}Ref")
    if value is None or not getattr(value, "values", None) or len(value.values) != 3:
        return None
    d, m, s = (_ratio(v) for v in value.values)
    deg = d + m / 60.0 + s / 3600.0
    sign = -1.0 if ref is not None and str(ref.values).strip().upper() in ("S", "W") else 1.0
    return sign * deg if math.isfinite(deg) else None


def read_photo(path: Path) -> Photo:
    """A photo's EXIF time and GPS (None where the file has none)."""
    with open(path, "rb") as fh:
        tags = exifread.process_file(fh, details=False)
    when = None
    stamp = tags.get("EXIF DateTimeOriginal") or tags.get("Image DateTime")
    if stamp is not None:
        try:
            naive = datetime.strptime(str(stamp.values).strip(), "%Y:%m:%d %H:%M:%S")
        except ValueError:
            naive = None
        if naive is not None:
            when = float(calendar.timegm(naive.timetuple()))
            sub = str(getattr(tags.get("EXIF SubSecTimeOriginal"), "values", "")).strip()
            if sub.isdigit():
                when += int(sub) / 10 ** len(sub)
    return Photo(path, when, _degrees(tags, "GPSLatitude"), _degrees(tags, "GPSLongitude"))


def _frame_times(run: Path, records: list[dict]) -> dict[str, float]:
    """Flight-clock time (s since the epoch) of each indexed frame the journal placed."""
    segment_wall = segment_t0 = None
    segment_of: dict[str, tuple[float, float]] = {}
    for e in read_journal(run / JOURNAL):
        if e.get("ev") in ("run_start", "resume") and isinstance(e.get("wall"), (int, float)):
            segment_wall, segment_t0 = float(e["wall"]), float(e.get("time_s") or 0.0)
        elif e.get("ev") == "frame" and segment_wall is not None:
            segment_of[str(e.get("frame_id"))] = (segment_wall, segment_t0)
    times = {}
    for r in records:
        seg = segment_of.get(r["frame_id"])
        if seg is not None and isinstance(r.get("time_s"), (int, float)):
            times[r["frame_id"]] = seg[0] + float(r["time_s"]) - seg[1]
    return times


def _distance_m(lat1, lon1, lat2, lon2) -> np.ndarray:
    """Haversine ground distance, metres (photos a few metres from frames: ample)."""
    p1, p2 = np.radians(lat1), np.radians(lat2)
    a = (np.sin((p2 - p1) / 2) ** 2
         + np.cos(p1) * np.cos(p2) * np.sin(np.radians(lon2 - lon1) / 2) ** 2)
    return 2 * _EARTH_R_M * np.arcsin(np.sqrt(np.clip(a, 0, 1)))


def match_photos(photos: list[Photo], frames: dict[str, tuple[float, float, float]],
                 tolerance_s: float = TOLERANCE_S, gps_gate_m: float = GPS_GATE_M
                 ) -> AttachResult:
    """Pair photos with frames (frame id -> (time s, lat, lon)) under one clock offset."""
    timed = [p for p in photos if p.time_s is not None]
    ids = list(frames)
    result = AttachResult(unmatched_photos=[p for p in photos if p.time_s is None])
    if not timed or not ids:
        result.unmatched_photos = list(photos)
        result.unmatched_frames = ids
        return result
    tp = np.array([p.time_s for p in timed])
    tf = np.array([frames[i][0] for i in ids])
    lat_p = np.array([np.nan if p.lat is None else p.lat for p in timed])
    lon_p = np.array([np.nan if p.lon is None else p.lon for p in timed])
    lat_f = np.array([frames[i][1] for i in ids])
    lon_f = np.array([frames[i][2] for i in ids])
    dist = _distance_m(lat_p[:, None], lon_p[:, None], lat_f[None, :], lon_f[None, :])
    near = ~(dist > gps_gate_m)  # NaN (a photo without GPS) passes the gate
    diff = tp[:, None] - tf[None, :]

    # the offset that pairs the most: a window of 2 x tolerance slid over the sorted
    # differences of every gated pair
    d = np.sort(diff[near])
    if d.size == 0:
        result.unmatched_photos = list(photos)
        result.unmatched_frames = ids
        return result
    ends = np.searchsorted(d, d + 2 * tolerance_s, side="right")
    best = int(np.argmax(ends - np.arange(d.size)))
    offset = float(np.median(d[best:ends[best]]))
    pairs: list[tuple[int, int]] = []
    for _ in range(3):
        residual = np.abs(diff - offset)
        ok = near & (residual <= tolerance_s)
        cost = np.where(ok, residual, 1e6)
        rows, cols = linear_sum_assignment(cost)
        pairs = [(r, c) for r, c in zip(rows, cols, strict=True) if ok[r, c]]
        if not pairs:
            break
        offset = float(np.median([diff[r, c] for r, c in pairs]))
    result.offset_s = offset if pairs else None
    result.pairs = {ids[c]: timed[r] for r, c in pairs}
    result.residual_s = max((abs(diff[r, c] - offset) for r, c in pairs), default=None)
    matched_photos = {r for r, _ in pairs}
    result.unmatched_photos += [p for k, p in enumerate(timed) if k not in matched_photos]
    result.unmatched_frames = [i for i in ids if i not in result.pairs]
    return result


def attach_photos(run_dir: str | Path, photos_dir: str | Path,
                  tolerance_s: float = TOLERANCE_S) -> AttachResult:
    """Match ``photos_dir``'s JPEGs to the run's capture and orbit frames that hold no
    image, and put each matched photo into the dataset (see the module docstring)."""
    run, folder = Path(run_dir), Path(photos_dir)
    dataset = run / "dataset"
    if not (run / JOURNAL).is_file() or not (dataset / INDEX).is_file():
        raise DatasetError(f"{run}: not a flight's run folder (needs {JOURNAL} and "
                           f"dataset/{INDEX})")
    if not folder.is_dir():
        raise DatasetError(f"{folder}: no such folder of photos")
    files = sorted(p for p in folder.rglob("*") if p.suffix.lower() in PHOTO_SUFFIXES
                   and p.is_file())
    if not files:
        raise DatasetError(f"{folder}: no JPEG photos (.jpg, .jpeg) in it")
    records = read_index(dataset)
    open_frames = [r for r in records if r.get("source") in ("capture", "orbit")
                   and not r.get("image")]
    times = _frame_times(run, open_frames)
    frames = {r["frame_id"]: (times[r["frame_id"]], float(r["lat"]), float(r["lon"]))
              for r in open_frames if r["frame_id"] in times}
    result = match_photos([read_photo(p) for p in files], frames, tolerance_s)
    result.unmatched_frames += [r["frame_id"] for r in open_frames if r["frame_id"] not in times]
    by_id = {r["frame_id"]: r for r in records}
    decoded = {}
    for frame_id, photo in result.pairs.items():  # every photo read before anything is written
        data = photo.path.read_bytes()
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise DatasetError(f"{photo.path}: not a decodable JPEG; nothing attached")
        decoded[frame_id] = data, image.shape
    for frame_id, (data, shape) in decoded.items():
        record, photo = by_id[frame_id], result.pairs[frame_id]
        split = record["split"]
        label = label_relpath(split, frame_id)
        boxes = [Box(int(b[0]), *map(float, b[1:5]), -1, int(b[0]) > 0)
                 for b in record.get("boxes") or []]
        write_atomic(dataset / label, "".join(b.yolo_line() + "\n" for b in boxes).encode())
        rel = image_relpath(split, frame_id, "jpg")
        write_atomic(dataset / rel, data)
        record.update(image=rel, label=label, width=int(shape[1]), height=int(shape[0]),
                      photo=photo.path.name,
                      photo_offset_s=round(photo.time_s - frames[frame_id][0], 3))
    if result.pairs:
        text = "".join(json.dumps(r, separators=(",", ":"), allow_nan=False) + "\n"
                       for r in records)
        write_atomic(dataset / INDEX, text.encode())
    return result

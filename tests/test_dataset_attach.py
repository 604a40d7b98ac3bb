"""`aqr-fly dataset attach`: a camera's own photos matched to a real-like run's frames.

The run flies with no pixels (as a real drone whose camera serves no URL); the test
writes one JPEG per capture and orbit frame with Pillow (EXIF DateTimeOriginal +
SubSecTimeOriginal on a camera clock 3 h 17.37 s off the flight's, and a GPS fix a
couple of metres off), plus photos no frame took. exifread reads them back.
"""

from __future__ import annotations

import json
import shutil
from datetime import datetime, timezone
from fractions import Fraction

import numpy as np
import pytest
from exec_support import fly, plant_disease_under_region, write_small_mission
from PIL import ExifTags, Image, TiffImagePlugin

from aqr_field.cli import main
from aqr_field.dataset.check import check_dataset
from aqr_field.flight.journal import read_journal

OFFSET_S = 3 * 3600 + 17.37  # camera set to UTC+3, 17.37 s fast


def _dms(value: float) -> tuple:
    value = abs(value)
    d = int(value)
    m = int((value - d) * 60)
    s = (value - d - m / 60) * 3600
    return tuple(TiffImagePlugin.IFDRational(Fraction(x).limit_denominator(10**6))
                 for x in (d, m, s))


def write_photo(path, when_s: float | None, lat: float | None, lon: float | None, seed: int):
    rng = np.random.default_rng(seed)
    image = Image.fromarray(rng.integers(0, 255, (90, 160, 3), dtype=np.uint8))
    exif = Image.Exif()
    if when_s is not None:
        stamp = datetime.fromtimestamp(int(when_s), timezone.utc).strftime("%Y:%m:%d %H:%M:%S")
        exif[ExifTags.Base.DateTime] = stamp
        sub = exif.get_ifd(ExifTags.IFD.Exif)
        sub[ExifTags.Base.DateTimeOriginal] = stamp
        sub[ExifTags.Base.SubsecTimeOriginal] = f"{round((when_s % 1) * 1000):03d}"[:3]
    if lat is not None:
        gps = exif.get_ifd(ExifTags.IFD.GPSInfo)
        gps[ExifTags.GPS.GPSLatitudeRef] = "S" if lat < 0 else "N"
        gps[ExifTags.GPS.GPSLatitude] = _dms(lat)
        gps[ExifTags.GPS.GPSLongitudeRef] = "W" if lon < 0 else "E"
        gps[ExifTags.GPS.GPSLongitude] = _dms(lon)
    image.save(path, "JPEG", exif=exif)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("attach")
    path = write_small_mission(folder, policy="planner", scout_steps=25)
    fly(path, folder / "run", setup=lambda fleet, m: plant_disease_under_region(fleet, m, 4.0))
    return folder / "run"


def _frames(run) -> list[tuple[str, float, float, float]]:
    """(frame id, flight-clock time, lat, lon) of every capture/orbit frame, from the files."""
    events = read_journal(run / "journal.jsonl")
    wall = next(e["wall"] for e in events if e["ev"] == "run_start")
    out = []
    for line in (run / "dataset" / "index.jsonl").read_text().splitlines():
        r = json.loads(line)
        if r["source"] in ("capture", "orbit"):
            assert r["image"] is None  # flown without pixels
            out.append((r["frame_id"], wall + r["time_s"], r["lat"], r["lon"]))
    return out


def _card(tmp_path, frames, skip=()) -> dict[str, str]:
    """Photos for ``frames`` (bar ``skip``) in a DCIM folder; returns photo name -> frame id."""
    card = tmp_path / "card" / "DCIM" / "100MEDIA"
    card.mkdir(parents=True)
    rng = np.random.default_rng(7)
    names = {}
    for k, (fid, t, lat, lon) in enumerate(frames):
        if fid in skip:
            continue
        # trigger latency up to 0.3 s; the camera's GPS ~2 m off the flight controller's
        jitter = rng.uniform(0.0, 0.3)
        dlat, dlon = rng.normal(0, 2.0, 2) / 111_000.0
        name = f"DJI_{k:04d}.JPG"
        write_photo(card / name, t + OFFSET_S + jitter, lat + dlat, lon + dlon, seed=k)
        names[name] = fid
    # a ground test shot ten minutes before take-off, and a photo with no EXIF at all
    write_photo(card / "DJI_9998.JPG", frames[0][1] + OFFSET_S - 600, frames[0][2],
                frames[0][3], seed=98)
    write_photo(card / "DJI_9999.JPG", None, None, None, seed=99)
    return names


def test_every_frame_gets_its_photo_and_the_offset_is_recovered(run, tmp_path, capsys):
    run = shutil.copytree(run, tmp_path / "run")
    frames = _frames(run)
    assert len(frames) >= 10
    names = _card(tmp_path, frames)
    assert main(["dataset", "attach", str(run), str(tmp_path / "card")]) == 0
    out = capsys.readouterr().out
    assert f"attached {len(frames)} photos" in out
    assert "2 photos and 0 frames unmatched" in out
    assert "DJI_9998.JPG (no frame at its time and place)" in out
    assert "DJI_9999.JPG (no EXIF time)" in out
    offset = float(out.split("offset ")[1].split(" s")[0])
    assert abs(offset - OFFSET_S - 0.15) < 0.1  # the true offset plus the mean latency
    records = [json.loads(x) for x in (run / "dataset" / "index.jsonl").read_text().splitlines()]
    attached = {r["frame_id"]: r for r in records if r.get("photo")}
    assert len(attached) == len(frames)
    for name, fid in names.items():
        r = attached[fid]
        assert r["photo"] == name  # each frame got its own photo
        card_bytes = next((tmp_path / "card").rglob(name)).read_bytes()
        assert (run / "dataset" / r["image"]).read_bytes() == card_bytes  # EXIF kept
        assert (r["width"], r["height"]) == (160, 90)
    assert check_dataset(run / "dataset")[0] == []


def test_frames_without_a_photo_are_named_and_the_rest_still_pair(run, tmp_path, capsys):
    run = shutil.copytree(run, tmp_path / "run")
    frames = _frames(run)
    skip = {frames[1][0], frames[4][0], frames[-1][0]}
    names = _card(tmp_path, frames, skip)
    assert main(["dataset", "attach", str(run), str(tmp_path / "card")]) == 0
    out = capsys.readouterr().out
    assert f"2 photos and {len(skip)} frames unmatched" in out
    assert {line.split(": ")[1] for line in out.splitlines()
            if "frame not matched" in line} == skip
    records = [json.loads(x) for x in (run / "dataset" / "index.jsonl").read_text().splitlines()]
    assert {r["frame_id"]: r["photo"] for r in records if r.get("photo")} == {
        fid: name for name, fid in names.items()}


def test_not_a_run_or_no_photos_is_one_line_exit_2(run, tmp_path, capsys):
    assert main(["dataset", "attach", str(tmp_path), str(tmp_path)]) == 2
    assert "not a flight's run folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    before = (run / "dataset" / "index.jsonl").read_bytes()
    assert main(["dataset", "attach", str(run), str(tmp_path / "empty")]) == 2
    assert "no JPEG photos" in capsys.readouterr().err
    assert (run / "dataset" / "index.jsonl").read_bytes() == before

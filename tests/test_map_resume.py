"""A camera run killed after the scout landed and resumed: the same detection map,
healthy plants included, rebuilt from the journal's frames (``map_frame``) and its
refinement (``map_refined``)."""

from __future__ import annotations

import json
import math

import pytest
from exec_support import fly, inside_fence_and_landed, write_small_mission
from test_detector import constant_model, ultralytics_output

from aqr_field.flight.journal import Journal, read_journal


class Killed(SystemExit):
    """Stands in for SIGKILL: nothing after it is journalled, no handler catches it."""


class KilledAtScoutLanding(Journal):
    def write(self, ev, **data):
        record = super().write(ev, **data)
        if ev == "landed" and data.get("vehicle") == "scout":
            raise Killed
        return record


def healthy_and_diseased_model(size=(64, 48)) -> bytes:
    """Sees a healthy plant left of the frame's centre and a diseased one right of it."""
    w, h = size
    rows = [(w * 0.3, h / 2, 8, 8, 0, 0.9), (w * 0.7, h / 2, 8, 8, 1, 0.9)]
    return constant_model(ultralytics_output(rows, nc=3), size=size)


def _features(run) -> list[tuple[str, float, float]]:
    doc = json.loads((run / "detections.geojson").read_text())
    return sorted((f["properties"]["class"], *f["geometry"]["coordinates"])
                  for f in doc["features"])


def test_a_resume_after_the_scout_landed_keeps_every_map_entry(tmp_path, monkeypatch):
    mission = write_small_mission(
        tmp_path, detector="model", detector_model=healthy_and_diseased_model(),
        scout_steps=12, capture_steps=2, camera="{width: 160, height: 90, period_s: 1.0}",
    )
    fly(mission, tmp_path / "whole")
    run = tmp_path / "run"
    with monkeypatch.context() as mp:
        mp.setattr("aqr_field.flight.executor.Journal", KilledAtScoutLanding)
        with pytest.raises(Killed):
            fly(mission, run)
    assert not (run / "detections.geojson").exists()
    summary, fleet, executor = fly(mission, run, resume=True)
    assert inside_fence_and_landed(fleet, executor.mission) == {"scout": True, "capture": True}
    whole, resumed = _features(tmp_path / "whole"), _features(run)
    classes = {c for c, _, _ in whole}
    assert "healthy" in classes and classes & {"diseased", "dead"}
    assert len(resumed) == len(whole) > 10
    for (c1, lon1, lat1), (c2, lon2, lat2) in zip(whole, resumed, strict=True):
        assert c1 == c2
        # the same entry: its position to a millimetre (1e-8 deg is about 1 mm)
        assert math.hypot(lon1 - lon2, lat1 - lat2) < 1e-8
    events = read_journal(run / "journal.jsonl")
    frames = [e for e in events if e["ev"] == "map_frame"]
    assert frames and all(len(e["points"]["east"]) == len(e["points"]["cut"]) for e in frames)
    # nothing mapped again after the resume: the scout's route was done
    after = events[next(i for i, e in enumerate(events) if e["ev"] == "resume"):]
    assert not [e for e in after if e["ev"] in ("mapped", "map_frame")]

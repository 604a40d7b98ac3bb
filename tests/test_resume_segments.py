"""A run killed mid-scout and resumed: the coordinator's state, and every segment counted."""

from __future__ import annotations

import csv

import pytest
from exec_support import fly, inside_fence_and_landed, plant_disease_under_region
from exec_support import write_small_mission as small

from aqr_field.flight.journal import Journal, read_journal


class Killed(SystemExit):
    """Stands in for SIGKILL: nothing after it is journalled, no handler catches it."""


def _killing_journal(after_scout_steps: int):
    class KilledJournal(Journal):
        def write(self, ev, **data):
            record = super().write(ev, **data)
            if ev == "scout_step" and data["index"] + 1 >= after_scout_steps:
                raise Killed
            return record

    return KilledJournal


@pytest.fixture(scope="module")
def resumed(tmp_path_factory):
    folder = tmp_path_factory.mktemp("resume")
    path = small(folder, capture_steps=4)
    whole = fly(path, folder / "whole", setup=plant_disease_under_region)
    run = folder / "run"
    mp = pytest.MonkeyPatch()
    # killed the moment the scout has visited the prior's cell (2, 2): the region is made,
    # but the capture drone has not journalled it yet
    visit = next(
        e["index"]
        for e in read_journal(folder / "whole" / "journal.jsonl")
        if e["ev"] == "scout_step" and e["planned"] == [2, 2]
    )
    mp.setattr("aqr_field.flight.executor.Journal", _killing_journal(visit + 1))
    with pytest.raises(Killed):
        fly(path, run, setup=plant_disease_under_region)
    mp.undo()
    killed_at = read_journal(run / "journal.jsonl")[-1]["time_s"]
    again = fly(path, run, setup=plant_disease_under_region, resume=True)
    return whole, again, run, killed_at


def test_the_resumed_capture_drone_gets_the_region_the_scout_already_earned(resumed):
    whole, (summary, fleet, ex), run, _ = resumed
    events = read_journal(run / "journal.jsonl")
    after = events[next(i for i, e in enumerate(events) if e["ev"] == "resume") :]
    # the region is journalled after the resume, or just before the kill (then the
    # resumed capture drone takes it from the journal)
    region = next(e for e in reversed(events) if e["ev"] == "region")
    scout_done = next(e for e in after if e["ev"] == "phase_done" and e["vehicle"] == "scout")
    # the prior cell (2, 2) was visited before the kill: no waiting for the scout's end
    assert region["time_s"] < scout_done["time_s"] and region["source"] == "observed"
    uninterrupted = next(
        e for e in read_journal(run.parent / "whole" / "journal.jsonl") if e["ev"] == "region"
    )
    assert region["region"] == uninterrupted["region"]
    assert summary["frames"] == whole[0]["frames"] and summary["orbits"] == whole[0]["orbits"]
    assert inside_fence_and_landed(fleet, ex.mission) == {"scout": True, "capture": True}


def test_the_summary_covers_every_segment(resumed):
    _, (summary, _, ex), run, killed_at = resumed
    assert summary["segments"] == 2
    (first,) = ex.earlier_segments
    # the killed flight ran up to its last journalled time (telemetry rows every second)
    assert first["sim_time_s"] == pytest.approx(killed_at, abs=1.5)
    assert summary["sim_time_s"] > killed_at
    for name, v in summary["vehicles"].items():
        earlier = first["vehicles"][name]
        assert earlier["distance_m"] > 0 and earlier["battery_used_frac"] > 0
        assert v["distance_m"] > earlier["distance_m"]
        assert v["battery_used_frac"] > earlier["battery_used_frac"]


def test_telemetry_marks_each_segment(resumed):
    _, _, run, killed_at = resumed
    with open(run / "telemetry.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    segments = [int(r["segment"]) for r in rows]
    assert segments == sorted(segments) and set(segments) == {0, 1}
    assert max(float(r["time_s"]) for r in rows if r["segment"] == "0") <= killed_at + 1.0

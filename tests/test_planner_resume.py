"""The capture planner killed mid-orbit and resumed: no frame flown twice, none lost.

The resumed run rebuilds the detection map from the journal with the plant ids the
killed run had (visits, orbits and frame ids name plants by them), finishes the orbit
it was flying and tours on from there, as the uninterrupted run did.
"""

from __future__ import annotations

import csv
import math
import shutil

import numpy as np
import pytest
from exec_support import fly, inside_fence_and_landed, write_small_mission

from aqr_field.dataset.writer import DatasetWriter
from aqr_field.flight.executor import MissionExecutor
from aqr_field.flight.journal import Journal, read_journal
from aqr_field.mission import load_mission
from aqr_field.policy.package import load_package
from aqr_field.vehicles.base import CameraPoseStamp


class Killed(SystemExit):
    """Stands in for SIGKILL: nothing after it is journalled, no handler catches it."""


def _killing_journal(at_frame: int):
    class KilledJournal(Journal):
        frames = 0

        def write(self, ev, **data):
            record = super().write(ev, **data)
            if ev == "frame":
                type(self).frames += 1
                if type(self).frames == at_frame:
                    raise Killed
            return record

    return KilledJournal


def _diseased_patch(fleet, mission):
    """The only positives: a few diseased plants in the small field's middle (a few visits'
    work, well within the battery)."""
    e, n = (float(v) for v in mission.grid_map().cell_center_enu(2, 2))
    plants = fleet.world.plants
    d = np.hypot(np.asarray(plants.x_m) - e, np.asarray(plants.y_m) - n)
    plants.stage[:] = 2  # mature, healthy
    plants.stage[d < 3.0] = 5


def _frames(events):
    return [e for e in events if e["ev"] == "frame"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("planner-resume")
    path = write_small_mission(folder, policy="planner", scout_steps=25)
    fly(path, folder / "whole", setup=_diseased_patch)
    whole = read_journal(folder / "whole" / "journal.jsonl")
    # killed at the second orbit frame of the second visit: mid-orbit, a visit done before
    second = [e["plant"] for e in whole if e["ev"] == "visit_start"][1]
    ids = [f["frame_id"] for f in _frames(whole)]
    at = ids.index(next(i for i in ids if i.startswith(f"orbit-m{second:05d}"))) + 2
    mp = pytest.MonkeyPatch()
    mp.setattr("aqr_field.flight.executor.Journal", _killing_journal(at))
    with pytest.raises(Killed):
        fly(path, folder / "run", setup=_diseased_patch)
    mp.undo()
    shutil.copytree(folder / "run", folder / "run-copy")  # the killed run, for another resume
    summary, fleet, ex = fly(path, folder / "run", setup=_diseased_patch, resume=True)
    return whole, read_journal(folder / "run" / "journal.jsonl"), at, summary, fleet, ex


def test_the_resumed_planner_flies_no_frame_twice_and_loses_none(runs):
    whole, resumed, at, summary, fleet, ex = runs
    done = {e["frame_id"] for e in _frames(resumed)[:at]}
    again = [e["frame_id"] for e in resumed[next(
        i for i, e in enumerate(resumed) if e["ev"] == "resume"):] if e["ev"] == "frame"]
    assert not done & set(again)  # nothing flown before the kill is flown again
    assert len(again) == len(set(again))
    assert sorted(done | set(again)) == sorted(f["frame_id"] for f in _frames(whole))
    assert summary["frames"] == len(_frames(whole))
    assert resumed[-1]["ev"] == "run_end"
    assert inside_fence_and_landed(fleet, ex.mission) == {"scout": True, "capture": True}


def test_a_frame_id_names_the_same_plant_and_pose_after_the_resume(runs):
    whole, resumed, at, *_ = runs
    planned = {f["frame_id"]: f["planned"] for f in _frames(whole)}
    assert len(_frames(resumed)) > at  # frames were flown after the resume
    for f in _frames(resumed):
        assert math.dist(f["planned"], planned[f["frame_id"]]) < 1e-6, f["frame_id"]


def test_the_resumed_simulated_drones_keep_the_charge_they_had_at_the_kill(runs):
    *_, ex = runs
    rows = list(csv.DictReader((ex.run_dir / "telemetry.csv").read_text().splitlines()))
    for name in ("scout", "capture"):
        charge = [(r["segment"], float(r["battery_frac"])) for r in rows
                  if r["vehicle"] == name and r["battery_frac"]]
        killed = [c for seg, c in charge if seg == "0"]
        resumed = [c for seg, c in charge if seg == "1"]
        assert killed[-1] < 0.99  # it had flown
        assert resumed[0] == pytest.approx(killed[-1], abs=0.002)  # not a fresh battery


def test_the_resumed_drone_first_finishes_the_orbit_it_was_flying(runs):
    whole, resumed, at, *_ = runs
    cut = _frames(whole)[at - 1]  # the last frame journalled before the kill
    rest = [f["frame_id"] for f in _frames(whole)[at:] if f["plant"] == cut["plant"]]
    assert rest, "the kill did not fall inside an orbit"
    start = next(i for i, e in enumerate(resumed) if e["ev"] == "resume")
    after = [e["frame_id"] for e in resumed[start:] if e["ev"] == "frame"]
    assert after[: len(rest)] == rest
    resumed_visit = next(e for e in resumed[start:] if e["ev"] == "visit_resumed")
    assert resumed_visit["plant"] == cut["plant"] and resumed_visit["frames_left"] == len(rest)


def test_a_done_scout_with_a_flat_battery_does_not_stop_the_resume(runs):
    # the scout finished before the kill: resumed with 20 % (below the reserve + margin it
    # needs to arm), it stays on the ground and the capture drone finishes the work
    whole, _, _, resumed, _, ex = runs
    copy = ex.run_dir.parent / "run-copy"

    def flat_scout(fleet, mission):
        _diseased_patch(fleet, mission)
        fleet.world.vehicles["scout"].battery.remaining_frac = 0.2

    summary, fleet, again = fly(ex.mission.source, copy, setup=flat_scout, resume=True)
    events = read_journal(copy / "journal.jsonl")
    start = next(i for i, e in enumerate(events) if e["ev"] == "resume")
    armed = {e["vehicle"] for e in events[start:] if e["ev"] == "armed"}
    assert armed == {"capture"}
    assert summary["frames"] == resumed["frames"] == len(_frames(whole))
    assert events[-1]["ev"] == "run_end"
    assert inside_fence_and_landed(fleet, again.mission) == {"scout": True, "capture": True}


def test_a_frame_on_disk_but_not_journalled_keeps_its_pose_for_the_planner(tmp_path):
    # a kill between a frame's commit to the dataset and its journal entry: the resumed
    # run journals it from the index, with the pose the planner's framing record reads
    path = write_small_mission(tmp_path, policy="planner")
    mission, run = load_mission(path), tmp_path / "run"
    run.mkdir()
    Journal(run / "journal.jsonl").write("run_start", mission=mission.name, time_s=0.0)
    writer = DatasetWriter(run / "dataset", seed=mission.sim.seed)
    pose = CameraPoseStamp(10.0, 12.0, 4.0, 90.0, -90.0)
    writer.write_frame(None, [], source="capture", pose=pose, lat=0.0, lon=0.0, alt_rel=4.0,
                       time_s=0.0, aqr=0.0, mission=mission.name, frame_id="visit-m00003")
    writer.close()
    ex = MissionExecutor(mission, load_package(mission.policy_path), {}, run, resume=True)
    journal, writer, state = ex._open_records()
    journal.close()
    writer.close()
    assert ex.recovered_frames == 1
    assert state.frames["visit-m00003"]["pose"] == [10.0, 12.0, 4.0, 90.0, -90.0]

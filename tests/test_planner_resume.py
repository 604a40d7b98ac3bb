"""The capture planner killed mid-orbit and resumed: no frame flown twice, none lost.

The resumed run rebuilds the detection map from the journal and names its plants by the
ids the killed run had (visits, orbits and frame ids name plants by them), finishes the
orbit it was flying and tours on from there, as the uninterrupted run did: with the
oracle sensor and with the scout's camera (whose rebuilt map numbers plants otherwise).
"""

from __future__ import annotations

import csv
import json
import math
import shutil

import numpy as np
import pytest
from exec_support import fly, inside_fence_and_landed, write_small_mission
from test_detector import constant_model, ultralytics_output

from aqr_field.dataset.writer import DatasetWriter
from aqr_field.flight.executor import MissionExecutor
from aqr_field.flight.journal import Journal, ResumeState, read_journal
from aqr_field.flight.plant_ids import PlantIds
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


# --- the camera detector: the map is rebuilt from the journal's positives only -------------


def _camera_model() -> bytes:
    """A detector that sees a diseased plant at the frame's centre and a healthy one either
    side: the healthy entries take map ids between the positives', so a map rebuilt from
    the journalled positives numbers them otherwise."""
    rows = [(32, 24, 8, 8, 1, 0.9), (12, 24, 8, 8, 0, 0.8), (52, 24, 8, 8, 0, 0.8)]
    return constant_model(ultralytics_output(rows, nc=3), size=(64, 48))


@pytest.fixture(scope="module")
def camera_runs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("camera-resume")
    path = write_small_mission(folder, policy="planner", scout_steps=10, capacity_min=8.0,
                               detector="model", detector_model=_camera_model())
    fly(path, folder / "whole")
    whole = read_journal(folder / "whole" / "journal.jsonl")
    # killed after the first orbit frame of the second visit with an orbit of two frames or
    # more, after the scout's route was flown and its map refined
    orbiting = [e["plant"] for e in whole if e["ev"] == "visit_start"
                and e["orbit_waypoints"] >= 2]
    ids = [f["frame_id"] for f in _frames(whole)]
    at = ids.index(next(i for i in ids if i.startswith(f"orbit-m{orbiting[1]:05d}"))) + 1
    mp = pytest.MonkeyPatch()
    mp.setattr("aqr_field.flight.executor.Journal", _killing_journal(at))
    with pytest.raises(Killed):
        fly(path, folder / "run")
    mp.undo()
    killed = read_journal(folder / "run" / "journal.jsonl")
    assert any(e["ev"] == "phase_done" and e["phase"] == "scout" for e in killed)
    summary, fleet, ex = fly(path, folder / "run", resume=True)
    return whole, killed, read_journal(folder / "run" / "journal.jsonl"), at, summary, fleet, ex


def test_a_resumed_camera_run_first_finishes_the_visit_it_was_cut_off_in(camera_runs):
    whole, killed, resumed, at, summary, fleet, ex = camera_runs
    cut = _frames(whole)[at - 1]
    rest = [f["frame_id"] for f in _frames(whole)[at:] if f["plant"] == cut["plant"]]
    assert rest, "the kill did not fall inside an orbit"
    after = [e for e in resumed[len(killed):] if e["ev"] == "frame"]
    assert [f["frame_id"] for f in after[: len(rest)]] == rest
    (again,) = [e for e in resumed if e["ev"] == "visit_resumed"]
    assert again["plant"] == cut["plant"] and again["frames_left"] == len(rest)
    assert resumed[-1]["ev"] == "run_end"
    assert inside_fence_and_landed(fleet, ex.mission) == {"scout": True, "capture": True}


def test_a_resumed_camera_run_gives_no_frame_id_of_the_killed_run_to_another_plant(camera_runs):
    whole, killed, resumed, at, summary, *_ = camera_runs
    before = {f["frame_id"]: f for f in _frames(killed)}
    after = _frames(resumed[len(killed):])
    assert after and not before.keys() & {f["frame_id"] for f in after}  # none taken again
    # every visit flown after the resume took all its frames then (a frame id the killed
    # run had used for another plant was once counted as taken, and the frame never was)
    cut = _frames(whole)[at - 1]["plant"]
    for visit in (e for e in resumed[len(killed):] if e["ev"] == "visit_start"):
        if visit["plant"] != cut:
            taken = [f for f in after if f["plant"] == visit["plant"]]
            assert len(taken) == visit["orbit_waypoints"] + 1, visit["plant"]
    # an id names one plant and pose, in the dataset and against the uninterrupted run
    index = [json.loads(line) for line in (camera_runs[-1].run_dir / "dataset" /
                                           "index.jsonl").read_text().splitlines()]
    assert len(index) == len({r["frame_id"] for r in index}) == summary["frames"]
    planned = {f["frame_id"]: f["planned"] for f in _frames(whole)}
    for f in _frames(resumed):
        if f["frame_id"] in planned:
            assert math.dist(f["planned"], planned[f["frame_id"]]) < 1e-6, f["frame_id"]


def test_a_resume_after_the_scout_plans_from_the_map_its_refine_settled_on(camera_runs):
    _, killed, *_, ex = camera_runs
    (refined,) = [e for e in killed if e["ev"] == "map_refined"]
    first = {p["id"]: p["enu"] for e in killed if e["ev"] == "mapped" for p in e["plants"]}
    settled = {p["id"]: p["enu"] for p in refined["plants"]}
    assert max(math.dist(settled[i], first[i]) for i in settled) > 0.05  # refine moved them
    rebuilt = sorted((round(p.east, 3), round(p.north, 3)) for p in ex.ctx.detections.positives())
    assert rebuilt == sorted((round(e, 3), round(n, 3)) for e, n in settled.values())


def _mapped(ev, *plants):
    return {"ev": ev, "plants": [{"id": i, "enu": [e, n], "class": "diseased",
                                  "confidence": 0.9, "sigma_m": 0.2} for i, e, n in plants]}


def test_a_journal_gives_the_map_as_first_mapped_until_the_scouts_refine_replaces_it():
    during = ResumeState.from_events([_mapped("mapped", (3, 1.0, 2.0)),
                                      _mapped("mapped", (7, 5.0, 5.0))])
    assert {i: p["enu"] for i, p in during.mapped.items()} == {3: [1.0, 2.0], 7: [5.0, 5.0]}
    after = ResumeState.from_events([
        _mapped("mapped", (3, 1.0, 2.0)), _mapped("mapped", (7, 5.0, 5.0)),
        _mapped("map_refined", (3, 1.1, 2.1)),  # 7 folded into 3, or no longer positive
        _mapped("mapped", (9, 8.0, 1.0)),  # a resumed scout's camera maps on
        {"ev": "visit_done", "vehicle": "capture", "plant": 12},
    ])
    assert {i: p["enu"] for i, p in after.mapped.items()} == {3: [1.1, 2.1], 9: [8.0, 1.0]}
    assert after.max_plant_id == 12
    # the coordinator replays the positives as they were mapped, refine or not
    assert [p for kind, _, p in after.scout_log] == [[[1.0, 2.0]], [[5.0, 5.0]], [[8.0, 1.0]]]


def test_plants_mapped_after_a_resume_get_ids_no_earlier_plant_had():
    # a camera's map rebuilt from run ids 3 and 9 (map ids 0 and 1), after ids up to 12
    ids = PlantIds.rebuilt({0: 3, 1: 9}, map_size=2, used=12)
    assert [ids.run_id(k) for k in range(4)] == [3, 9, 15, 16]
    assert [ids.map_id(r) for r in (3, 9, 12, 15, 16)] == [0, 1, None, 2, 3]
    # the oracle's map is rebuilt as it was: its ids, and new plants, go on as before
    same = PlantIds.rebuilt({0: 0, 1: 1}, map_size=2, used=1)
    assert [same.run_id(k) for k in range(4)] == [0, 1, 2, 3]
    assert [same.map_id(r) for r in range(4)] == [0, 1, 2, 3]

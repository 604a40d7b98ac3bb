"""Whole missions in the in-process sim: outcomes, records on disk, the orbit, the handover."""

from __future__ import annotations

import json

import numpy as np
import pytest
from exec_support import (
    SINGLE,
    fly,
    horizontal,
    inside_fence_and_landed,
    plant_disease_under_region,
    write_small_mission,
)

from aqr_field.dataset.layout import read_index
from aqr_field.journal import read_journal


@pytest.fixture(scope="module")
def pair_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("pair")
    path = write_small_mission(folder, capture_steps=3)
    diseased = {}

    def setup(fleet, mission):
        diseased["plants"] = plant_disease_under_region(fleet, mission)

    summary, fleet, executor = fly(path, folder / "run", setup=setup, images=True)
    return summary, fleet, executor, folder / "run", diseased["plants"]


def test_both_vehicles_land_inside_the_geofence(pair_run):
    summary, fleet, executor, _, _ = pair_run
    ok = inside_fence_and_landed(fleet, executor.mission)
    assert ok == {"scout": True, "capture": True}
    assert all(v["landed"] and v["inside_fence"] for v in summary["vehicles"].values())
    # each drone came back to its own take-off spot (RTL), within a metre
    for name, drone in fleet.world.vehicles.items():
        assert horizontal(drone.true_enu(), drone.home) < 1.0, name


def test_scout_detects_and_route_is_journalled(pair_run):
    summary, fleet, _, run_dir, _ = pair_run
    events = read_journal(run_dir / "journal.jsonl")
    steps = [e for e in events if e["ev"] == "scout_step"]
    route = next(e for e in events if e["ev"] == "route")
    assert route["steps"] == 24  # a 5x5 lawnmower covers the grid in 24 moves (< 30)
    assert [e["index"] for e in steps] == list(range(24))
    detected = set()
    for e in events:
        if e["ev"] == "detection":
            detected.update(e["plants"])
    positive = np.flatnonzero(fleet.world.plants.positive)
    assert detected <= set(int(p) for p in positive)  # only positives are reported
    assert summary["detections"] == len(detected) > 0
    assert summary["detection_rate"] == pytest.approx(len(detected) / len(positive), abs=1e-4)


def test_every_frame_on_disk_has_label_and_journal_entry(pair_run):
    summary, _, _, run_dir, _ = pair_run
    index = read_index(run_dir / "dataset")
    journal_frames = {
        e["frame_id"]: e for e in read_journal(run_dir / "journal.jsonl") if e["ev"] == "frame"
    }
    ids = [r["frame_id"] for r in index]
    assert len(ids) == len(set(ids)) == summary["frames"] > 0
    assert set(ids) == set(journal_frames)
    for r in index:
        image = run_dir / "dataset" / r["image"]
        label = run_dir / "dataset" / r["label"]
        assert image.is_file() and label.is_file()
        lines = label.read_text().splitlines()
        assert len(lines) == len(r["boxes"])
        assert journal_frames[r["frame_id"]]["aqr"] == pytest.approx(r["aqr"], abs=1e-4)
    images = sorted((run_dir / "dataset" / "images").rglob("*.jpg"))
    assert len(images) == len(index)  # no stray image without an index line


def test_orbit_flown_around_a_detected_plant(pair_run):
    _, fleet, executor, run_dir, diseased = pair_run
    events = read_journal(run_dir / "journal.jsonl")
    starts = [e for e in events if e["ev"] == "orbit_start"]
    assert starts, "no orbit was flown"
    plants = fleet.world.plants
    for start in starts:
        p = start["plant"]
        assert plants.positive[p]
        centre = (plants.x_m[p], plants.y_m[p])
        frames = [e for e in events if e["ev"] == "frame" and e.get("plant") == p]
        assert 1 <= len(frames) <= 12 and len(frames) == start["waypoints"]
        for f in frames:
            planned_r = horizontal(f["planned"], centre)
            true_r = horizontal(f["pose"], centre)
            # the planner may push a waypoint out for clearance; the flown pose is where
            # the planner put it, within the wind's tracking error
            assert planned_r >= 1.2 - 1e-6
            assert abs(true_r - planned_r) < 0.5
            assert abs(true_r - 1.2) < 1.2  # and never far from the paper's 1.2 m circle
    # once per plant
    assert len({s["plant"] for s in starts}) == len(starts)


def test_summary_and_run_records(pair_run):
    summary, _, _, run_dir, _ = pair_run
    assert summary["frames_by_source"]["capture"] == summary["capture_actions"] == 3
    assert summary["frames_by_source"].get("orbit", 0) >= 1
    assert summary["sim_time_s"] > 0 and summary["sim_wall_ratio"] > 0
    header = (run_dir / "telemetry.csv").read_text().splitlines()[0].split(",")
    assert {"time_s", "vehicle", "filt_e_m", "true_e_m", "battery_frac"} <= set(header)
    events = read_journal(run_dir / "journal.jsonl")
    assert events[0]["ev"] == "run_start" and events[-1]["ev"] == "run_end"
    regions = [e for e in events if e["ev"] == "region"]
    # the scout produced the region once it had seen the prior's cell (2, 2); the
    # observed ranking picks the cell where it detected the most positives
    assert len(regions) == 1 and regions[0]["source"] == "observed"
    assert len(regions[0]["region"]["cells"]) == 1
    json.dumps(summary)


def test_one_vehicle_flies_both_phases_in_turn(tmp_path):
    path = write_small_mission(tmp_path, vehicles=SINGLE, scout_steps=12, capture_steps=2)
    (
        summary,
        fleet,
        executor,
    ) = fly(path, tmp_path / "run")[:3]
    assert inside_fence_and_landed(fleet, executor.mission) == {"solo": True}
    events = read_journal(tmp_path / "run" / "journal.jsonl")
    phases = [e["phase"] for e in events if e["ev"] == "phase"]
    assert phases == ["scout", "capture", "return"]
    region = next(e for e in events if e["ev"] == "region")
    assert region["source"].startswith(("observed", "prior (the scout detected nothing)"))
    assert summary["capture_actions"] == 2


def test_capture_drone_flies_the_prior_when_the_scout_is_late(tmp_path):
    # greedy route over a table whose best cell it never reaches in time: the handover
    # waits 5 s and then falls back to the prior table's region
    path = write_small_mission(tmp_path, route="lawnmower", scout_steps=25, capture_steps=1)
    summary, fleet, executor = fly(path, tmp_path / "run", handover_wait_s=5.0)
    events = read_journal(tmp_path / "run" / "journal.jsonl")
    region = next(e for e in events if e["ev"] == "region")
    assert region["source"].startswith("prior (scout late")
    scout_steps = [e for e in events if e["ev"] == "scout_step"]
    # the scout was never blocked by the capture drone: it flew its whole route
    assert len(scout_steps) == 24
    assert all(inside_fence_and_landed(fleet, executor.mission).values())

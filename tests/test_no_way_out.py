"""Every way out of a flight ends with the drones landed: defects, a full disk, winds."""

from __future__ import annotations

import errno

import numpy as np
from exec_support import fly, inside_fence_and_landed, plant_disease_under_region
from exec_support import write_small_mission as small

from aqr_field.cli.fly import apply_faults, parse_faults
from aqr_field.dataset.writer import DatasetWriter
from aqr_field.flight.journal import read_journal
from aqr_field.policy.package import build_package
from aqr_field.policy.qtable import ScoutQTable


def _events(run_dir):
    return read_journal(run_dir / "journal.jsonl")


def test_a_policy_whose_values_overflow_ends_in_return_and_land_for_every_drone(tmp_path):
    # +-1e308 passes the table's finiteness check, but its value range overflows in flight
    path = small(tmp_path, capture_steps=3)
    values = np.zeros((25, 5))
    values[::2], values[1::2] = 1e308, -1e308
    ScoutQTable(values, cols=5, rows=5).save(tmp_path / "q.json")
    (tmp_path / "policy.aqrpkg").unlink()
    build_package(tmp_path / "q.json", tmp_path / "c.npz", tmp_path / "policy.aqrpkg")
    run = tmp_path / "run"
    summary, fleet, ex = fly(path, run, setup=plant_disease_under_region)
    events = _events(run)
    abort = next(e for e in events if e["ev"] == "abort")
    assert abort["unexpected"] and "not a finite number" in abort["error"]
    failsafes = {e["vehicle"]: e for e in events if e["ev"] == "failsafe"}
    assert set(failsafes) == {"scout", "capture"}  # the other drone returns too
    assert failsafes[abort["vehicle"]]["failsafe"] == "error"
    assert all(f["action"] == "rtl" for f in failsafes.values())
    assert inside_fence_and_landed(fleet, ex.mission) == {"scout": True, "capture": True}
    assert events[-1]["ev"] == "run_end"


class FullDiskWriter(DatasetWriter):
    """The dataset's disk fills after ``room`` frames (a 4 MB tmpfs cannot be had here)."""

    room = 2

    def write_frame(self, *args, **kwargs):
        if self.room <= 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.room -= 1
        return super().write_frame(*args, **kwargs)


def test_a_full_disk_drops_and_counts_frames_and_the_flight_lands(tmp_path, monkeypatch):
    monkeypatch.setattr("aqr_field.flight.executor.DatasetWriter", FullDiskWriter)
    path = small(tmp_path, capture_steps=6)
    run = tmp_path / "run"
    summary, fleet, ex = fly(path, run, setup=plant_disease_under_region)
    events = _events(run)
    dropped = [e for e in events if e["ev"] == "frame_dropped"]
    assert dropped and all("No space left" in e["error"] for e in dropped)
    assert summary["frames"] == 2 and summary["frames_dropped"] == len(dropped)
    journalled = {e["frame_id"] for e in events if e["ev"] == "frame"}
    assert journalled.isdisjoint(e["frame_id"] for e in dropped)
    assert not any(e["ev"] == "abort" for e in events)
    assert inside_fence_and_landed(fleet, ex.mission) == {"scout": True, "capture": True}
    assert events[-1]["ev"] == "run_end"


def test_a_journal_on_a_full_disk_counts_what_it_lost_and_never_raises(tmp_path, monkeypatch):
    from aqr_field.flight import journal as journal_mod

    j = journal_mod.Journal(tmp_path / "journal.jsonl")
    j.write("run_start", mission="m")
    real = journal_mod.os.write

    def full(fd, data):
        real(fd, bytes(data[:7]))  # part of the line lands, then the disk is full
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(journal_mod.os, "write", full)
    j.write("frame", frame_id="capture-s000")
    monkeypatch.setattr(journal_mod.os, "write", real)
    j.write("run_end")
    j.close()
    assert (j.count, j.failed) == (2, 1) and "No space left" in j.last_error
    assert [e["ev"] for e in read_journal(tmp_path / "journal.jsonl")] == ["run_start", "run_end"]


def test_failsafes_run_during_the_takeoff_climb(tmp_path):
    # an autopilot that keeps climbing past what it was asked (a bad MIS_TAKEOFF_ALT):
    # the geofence ceiling (30 m) must catch it in the climb, not after it
    def runaway_takeoff(fleet, mission):
        drone = fleet.world.vehicles["scout"]
        asked = drone.takeoff
        drone.takeoff = lambda alt_rel_m: asked(90.0)

    run = tmp_path / "run"
    summary, fleet, ex = fly(small(tmp_path), run, setup=runaway_takeoff)
    events = _events(run)
    fs = next(e for e in events if e["ev"] == "failsafe" and e["vehicle"] == "scout")
    assert (fs["failsafe"], fs["phase"], fs["action"]) == ("geofence", "takeoff", "rtl")
    top = max(float(r.split(",")[7] or 0) for r in (run / "telemetry.csv").read_text().split()[1:]
              if r.split(",")[1] == "scout")
    assert top < ex.mission.geofence.max_alt_m + 5.0
    assert inside_fence_and_landed(fleet, ex.mission) == {"scout": True, "capture": True}


def test_a_return_against_a_wind_beyond_the_airframe_lands_in_place(tmp_path):
    # 22 m/s is past the airframe's 19.6 m/s: blown out of the fence, GF_ACTION returns,
    # the return makes no headway, and the escalation lands it where it is
    run = tmp_path / "run"
    summary, fleet, ex = fly(small(tmp_path, capture_steps=3, wind=22.0), run)
    events = _events(run)
    esc = {e["vehicle"]: e for e in events if e["ev"] == "failsafe_escalation"}
    assert set(esc) == {"scout", "capture"}
    assert all(e["reason"] == "no_progress" and e["action"] == "land" for e in esc.values())
    for name, drone in fleet.world.vehicles.items():
        assert drone.on_ground and not drone.armed, name  # landed, outside the fence
        assert summary["vehicles"][name]["escalation"] == "no_progress"
    assert events[-1]["ev"] == "run_end"


def test_a_return_that_the_wind_carries_out_of_its_fence_lands_in_place(tmp_path):
    # the scout turns home on low battery inside the fence; a gust carries it out
    def setup(fleet, mission):
        apply_faults(fleet, parse_faults(["low-battery@20:scout", "gust@24+40"], mission), mission)

    run = tmp_path / "run"
    summary, fleet, ex = fly(small(tmp_path, capture_steps=3, wind=13.0), run, setup=setup)
    events = _events(run)
    esc = next(e for e in events if e["ev"] == "failsafe_escalation" and e["vehicle"] == "scout")
    assert esc["reason"] == "left_fence"
    fs = next(e for e in events if e["ev"] == "failsafe" and e["vehicle"] == "scout")
    assert fs["failsafe"] == "low_battery" and fs["time_s"] < esc["time_s"]
    assert all(d.on_ground and not d.armed for d in fleet.world.vehicles.values())
    assert events[-1]["ev"] == "run_end"

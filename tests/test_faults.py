"""Faults, each a sim scenario with an asserted safe end (SPEC quality bar)."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import time

from exec_support import (
    AQR_FLY,
    fly,
    horizontal,
    inside_fence_and_landed,
    plant_disease_under_region,
)
from exec_support import write_small_mission as small

from aqr_field.cli.fly import apply_faults, parse_faults
from aqr_field.dataset.layout import read_index
from aqr_field.flight.journal import read_journal


def with_faults(*specs):
    def setup(fleet, mission):
        plant_disease_under_region(fleet, mission)
        apply_faults(fleet, parse_faults(list(specs), mission), mission)

    return setup


def events_of(run_dir, ev):
    return [e for e in read_journal(run_dir / "journal.jsonl") if e["ev"] == ev]


def test_link_loss_holds_then_the_autopilot_returns(tmp_path):
    path = small(tmp_path, capture_steps=6)
    run = tmp_path / "run"
    summary, fleet, ex = fly(path, run, setup=with_faults("link-loss@45+40:capture"))
    assert inside_fence_and_landed(fleet, ex.mission) == {"scout": True, "capture": True}
    lost = events_of(run, "link_lost")
    assert [e["vehicle"] for e in lost] == ["capture"]
    fs = events_of(run, "failsafe")
    assert [(e["vehicle"], e["failsafe"]) for e in fs] == [("capture", "link_loss")]
    # the executor waited the mission's timeout before declaring it (COM_DL_LOSS_T)
    assert fs[0]["time_s"] - lost[0]["last_heard_s"] >= 10.0 - 0.5
    drone = fleet.world.vehicles["capture"]
    assert drone.datalink_failsafe or not drone.armed  # NAV_DLL_ACT ran on the vehicle
    assert horizontal(drone.true_enu(), drone.home) < 1.0  # it returned home
    assert events_of(run, "link_restored")
    assert summary["vehicles"]["scout"]["failsafe"] is None


def test_short_link_loss_is_ridden_out(tmp_path):
    path = small(tmp_path, capture_steps=3)
    run = tmp_path / "run"
    summary, fleet, ex = fly(path, run, setup=with_faults("link-loss@20+4:scout"))
    assert all(inside_fence_and_landed(fleet, ex.mission).values())
    assert events_of(run, "link_lost") and events_of(run, "link_restored")
    assert not events_of(run, "failsafe")
    assert len(events_of(run, "scout_step")) == 24  # the scout finished its route


def test_gps_jump_of_50_m_is_rejected_and_the_vehicle_stays_in_the_fence(tmp_path):
    path = small(tmp_path, capture_steps=3)
    run = tmp_path / "run"
    summary, fleet, ex = fly(path, run, setup=with_faults("gps-jump@30+3"))
    fence = ex.mission.geofence_area()
    rejected = events_of(run, "gps_rejected")
    for name in ("scout", "capture"):
        mine = [e for e in rejected if e["vehicle"] == name]
        assert len(mine) >= 12  # 3 s of 5 Hz fixes, all rejected
        assert all(e["mahalanobis"] > 5.0 for e in mine)  # EKF2_GPS_P_GATE
        # the raw fixes were outside the fence: without the gate this was a GF_ACTION
        assert any(not fence.contains_enu(*e["raw_enu"]) for e in mine)
    assert not events_of(run, "failsafe") and not events_of(run, "filter_reset")
    assert summary["faults"]["gps_rejected"] >= 24
    assert inside_fence_and_landed(fleet, ex.mission) == {"scout": True, "capture": True}
    assert len(events_of(run, "capture_step")) == 3  # the mission went on


def test_battery_below_reserve_returns_home(tmp_path):
    path = small(tmp_path, capture_steps=3)
    run = tmp_path / "run"
    summary, fleet, ex = fly(path, run, setup=with_faults("low-battery@25:scout"))
    fs = events_of(run, "failsafe")
    assert [(e["vehicle"], e["failsafe"], e["action"]) for e in fs] == [
        ("scout", "low_battery", "rtl")
    ]
    assert fs[0]["time_s"] < 27.0  # acted within the monitor's period
    drone = fleet.world.vehicles["scout"]
    assert horizontal(drone.true_enu(), drone.home) < 1.0
    assert inside_fence_and_landed(fleet, ex.mission) == {"scout": True, "capture": True}
    assert len(events_of(run, "scout_step")) < 24  # the route was cut short
    assert drone.battery.remaining_frac > 0.0


def test_a_10_m_s_gust_is_survived_inside_the_fence(tmp_path):
    path = small(tmp_path, capture_steps=4, wind=3.0)
    run = tmp_path / "run"
    worst = {}

    def setup(fleet, mission):
        with_faults("gust@35+8")(fleet, mission)
        fence = mission.geofence_area()

        def watch():  # sample the true positions through the gust
            for name, d in fleet.world.vehicles.items():
                worst[name] = min(
                    worst.get(name, math.inf), fence.distance_inside_m(*d.true_enu()[:2])
                )
            if fleet.world.clock.now() < 60.0:
                fleet.world.schedule(fleet.world.clock.now() + 0.5, watch)

        fleet.world.schedule(35.0, watch)

    summary, fleet, ex = fly(path, run, setup=setup)
    assert all(v > 0.0 for v in worst.values()), worst  # never left the fence in the gust
    assert inside_fence_and_landed(fleet, ex.mission) == {"scout": True, "capture": True}
    assert not events_of(run, "failsafe")


def test_rejected_command_is_retried_then_aborted_safely(tmp_path):
    path = small(tmp_path, capture_steps=3)
    run = tmp_path / "run"
    # the capture drone's gimbal refuses every try: retries (2), then the safe abort
    summary, fleet, ex = fly(path, run, setup=with_faults("reject:gimbal:capture"))
    failed = [e for e in events_of(run, "command_failed") if e["vehicle"] == "capture"]
    assert [e["attempt"] for e in failed] == [1, 2, 3] and {e["kind"] for e in failed} == {
        "rejected"
    }
    fs = events_of(run, "failsafe")
    assert [(e["vehicle"], e["failsafe"], e["action"]) for e in fs] == [
        ("capture", "command", "rtl")
    ]
    assert events_of(run, "safe_action")[0]["action"] == "rtl"
    assert inside_fence_and_landed(fleet, ex.mission) == {"scout": True, "capture": True}


def test_rejected_return_falls_back_to_land(tmp_path):
    path = small(tmp_path, capture_steps=3)
    run = tmp_path / "run"
    summary, fleet, ex = fly(
        path, run, setup=with_faults("reject:gimbal:capture", "reject:rtl:capture")
    )
    actions = [e["action"] for e in events_of(run, "safe_action_failed")]
    assert actions == ["rtl"]
    assert [e["action"] for e in events_of(run, "safe_action")] == ["land"]
    assert inside_fence_and_landed(fleet, ex.mission)["capture"]


def test_a_rejected_command_that_succeeds_on_retry_continues(tmp_path):
    path = small(tmp_path, capture_steps=3)
    run = tmp_path / "run"
    summary, fleet, ex = fly(path, run, setup=with_faults("timeout:takeoffx1:scout"))
    assert [e["kind"] for e in events_of(run, "command_failed")] == ["timeout"]
    assert events_of(run, "command_ok")[0]["command"] == "takeoff"
    assert not events_of(run, "failsafe")
    assert all(inside_fence_and_landed(fleet, ex.mission).values())


def _frame_entries(journal) -> int:
    try:
        return sum(1 for e in read_journal(journal) if e["ev"] == "frame")
    except FileNotFoundError:
        return 0


def test_killed_mid_mission_then_resumed_loses_and_duplicates_no_frame(tmp_path):
    path = small(tmp_path, capture_steps=8)
    run = tmp_path / "run"
    cmd = [
        *AQR_FLY,
        "rehearse",
        str(path),
        "--out",
        str(run),
        "--plain",
        "--no-report",
    ]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    child = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    journal = run / "journal.jsonl"
    try:
        # poll the journal (not the clock) until three frames are journalled
        deadline = time.monotonic() + 120.0
        while _frame_entries(journal) < 3:
            assert child.poll() is None, child.stderr.read().decode()[-2000:]
            assert time.monotonic() < deadline, "the child never journalled three frames"
            time.sleep(0.005)
        child.send_signal(signal.SIGKILL)
    finally:
        child.wait(30)
    before = {e["frame_id"] for e in read_journal(journal) if e["ev"] == "frame"}
    assert not any(e["ev"] == "run_end" for e in read_journal(journal)), "killed too late"
    assert len(before) >= 3

    done = subprocess.run(
        cmd[:5] + ["--resume", str(run), "--plain", "--no-report"],
        capture_output=True,
        env=env,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr.decode()[-2000:]
    events = read_journal(journal)
    assert [e["ev"] for e in events].count("resume") == 1 and events[-1]["ev"] == "run_end"
    index = read_index(run / "dataset")
    ids = [r["frame_id"] for r in index]
    assert len(ids) == len(set(ids))  # nothing duplicated
    assert before <= set(ids)  # nothing lost
    journalled = [e["frame_id"] for e in events if e["ev"] == "frame"]
    assert sorted(journalled) == sorted(ids)  # one journal entry per frame on disk
    steps = [e for e in events if e["ev"] == "capture_step"]
    assert sorted(e["step"] for e in steps) == list(range(8))  # every capture step once
    captures = sorted(i for i in ids if i.startswith("capture-"))
    framing = [e for e in steps if e["action"] == 4]
    assert captures == [f"capture-s{e['step']:03d}" for e in framing]  # one frame per CAPTURE
    assert len({tuple(e["sub_cell"]) for e in framing}) == len(framing)  # no subcell twice
    for r in index:  # every frame has its label and image on disk
        assert (run / "dataset" / r["label"]).is_file()
        assert (run / "dataset" / r["image"]).is_file()


def test_blown_out_of_the_fence_triggers_gf_action_and_returns(tmp_path):
    # 15 m/s mean wind + a 10 m/s gust for 20 s: beyond what 35 deg of tilt can hold, so
    # the wind carries the drones out of the fence; GF_ACTION brings them back once it eases
    path = small(tmp_path, capture_steps=3, wind=15.0)
    run = tmp_path / "run"
    summary, fleet, ex = fly(path, run, setup=with_faults("gust@30+20"))
    fs = events_of(run, "failsafe")
    assert {e["failsafe"] for e in fs} == {"geofence"} and fs[0]["action"] == "rtl"
    assert inside_fence_and_landed(fleet, ex.mission) == {"scout": True, "capture": True}


def test_a_journal_torn_by_a_kill_is_cut_before_appending(tmp_path):
    from aqr_field.flight.journal import Journal

    path = tmp_path / "journal.jsonl"
    j = Journal(path)
    j.write("run_start", mission="m")
    j.write("frame", frame_id="capture-s000")
    j.close()
    with open(path, "ab") as fh:
        fh.write(b'{"ev":"frame","frame_id":"capt')  # the kill hit mid-line
    j = Journal(path)
    j.write("resume", mission="m")
    j.close()
    assert [e["ev"] for e in read_journal(path)] == ["run_start", "frame", "resume"]


def test_a_takeoff_that_stops_short_aborts_and_lands(tmp_path):
    # an autopilot that climbs to its own takeoff altitude (PX4's MIS_TAKEOFF_ALT, 2.5 m)
    # instead of the one asked for: the mission must not start low among the plants
    def short_takeoff(fleet, mission):
        drone = fleet.world.vehicles["scout"]
        asked = drone.takeoff
        drone.takeoff = lambda alt_rel_m: asked(2.5)

    summary, fleet, ex = fly(small(tmp_path), tmp_path / "run", setup=short_takeoff)
    events = read_journal(tmp_path / "run" / "journal.jsonl")
    abort = next(e for e in events if e["ev"] == "abort" and e["vehicle"] == "scout")
    scout_m = ex.mission.altitudes.scout_m
    assert abort["error"].startswith(f"scout: takeoff did not reach {scout_m:g} m within")
    assert "(at 2.5 m" in abort["error"]
    assert not any(e["ev"] == "scout_step" for e in events)  # no route flown at 2.5 m
    assert all(inside_fence_and_landed(fleet, ex.mission).values())

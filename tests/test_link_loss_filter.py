"""A 60-s link loss: the position filter holds instead of coasting away, takes the
autopilot's first fix when the link is back (within 5 m of truth), and the summary's
``inside_fence`` is the autopilot's own position, not the filter's."""

from __future__ import annotations

import csv
import math

from exec_support import fly, write_small_mission

from aqr_field.flight.estimation import EXTRAPOLATE_MAX_S, MAX_COAST_S, PositionFilter
from aqr_field.flight.journal import read_journal

OUTAGE = (80.0, 60.0)  # rehearse --fault link-loss@80+60


def _lose_link(fleet, mission) -> None:
    for vehicle in fleet.vehicles.values():
        vehicle.faults.link_loss.append(OUTAGE)


def test_after_a_60_s_link_loss_the_filter_is_within_5_m_of_truth(tmp_path):
    mission = write_small_mission(tmp_path, scout_steps=30, capture_steps=4)
    summary, fleet, executor = fly(mission, tmp_path / "run", setup=_lose_link)
    fence = executor.mission.geofence_area()
    events = read_journal(tmp_path / "run" / "journal.jsonl")
    restored = {e["vehicle"]: e["time_s"] for e in events if e["ev"] == "link_restored"}
    assert set(restored) == {"scout", "capture"}
    resets = [e for e in events if e["ev"] == "filter_reset"]
    assert {e["vehicle"] for e in resets} == {"scout", "capture"}
    assert all("reset to the autopilot's fix" in e["reason"] for e in resets)
    with open(tmp_path / "run" / "telemetry.csv", newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["true_e_m"] and r["filt_e_m"]]
    start, length = OUTAGE
    for name, back in restored.items():
        track = [r for r in rows if r["vehicle"] == name]
        during = [r for r in track if start + 2.0 < float(r["time_s"]) < back]
        after = [r for r in track if float(r["time_s"]) >= back]
        assert len(during) > 20 and after, name
        # held, not coasting: the estimate never leaves the fence the drone never left
        for r in during:
            assert fence.contains_enu(float(r["filt_e_m"]), float(r["filt_n_m"])), (name, r)
        # the first fix back is taken: within 5 m of truth from then on
        for r in after:
            error = math.hypot(float(r["filt_e_m"]) - float(r["true_e_m"]),
                               float(r["filt_n_m"]) - float(r["true_n_m"]))
            assert error < 5.0, (name, r["time_s"], error)
    landed = {e["vehicle"]: e for e in events if e["ev"] == "landed"}
    for name, drone in fleet.world.vehicles.items():
        e, n, _ = drone.true_enu()
        assert math.dist(landed[name]["enu"], (e, n)) < 5.0, name
        assert summary["vehicles"][name]["landed"] and summary["vehicles"][name]["inside_fence"]


def test_the_filter_holds_through_an_outage_and_resets_to_the_first_fix_after_it():
    f = PositionFilter(gps_sigma_m=0.1, bias_sigma_m=0.1)
    for k in range(50):  # 5 m/s north, 10 fixes a second
        f.update_gps(0.1 * k, 0.0, 0.5 * k)
        f.update_velocity(0.1 * k, 0.0, 5.0)
    last = 4.9
    north_at_loss = f.position()[1]
    # 60 s later the estimate has run on for EXTRAPOLATE_MAX_S only (5 m/s x 1 s)
    assert abs(f.position(last + 60.0)[1] - (north_at_loss + 5.0 * EXTRAPOLATE_MAX_S)) < 0.2
    f.update_velocity(last + 60.0, 0.0, 0.0)  # a velocity first: no prediction across the gap
    result = f.update_gps(last + 60.1, 3.0, 1.0)  # the drone had returned home meanwhile
    assert result.accepted and result.reset and result.gap_s > MAX_COAST_S
    assert math.dist(f.position(), (3.0, 1.0)) < 1e-9

"""A camera fixed to the frame (PX4 SITL's SIH quad has no gimbal): orbits planned from
the mount pitch so the plant stays in view, or skipped and said so."""

from __future__ import annotations

import math

import pytest
from exec_support import fly, orbits_flown, plant_disease_under_region
from exec_support import write_small_mission as small

from aqr_field.cli import main
from aqr_field.flight.journal import read_journal
from aqr_field.planning import fixed_mount_passes


def _fixed(pitch: float) -> str:
    return (
        "  - {name: scout, role: scout, backend: sim}\n"
        "  - {name: capture, role: capture, backend: sim, camera_mount: fixed, "
        f"mount_pitch_deg: {pitch}}}"
    )


@pytest.mark.parametrize(("pitch", "expected"), [
    (-45.0, [(2.0, 1.4)]),             # the 0.5 m pass is below the centroid: no view
    (-30.0, [(2.0, 1.4 / math.tan(math.radians(30)))]),
    (-90.0, []),                       # nadir: no distance keeps the plant centred
    (-85.0, []),
])
def test_fixed_mount_radius_follows_the_pitch(pitch, expected):
    got = fixed_mount_passes([0.5, 2.0], 0.6, pitch)
    assert [h for h, _ in got] == [h for h, _ in expected]
    for (_, r), (_, want) in zip(got, expected, strict=True):
        # the line of sight at the mount pitch passes through the centroid
        assert math.degrees(math.atan2(2.0 - 0.6, r)) == pytest.approx(-pitch)
        assert r == pytest.approx(want)


def test_a_fixed_camera_orbit_keeps_positives_in_view(tmp_path):
    path = small(tmp_path, vehicles=_fixed(-45), capture_steps=3)
    run = tmp_path / "run"
    summary, fleet, _ = fly(path, run, setup=lambda f, m: plant_disease_under_region(
        f, m, radius_m=9.0))
    events = read_journal(run / "journal.jsonl")
    flown = orbits_flown(events, fleet.world.plants)
    frames = [f for _, fs in flown for f in fs]
    assert all(f["pose"][4] == -45.0 for f in frames)  # the mount's pitch, never commanded
    in_view = sum(1 for f in frames if f["positives"]) / len(frames)
    assert in_view >= 0.8
    assert not [e for e in events if e["ev"] == "command_failed" and e["command"] == "gimbal"]
    assert summary["vehicles"]["capture"]["landed"]


def test_a_nadir_camera_skips_orbits_and_check_says_so(tmp_path, capsys):
    path = small(tmp_path, vehicles=_fixed(-90), capture_steps=3)
    assert main(["check", str(path)]) == 0
    warnings = [ln for ln in capsys.readouterr().err.splitlines() if "orbit" in ln]
    assert warnings == ["warning: orbit: skipped: capture's camera is fixed at -90 deg, no "
                        "orbit pass keeps a plant in view (a gimbal, or a mount at -30 to -60 "
                        "deg, makes orbits possible)"]
    run = tmp_path / "run"
    fly(path, run, setup=lambda f, m: plant_disease_under_region(f, m, radius_m=9.0))
    events = read_journal(run / "journal.jsonl")
    assert [e for e in events if e["ev"] == "orbit_skipped"]
    assert not [e for e in events if e["ev"] == "orbit_start"]

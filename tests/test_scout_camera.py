"""The scout's camera path: frame sources, pose pairing, the detector in flight, and its faults."""

from __future__ import annotations

import asyncio
import hashlib
import io
import json
import math
import zipfile

import cv2
import numpy as np
import pytest
from exec_support import fly, inside_fence_and_landed, write_small_mission
from shapely import LineString, Point
from test_detector import constant_model, ultralytics_output

from aqr_field.cli import main
from aqr_field.field.camera import Camera, camera_extrinsics
from aqr_field.flight.executor import MissionExecutor
from aqr_field.flight.journal import read_journal
from aqr_field.mission import load_mission
from aqr_field.perception.frames import VideoFrameSource, scout_frame_source
from aqr_field.perception.pose_history import PoseHistory
from aqr_field.policy.package import load_package
from aqr_field.report import write_report
from aqr_field.vehicles.base import CameraPoseStamp
from aqr_field.vehicles.mavlink_fleet import build_mavlink_sim_fleet
from aqr_field.vehicles.mavsdk_backend import MavsdkVehicle
from sim_backend.plantation import generate_plantation
from sim_backend.renderer import render

SIZE = (160, 90)  # the scout frames of these tests: cheap to render and detect


def centre_box_model(size=(64, 48)) -> bytes:
    """A detector that always sees one diseased plant at the centre of the frame."""
    w, h = size
    return constant_model(ultralytics_output([(w / 2, h / 2, 8, 8, 1, 0.9)], nc=3), size=size)


def rendered_frames(n: int) -> list[np.ndarray]:
    """Nadir frames of a small plantation from 15 m along a row, by the renderer."""
    plants = generate_plantation(5, rows=6, plants_per_row=20)
    cam = Camera(*SIZE, 60.0)
    frames = []
    for i in range(n):
        pose = CameraPoseStamp(7.0, 5.0 + 1.0 * i, 15.0, 0.0, -90.0)
        R, t = camera_extrinsics(pose)
        frames.append(render(cam.intrinsics(), R, t, *SIZE, plants, i))
    return frames


def write_video(path, frames, fourcc="MJPG") -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 10, SIZE)
    assert writer.isOpened()
    for f in frames:
        writer.write(f)
    writer.release()


def corrupt_frame(path, k: int) -> None:
    """Zero the start of the k-th JPEG of an MJPG file: that frame no longer decodes."""
    raw = bytearray(path.read_bytes())
    starts = [i for i in range(len(raw) - 2) if raw[i : i + 3] == b"\xff\xd8\xff"]
    raw[starts[k] : starts[k] + 400] = bytes(400)
    path.write_bytes(bytes(raw))


def test_pose_history_interpolates_position_and_yaw_across_north():
    h = PoseHistory()
    h.add(10.0, 0.0, 0.0, 15.0, 350.0)
    h.add(11.0, 4.0, -2.0, 15.0, 10.0)
    mid = h.at(10.5, -90.0)
    assert (mid.east_m, mid.north_m, mid.up_m) == pytest.approx((2.0, -1.0, 15.0))
    assert mid.yaw_deg == pytest.approx(0.0, abs=1e-9) or mid.yaw_deg == pytest.approx(360.0)
    assert mid.pitch_deg == -90.0
    ahead = h.at(11.5, -90.0)  # extrapolated half a second along the last motion
    assert (ahead.east_m, ahead.north_m) == pytest.approx((6.0, -3.0))
    assert h.at(9.0, -90.0) is None and h.at(13.0, -90.0) is None


def test_video_file_of_rendered_frames_plays_skips_an_undecodable_frame_and_ends(tmp_path):
    frames = rendered_frames(8)
    path = tmp_path / "scout.avi"
    write_video(path, frames)
    corrupt_frame(path, 3)
    source = VideoFrameSource(str(path), Camera(*SIZE, 60.0))
    source.open()
    got = []
    while (frame := source.read()) is not None:
        got.append(frame.image)
    source.close()
    assert source.ended and source.undecodable == 1 and source.delivered == len(got) == 7
    # the frames are the renderer's (MJPG is lossy), in order, the broken one left out
    for want, have in zip([f for i, f in enumerate(frames) if i != 3], got, strict=True):
        assert have.shape == (SIZE[1], SIZE[0], 3)
        assert np.abs(have.astype(int) - want.astype(int)).mean() < 12


def test_model_scout_maps_what_its_camera_sees_and_writes_both_maps(tmp_path):
    mission_path = write_small_mission(
        tmp_path, detector="model", detector_model=centre_box_model(), scout_steps=10,
        camera="{width: 160, height: 90, period_s: 1.0}",
    )
    summary, fleet, executor = fly(mission_path, tmp_path / "run")
    assert inside_fence_and_landed(fleet, executor.mission) == {"scout": True, "capture": True}
    p = summary["perception"]
    assert p["detector"] == "model" and p["camera_lost"] is None and p["frames"] > 10
    events = read_journal(tmp_path / "run" / "journal.jsonl")
    mapped = [pl for e in events if e["ev"] == "mapped" for pl in e["plants"]]
    assert len(mapped) == p["mapped_positives"] > 5
    # a nadir frame's centre is the ground under the camera: each plant lies under the
    # scout's filtered position of the frame's instant, cut at the box-centre height
    for e in (e for e in events if e["ev"] == "mapped"):
        for plant in e["plants"]:
            assert math.dist(plant["enu"], e["enu"]) < 0.5
    grid, fence = executor.mission.grid_map(), executor.mission.geofence_area()
    det = json.loads((tmp_path / "run" / "detections.geojson").read_text())
    truth = json.loads((tmp_path / "run" / "plants.geojson").read_text())
    assert det["type"] == truth["type"] == "FeatureCollection"
    assert len(det["features"]) == p["mapped_plants"]
    assert len(truth["features"]) == len(fleet.world.plants)
    for f in det["features"] + truth["features"]:
        lon, lat = f["geometry"]["coordinates"]  # [lon, lat], inside the fence
        e, n, _ = grid.geodetic_to_enu(lat, lon)
        assert fence.contains_enu(float(e), float(n))
        assert {"class", "confidence", "views", "sigma_m"} <= set(f["properties"])
    assert all("stage" in f["properties"] for f in truth["features"])
    html = write_report(tmp_path / "run", mission=mission_path).read_text()
    assert "<h2>Detection map</h2>" in html
    assert "plants.geojson" in html and html.count("data:image/png") >= 2


def test_a_camera_that_cannot_open_is_journalled_once_and_the_scout_flies_on(tmp_path):
    mission_path = write_small_mission(
        tmp_path, detector="model", detector_model=centre_box_model(), scout_steps=8,
        camera="{source: missing.avi, width: 160, height: 90}",
    )
    summary, fleet, executor = fly(mission_path, tmp_path / "run", handover_wait_s=600)
    events = read_journal(tmp_path / "run" / "journal.jsonl")
    lost = [e for e in events if e["ev"] == "camera_lost"]
    assert len(lost) == 1 and "missing.avi: no such file" in lost[0]["reason"]
    assert len([e for e in events if e["ev"] == "scout_step"]) == 8
    region = next(e for e in events if e["ev"] == "region")
    assert region["source"] == "prior (the scout detected nothing)"
    assert inside_fence_and_landed(fleet, executor.mission) == {"scout": True, "capture": True}
    assert summary["perception"]["mapped_plants"] == 0


def _package_with_detector(pkg_path, model: bytes) -> None:
    """Swap the packaged detector for ``model`` and re-pin its hash (unsigned package)."""
    with zipfile.ZipFile(pkg_path) as zf:
        members = {name: zf.read(name) for name in zf.namelist()}
    manifest = json.loads(members["manifest.json"])
    manifest["members"]["detector.onnx"] = {
        "sha256": hashlib.sha256(model).hexdigest(),
        "size": len(model),
    }
    members["detector.onnx"] = model
    members["manifest.json"] = json.dumps(manifest).encode()
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, raw in members.items():
            zf.writestr(name, raw)
    pkg_path.write_bytes(buf.getvalue())


@pytest.mark.parametrize("case", ["no detector", "wrong output shape"])
def test_a_model_mission_without_a_working_detector_is_refused_before_anything_arms(
    tmp_path, capsys, case
):
    if case == "no detector":
        mission_path = write_small_mission(tmp_path, detector="model")
        expected = "holds no detector"
    else:
        mission_path = write_small_mission(
            tmp_path, detector="model", detector_model=centre_box_model()
        )
        bad = constant_model(np.zeros((1, 10), np.float32))  # not [1, 4 + nc, N]
        _package_with_detector(tmp_path / "policy.aqrpkg", bad)
        expected = "output shape [1, 10]"
    for argv in (["check", str(mission_path)], [str(mission_path)]):
        assert main(argv) == 2, argv
        out, err = capsys.readouterr()
        assert err.startswith("error: ") and err.count("\n") == 1 and expected in err, err
    assert not (tmp_path / "runs").exists()  # fly stopped before a run folder or a vehicle


def test_inspect_and_check_show_the_packaged_detector(tmp_path, capsys):
    mission_path = write_small_mission(
        tmp_path, detector="model", detector_model=centre_box_model()
    )
    assert main(["inspect", str(tmp_path / "policy.aqrpkg"), "--json"]) == 0
    det = json.loads(capsys.readouterr().out)["detector"]
    assert det["input_size"] == [64, 48] and det["classes"] == ["healthy", "diseased", "dead"]
    assert det["bytes"] == len(centre_box_model())
    assert main(["check", str(mission_path), "--json"]) == 0
    scout = json.loads(capsys.readouterr().out)["scout_detector"]
    assert scout["detector"] == "model" and scout["model"]["input_size"] == [64, 48]


def test_video_file_feeds_a_mavsdk_flight_through_the_mavlink_sim(tmp_path):
    """Rendered frames in a video file, read by OpenCV, paired with MAVSDK telemetry."""
    video = tmp_path / "scout.avi"
    write_video(video, rendered_frames(12))
    mission = load_mission(
        write_small_mission(
            tmp_path, detector="model", detector_model=centre_box_model(), scout_steps=8,
            capture_steps=1, camera=f"{{source: {video.name}, width: 160, height: 90, "
            "period_s: 0.5, latency_s: 0.1}",
        )
    )
    package = load_package(mission.policy_path)
    fleet = build_mavlink_sim_fleet(mission, images=False, speed=12.0)
    frames = scout_frame_source(mission, world=fleet.world, drone_name="scout")
    assert isinstance(frames, VideoFrameSource)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    executor = MissionExecutor(
        mission, package, fleet.vehicles, run_dir, plants=fleet.plants, camera=fleet.camera,
        scout_frames=frames,
    )

    async def run():
        try:
            return await executor.run()
        finally:
            await fleet.close()

    summary = asyncio.run(run())
    assert all(isinstance(v, MavsdkVehicle) for v in fleet.vehicles.values())
    assert inside_fence_and_landed(fleet, mission) == {"scout": True, "capture": True}
    p = summary["perception"]
    # every frame of the file read and accounted: paired with a pose, or (under load, a
    # frame newer than the telemetry at speed 12) counted as having none
    assert p["frames"] + p["no_pose"] == 12 and p["undecodable"] == 0
    assert p["frames"] >= 1
    events = read_journal(run_dir / "journal.jsonl")
    lost = [e for e in events if e["ev"] == "camera_lost"]
    assert len(lost) == 1 and lost[0]["reason"] == "the source ended"
    assert len([e for e in events if e["ev"] == "scout_step"]) == 8  # the scout flew on
    mapped = [e for e in events if e["ev"] == "mapped"]
    assert mapped and p["mapped_positives"] >= 1
    fence = mission.geofence_area()
    # the model boxes the frame's centre, so each point lies under the scout's track (its
    # estimated positions, the frame the map is in) at that frame's exposure: near the
    # track, wherever load put the exposure and the journal write on it
    track = LineString([fleet.world.vehicles["scout"].home[:2]]
                       + [e["enu"][:2] for e in events if e["ev"] == "scout_step"])
    for e in mapped:
        for plant in e["plants"]:  # georeferenced from MAVSDK's pose at exposure
            assert fence.contains_enu(*plant["enu"])
            assert track.distance(Point(plant["enu"])) < 3.0

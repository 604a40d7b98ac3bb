"""Whole missions in the in-process sim: outcomes, records on disk, the orbit, the handover."""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest
import yaml
from exec_support import (
    SINGLE,
    fly,
    horizontal,
    inside_fence_and_landed,
    orbits_flown,
    plant_disease_under_region,
    write_small_mission,
)

from aqr_field.dataset.layout import read_index
from aqr_field.field.camera import Camera, project_plants
from aqr_field.flight.flight_agent import FlightAgent, FlightStuck
from aqr_field.flight.journal import Journal, read_journal
from aqr_field.mission import load_mission
from aqr_field.vehicles.base import PositionFix, TelemetryStream, Velocity, WallClock
from aqr_field.vehicles.factory import build_fleet
from aqr_field.vehicles.sim import MIN_VISIBLE_FRAC, SimWorldRunner
from sim_backend.plantation import STAGE_SIZE_M, STAGES, Plantation
from sim_backend.world import World


@pytest.fixture(scope="module")
def pair_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("pair")
    path = write_small_mission(folder, capture_steps=3)
    diseased = {}

    def setup(fleet, mission):
        # wide enough that the region picked from the scout's detections (credited to
        # the cell the scout is in when it senses them) has positives under it
        diseased["plants"] = plant_disease_under_region(fleet, mission, radius_m=9.0)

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
    plants = fleet.world.plants
    for start, frames in orbits_flown(read_journal(run_dir / "journal.jsonl"), plants):
        centre = (plants.x_m[start["plant"]], plants.y_m[start["plant"]])
        for f in frames:
            planned_r = horizontal(f["planned"], centre)
            true_r = horizontal(f["pose"], centre)
            # the planner may push a waypoint out for clearance; the flown pose is where
            # the planner put it, within the wind's tracking error
            assert planned_r >= 1.2 - 1e-6
            assert abs(true_r - planned_r) < 0.5
            assert abs(true_r - 1.2) < 1.2  # and never far from the paper's 1.2 m circle


def test_summary_and_run_records(pair_run):
    summary, _, _, run_dir, _ = pair_run
    assert summary["frames_by_source"].get("orbit", 0) >= 1
    assert summary["sim_time_s"] > 0 and summary["sim_wall_ratio"] > 0
    header = (run_dir / "telemetry.csv").read_text().splitlines()[0].split(",")
    assert {"time_s", "vehicle", "filt_e_m", "true_e_m", "battery_frac"} <= set(header)
    events = read_journal(run_dir / "journal.jsonl")
    # 3 capture steps: frame, move, frame -- never a second frame of one subcell
    steps = [e for e in events if e["ev"] == "capture_step"]
    framed = [tuple(e["sub_cell"]) for e in steps if e["action"] == 4]
    assert len(steps) == 3 and len(framed) == len(set(framed)) == 2
    assert summary["frames_by_source"]["capture"] == summary["capture_actions"] == 2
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
    assert summary["capture_actions"] == 1  # frame, then a move: never the same subcell twice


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


def test_journal_never_says_a_step_is_done_before_its_frame(pair_run):
    # frames are written on the frame thread; the phase's journal entries keep their order
    _, _, _, run_dir, _ = pair_run
    events = read_journal(run_dir / "journal.jsonl")
    where = {e["frame_id"]: i for i, e in enumerate(events) if e["ev"] == "frame"}
    steps = [(i, e) for i, e in enumerate(events) if e["ev"] == "capture_step"]
    assert [e["step"] for _, e in steps] == [0, 1, 2]
    for i, e in steps:
        if e["action"] == 4:  # CAPTURE: its frame is journalled before the step
            assert where[f"capture-s{e['step']:03d}"] < i
    for i, e in enumerate(events):
        if e["ev"] == "orbit_done":
            orbit = [
                j
                for j, f in enumerate(events)
                if f["ev"] == "frame" and f.get("plant") == e["plant"]
            ]
            assert orbit and max(orbit) < i
    done = next(
        i for i, e in enumerate(events) if e["ev"] == "phase_done" and e["phase"] == "capture"
    )
    assert max(where.values()) < done
    assert all(events[i]["image"] for i in where.values())


def _row_world(stage_of_target: int = STAGES.index("diseased")):
    """A row of five plants along y (north) and one in the next row, and a drone low
    behind the row's first plant looking north along it, level."""
    h, r = STAGE_SIZE_M[STAGES.index("mature")]
    n = 6
    plants = Plantation(
        x_m=np.array([0.0, 0.0, 0.0, 0.0, 0.0, 3.5]),
        y_m=np.array([6.0, 7.5, 9.0, 10.5, 12.0, 9.0]),
        stage=np.array([stage_of_target] + [STAGES.index("mature")] * 5, dtype=np.int8),
        height_m=np.full(n, h),
        canopy_radius_m=np.full(n, r),
        row_index=np.array([0, 0, 0, 0, 0, 1], dtype=np.int32),
        plant_index=np.array([0, 1, 2, 3, 4, 2], dtype=np.int32),
        width_m=7.0,
        length_m=15.0,
    )
    world = World(-20.54, -47.40, 1000.0, plants=plants, seed=1, dt_s=0.1)
    drone = world.add_vehicle("cam", (0.0, 3.6, 0.9))
    drone.yaw_deg, drone.gimbal_pitch_deg = 0.0, 0.0
    return world


def _capture(world, image_size=None, **kwargs):
    async def main():
        runner = SimWorldRunner(world)
        v = runner.vehicle("cam", camera=Camera(), **kwargs)
        if image_size is not None:
            v.set_image_size(*image_size)
        await v.connect(5.0)
        try:
            return v, await v.capture_frame()
        finally:
            await runner.stop()

    return asyncio.run(main())


def test_plants_hidden_behind_the_target_are_not_labelled():
    world = _row_world()
    vehicle, frame = _capture(world, render_images=True, image_scale=0.25)
    labelled = {b.plant_id for b in frame.ground_truth_boxes}
    # the camera alone boxes the whole row: every plant is in the frustum
    everything = {b.plant_id for b in project_plants(Camera(), frame.pose, world.plants)}
    assert {0, 1, 2, 5} <= everything
    assert 0 in labelled and 5 in labelled  # the target in front, the next row beside
    assert not labelled & {1, 2, 3, 4}  # the row behind the target
    assert set(frame.meta["hidden_plants"]) == everything - labelled
    target = next(b for b in frame.ground_truth_boxes if b.plant_id == 0)
    assert target.class_id == 1 and target.positive
    assert frame.image.shape == (270, 480, 3)
    assert 0 < MIN_VISIBLE_FRAC < 0.5


def test_labels_do_not_depend_on_pixels_or_image_size():
    ref_vehicle, ref = _capture(_row_world(), render_images=False)
    _, small = _capture(_row_world(), render_images=True, image_scale=0.25)

    def key(frame):
        return [
            (b.plant_id, round(b.cx, 9), round(b.cy, 9), round(b.w, 9))
            for b in frame.ground_truth_boxes
        ]

    assert ref.image is None and small.image.shape == (270, 480, 3)
    assert key(ref) == key(small)
    # any 16:9 size gives the same normalised labels; the image has the size asked for
    _, sized = _capture(_row_world(), image_size=(640, 360), render_images=True)
    assert sized.image.shape == (360, 640, 3)
    assert len(sized.ground_truth_boxes) == len(ref.ground_truth_boxes)
    for a, b in zip(sized.ground_truth_boxes, ref.ground_truth_boxes, strict=True):
        assert a.plant_id == b.plant_id
        assert (a.cx, a.cy, a.w, a.h) == pytest.approx((b.cx, b.cy, b.w, b.h), abs=1e-9)


def test_frames_written_off_the_flight_loop_do_not_change_the_flight(pair_run, tmp_path):
    # the pair run wrote 480x270 JPEGs on the frame thread; fly it again without pixels
    # (index lines only, far quicker): simulated time stands still while the flight
    # waits on the thread, so every frame is taken at the same simulated time and pose
    summary, _, _, run_dir, _ = pair_run
    path = write_small_mission(tmp_path / "m", capture_steps=3)
    bare, _, _ = fly(
        path,
        tmp_path / "run",
        setup=lambda f, m: plant_disease_under_region(f, m, radius_m=9.0),
        images=False,
    )

    def frames(folder):
        return [
            (e["frame_id"], e["time_s"], e["pose"], e["boxes"], e["aqr"])
            for e in read_journal(folder / "journal.jsonl")
            if e["ev"] == "frame"
        ]

    assert frames(run_dir) == frames(tmp_path / "run") and frames(run_dir)
    assert summary["sim_time_s"] == bare["sim_time_s"]


def test_telemetry_stream_drops_the_oldest_for_a_slow_subscriber_only():
    async def scenario():
        stream = TelemetryStream(maxsize=3)
        fast, slow = stream.subscribe(), stream.subscribe()
        first = asyncio.ensure_future(anext(fast))
        second = asyncio.ensure_future(anext(slow))
        await asyncio.sleep(0)  # both subscribed
        stream.publish(0)
        got = [await first, await second]
        for v in range(1, 6):
            stream.publish(v)
            got.append(await anext(fast))  # keeps up: sees every value
        lagging = [await anext(slow) for _ in range(3)]  # fell 5 behind a queue of 3
        await fast.aclose()
        await slow.aclose()
        return got, lagging, len(stream.queues)

    got, lagging, left = asyncio.run(scenario())
    assert got == [0, 0, 1, 2, 3, 4, 5]
    assert lagging == [3, 4, 5] and left == 0


def test_sim_fleet_renders_at_the_mission_camera_size_by_default(tmp_path):
    mission = load_mission(write_small_mission(tmp_path))

    def sizes(**kw):
        fleet = build_fleet(mission, "sim", **kw)
        return {(v.camera.width_px, v.camera.height_px) for v in fleet.vehicles.values()}

    assert sizes() == {(1920, 1080)}
    assert sizes(image_scale=0.25) == {(480, 270)}


def test_a_wall_clock_pauses_by_just_awaiting_the_work():
    work = asyncio.sleep(0, result="written")
    assert asyncio.run(WallClock().pause_while(work)) == "written"


def test_an_outage_ends_with_whichever_telemetry_comes_first(tmp_path):
    """Velocity before position after an outage once left the agent holding forever."""
    mission = load_mission(write_small_mission(tmp_path))
    vehicle = build_fleet(mission, "sim", images=False).vehicles["scout"]
    journal = Journal(tmp_path / "journal.jsonl")
    agent = FlightAgent(
        vehicle, "scout", mission, mission.grid_map(), mission.geofence_area(), journal
    )
    grid = mission.grid_map()
    agent._on_fix(PositionFix(0.0, grid.origin_lat, grid.origin_lon, grid.origin_alt, 0.0))
    agent._check(agent.link.lost_after_s + 1.0)  # silence: the watch calls the link lost
    assert agent.link_lost
    agent._on_velocity(Velocity(agent.link.lost_after_s + 1.5, 0.0, 0.0, 0.0))
    assert not agent.link_lost
    agent._on_fix(PositionFix(4.0, grid.origin_lat, grid.origin_lon, grid.origin_alt, 0.0))
    journal.close()
    assert [e["ev"] for e in read_journal(tmp_path / "journal.jsonl")] == [
        "link_lost",
        "link_restored",
    ]


def test_a_flight_past_its_time_bound_is_journalled_and_returns_and_lands(tmp_path):
    path = write_small_mission(tmp_path / "m", scout_steps=10, capture_steps=2)
    run = tmp_path / "run"
    summary, fleet, _ = fly(path, run, max_flight_s=25.0)
    events = read_journal(run / "journal.jsonl")
    stuck = {e["vehicle"] for e in events if e["ev"] == "wait_stuck" and e["wait"] == "mission"}
    assert stuck == {"scout", "capture"}
    fs = [e for e in events if e["ev"] == "failsafe"]
    failsafes = {(e["vehicle"], e["failsafe"], e["action"]) for e in fs}
    assert failsafes == {("scout", "flight_time", "rtl"), ("capture", "flight_time", "rtl")}
    assert inside_fence_and_landed(fleet, load_mission(path)) == {"scout": True, "capture": True}
    assert all(v["landed"] for v in summary["vehicles"].values())


def test_a_link_loss_hold_is_bounded_when_no_failsafe_ends_it(tmp_path):
    """fly_to holds through an outage, but not past its bound, even if nothing cancels it."""
    mission = load_mission(write_small_mission(tmp_path))
    fleet = build_fleet(mission, "sim", images=False)
    vehicle = fleet.vehicles["scout"]
    journal = Journal(tmp_path / "journal.jsonl")
    agent = FlightAgent(
        vehicle, "scout", mission, mission.grid_map(), mission.geofence_area(), journal
    )

    async def scenario():
        try:
            await agent.start()
            await agent.takeoff(mission.altitudes.scout_m)
            vehicle.faults.link_loss.append((agent.clock.now() + 1.0, 10_000.0))
            e, n = (float(v) for v in mission.grid_map().cell_center_enu(4, 4))
            with pytest.raises(FlightStuck, match="link lost for"):
                await agent.fly_to(e, n, mission.altitudes.scout_m)
            return agent.clock.now()
        finally:
            await agent.stop()
            await fleet.close()

    t_end = asyncio.run(scenario())
    journal.close()
    events = read_journal(tmp_path / "journal.jsonl")
    (stuck,) = [e for e in events if e["ev"] == "wait_stuck"]
    assert stuck["wait"] == "link-loss hold"
    assert mission.safety.link_loss_timeout_s < stuck["held_s"] <= agent.link_hold_limit_s() + 0.2
    # the link-loss failsafe fired (the vehicle's own return) but had no task to end
    (fs,) = [e for e in events if e["ev"] == "failsafe"]
    assert (fs["failsafe"], fs["action"]) == ("link_loss", "autopilot")
    assert fs["time_s"] < stuck["time_s"] <= t_end


def test_flight_never_wastes_a_capture_step():
    from aqr_field.flight.capture_phase import allowed_actions

    # N, S, E, W, CAPTURE at the south-west corner subcell of a 5x5 subgrid
    assert allowed_actions((0, 0), set(), 5, 5).tolist() == [True, False, True, False, True]
    assert allowed_actions((0, 0), {(0, 0)}, 5, 5).tolist() == [True, False, True, False, False]
    assert allowed_actions((4, 4), {(0, 0)}, 5, 5).tolist() == [False, True, False, True, True]


def test_a_rotated_field_is_flown_in_its_own_grid(tmp_path):
    # rows running 30 deg east of north: the route, cells and fence follow the field
    path = write_small_mission(tmp_path, scout_steps=12, capture_steps=2)
    doc = yaml.safe_load(path.read_text())
    doc["field"] = {
        "corner": {"lat": -20.54, "lon": -47.401},
        "heading_deg": 30.0,
        "width_m": 50.0,
        "length_m": 40.0,
        "ground_alt_amsl_m": 1000,
    }
    path.write_text(yaml.safe_dump(doc))
    summary, fleet, executor = fly(path, tmp_path / "run")[:3]
    assert inside_fence_and_landed(fleet, executor.mission) == {"scout": True, "capture": True}
    grid = executor.mission.grid_map()
    assert grid.heading_deg == 30.0
    steps = [e for e in read_journal(tmp_path / "run" / "journal.jsonl") if e["ev"] == "scout_step"]
    assert len(steps) == 12
    # the filtered position's cell is the planned one on (nearly) every step
    assert sum(e["cell"] == e["planned"] for e in steps) >= 10
    for e in steps:  # and that cell is where the drone was, in the rotated grid
        cols, rows = grid.field_cell_of_enu(*e["enu"])
        assert abs(int(cols) - e["cell"][0]) <= 1 and abs(int(rows) - e["cell"][1]) <= 1


def test_an_offboard_path_held_for_a_lost_link_is_bounded_as_fly_to_is(tmp_path):
    """follow_path (the scout's offboard path) holds through an outage on the same bound as
    fly_to, journalled the same way. The in-process sim takes no offboard setpoints, and a
    MAVLink sim's clock stops with its link: here its setpoint calls are no-ops (the drone
    holds where it is) and the outage is the sim's own."""
    mission = load_mission(write_small_mission(tmp_path))
    grid = mission.grid_map()
    fleet = build_fleet(mission, "sim", images=False)
    vehicle = fleet.vehicles["scout"]

    async def hold(*args, **kwargs):
        return None

    vehicle.has_trajectory_control = True
    vehicle.start_trajectory = vehicle.set_trajectory = vehicle.stop_velocity = hold
    vehicle.set_velocity = hold
    journal = Journal(tmp_path / "journal.jsonl")
    agent = FlightAgent(vehicle, "scout", mission, grid, mission.geofence_area(), journal)
    alt = mission.altitudes.scout_m
    end = [float(v) for v in grid.cell_center_enu(4, 4)]

    async def scenario():
        try:
            await agent.start()
            await agent.takeoff(alt)
            vehicle.faults.link_loss.append((agent.clock.now() + 1.0, 10_000.0))
            path = agent.follow_path([agent.position, tuple(end)], alt, 5.0, trajectory=True)
            with pytest.raises(FlightStuck, match="link lost for .* on the scout's path"):
                async for _ in path:
                    pass
        finally:
            await agent.stop()
            await fleet.close()

    asyncio.run(scenario())
    journal.close()
    (stuck,) = [e for e in read_journal(tmp_path / "journal.jsonl") if e["ev"] == "wait_stuck"]
    assert (stuck["wait"], stuck["target"]) == ("link-loss hold", [*end, alt])
    assert mission.safety.link_loss_timeout_s < stuck["held_s"] <= agent.link_hold_limit_s() + 0.2

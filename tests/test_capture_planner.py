"""The capture planner: tours within their budget, clear legs, one visit per plant."""

from __future__ import annotations

import math

import numpy as np
import pytest
from exec_support import PAIR, fly, write_small_mission
from hypothesis import given, settings
from hypothesis import strategies as st

from aqr_field.field.camera import Camera, project_plants
from aqr_field.flight.coordinator import SEPARATION_M, Coordinator
from aqr_field.flight.journal import read_journal
from aqr_field.perception.detection_map import DetectionMap
from aqr_field.planning.coverage import FramePose, FramingRecord, shown
from aqr_field.planning.energy import Cost, FlightModel
from aqr_field.planning.framing import frame_pose
from aqr_field.planning.legs import Canopies, clear_path, leg_clearance_m, leg_is_clear
from aqr_field.planning.tour import Visit, plan_tour
from aqr_field.planning.visit import VisitSettings, plan_visit, transit_legs, travel_cost
from aqr_field.policy.qtable import ScoutQTable
from aqr_field.vehicles.base import CameraPoseStamp, WallClock
from sim_backend.plantation import generate_plantation

MODEL = FlightModel(capacity_s=1200.0, wind_m_s=3.0, gust_m_s=1.0)


def _sampled_clearance(a, b, canopies: Canopies, step_m: float = 0.005) -> float:
    """Independent: the clearance rule evaluated on densely sampled points of the leg."""
    n = max(2, int(math.dist(a, b) / step_m) + 1)
    t = np.linspace(0.0, 1.0, n)[:, None]
    p = np.asarray(a, float) + t * (np.asarray(b, float) - np.asarray(a, float))
    stems = canopies.stems
    d = np.hypot(p[:, None, 0] - stems[None, :, 0], p[:, None, 1] - stems[None, :, 1])
    return float(np.maximum(p[:, None, 2] - canopies.top, d - canopies.radius).min())


def _visits(points: np.ndarray, prizes: np.ndarray, service_s: np.ndarray) -> list[Visit]:
    return [
        Visit(i, float(prizes[i]), (x, y, 4.0), (x, y, 4.0), MODEL.hover(float(service_s[i])))
        for i, (x, y) in enumerate(points)
    ]


def _travel(a, b) -> Cost:
    return MODEL.move(math.hypot(b[0] - a[0], b[1] - a[1]), b[2] - a[2], 2.0)


def _home(p) -> Cost:
    return MODEL.return_home(math.hypot(p[0], p[1]), p[2], 15.0)


@settings(max_examples=25, deadline=None)
@given(
    n=st.integers(0, 14),
    seed=st.integers(0, 10_000),
    budget=st.floats(0.0, 0.8),
    solver=st.sampled_from(["ortools", "nearest"]),
)
def test_a_planned_tour_never_exceeds_its_budget(n, seed, budget, solver):
    rng = np.random.default_rng(seed)
    visits = _visits(rng.uniform(0, 100, (n, 2)), rng.uniform(0.1, 3, n), rng.uniform(5, 120, n))
    tour = plan_tour((50.0, 50.0, 4.0), visits, _travel, _home, budget, solver=solver)
    # the tour's cost recomputed here, leg by leg, return included
    here, used = (50.0, 50.0, 4.0), 0.0
    for v in tour.visits:
        used += _travel(here, v.start).frac + v.cost.frac
        here = v.end
    used += _home(here).frac
    if tour.visits:
        assert used <= budget + 1e-9
        assert used == pytest.approx(tour.cost.frac)
    assert len({v.plant for v in tour.visits}) == len(tour.visits)


def test_ortools_takes_at_least_the_prize_of_nearest_neighbour():
    rng = np.random.default_rng(4)
    visits = _visits(rng.uniform(0, 100, (30, 2)), rng.uniform(0.5, 2, 30), np.full(30, 45.0))
    best = plan_tour((0.0, 0.0, 4.0), visits, _travel, _home, 0.6, solver="ortools")
    greedy = plan_tour((0.0, 0.0, 4.0), visits, _travel, _home, 0.6, solver="nearest")
    assert best.prize >= greedy.prize and best.visits


def test_leg_clearance_agrees_with_dense_sampling():
    rng = np.random.default_rng(2)
    can = Canopies(rng.uniform(0, 6, (10, 2)), rng.uniform(0.2, 0.8, 10), rng.uniform(0.5, 2, 10))
    for _ in range(200):
        a, b = tuple(rng.uniform([0, 0, 0], [6, 6, 3])), tuple(rng.uniform([0, 0, 0], [6, 6, 3]))
        exact = leg_clearance_m(a, b, can, reach_m=10.0)
        assert exact == pytest.approx(_sampled_clearance(a, b, can), abs=0.005)
        if abs(exact - 0.5) > 0.005:
            assert leg_is_clear(a, b, can, 0.5) == (exact >= 0.5)


def test_a_leg_through_a_canopy_is_routed_over_it():
    can = Canopies(np.array([[0.0, 0.0]]), np.array([0.6]), np.array([1.8]))
    a, b = (-2.0, 0.0, 1.0), (2.0, 0.0, 1.0)
    assert not leg_is_clear(a, b, can, 0.5)
    path = clear_path(a, b, can, 0.5, transit_alt_m=4.0)
    legs = list(zip([a, *path], path, strict=False))
    assert path[-1] == b and all(_sampled_clearance(p, q, can) >= 0.5 - 1e-3 for p, q in legs)
    assert max(p[2] for p in path) == pytest.approx(1.8 + 0.5, abs=0.05)  # no higher than needed


@pytest.fixture(scope="module")
def field():
    return generate_plantation(5, width_m=40.0, length_m=30.0)


def test_every_leg_of_planned_visits_keeps_the_clearance(field):
    """Orbit legs, the legs into and out of it, the orbited plant's own canopy included."""
    can = Canopies.of(field)
    s = VisitSettings(Camera(), MODEL, 2.0, 4.0, 0.5, 0.25, 1.2, 6, (0.5, 2.0))
    visited = 0
    for i in np.flatnonzero(field.positive)[:8]:
        e, n = float(field.x_m[i]), float(field.y_m[i])
        vp = plan_visit(int(i), e, n, 1, 0.1, 1.0, s, can, field)
        if vp is None:
            continue
        visited += 1
        pts = [st.point for st in vp.stops]
        for a, b in zip(pts, pts[1:], strict=False):
            assert _sampled_clearance(a, b, can) >= 0.5
        assert sum(st.frame == "orbit" for st in vp.stops) >= 1
    assert visited >= 4


def test_the_framing_pose_centres_the_plant_and_covers_the_reference_area():
    pose = frame_pose(Camera(), 10.0, 20.0, 1, height_m=1.5, radius_m=0.55, max_up_m=4.0,
                      sigma_m=0.3, clearance_m=0.75)
    assert pose is not None and pose.up >= 1.5 + 0.75
    plant = generate_plantation(0, rows=1, plants_per_row=1)
    plant.x_m[:], plant.y_m[:], plant.height_m[:], plant.canopy_radius_m[:] = 10, 20, 1.5, 0.55
    plant.stage[:] = 5
    (box,) = project_plants(Camera(), CameraPoseStamp(10.0, 20.0, pose.up, 0.0, -90.0), plant)
    assert box.w * box.h >= 0.04 and abs(box.cx - 0.5) < 1e-6 and abs(box.cy - 0.5) < 1e-6
    assert 0 < box.cx - box.w / 2 and box.cx + box.w / 2 < 1  # not cut by the frame
    assert pose.nominal_aqr == pytest.approx(4.0)
    # a ceiling below the plant's top plus clearance: no pose
    assert frame_pose(Camera(), 10.0, 20.0, 1, height_m=1.5, radius_m=0.55, max_up_m=2.0,
                      sigma_m=0.3, clearance_m=0.75) is None


def test_transits_cruise_level_above_the_canopies_then_descend_at_capture_speed():
    a, b = (0.0, 0.0, 4.0), (30.0, 40.0, 3.25)
    legs = transit_legs(a, b, 2.0, 5.0)
    assert legs == [((30.0, 40.0, 4.0), 5.0), ((30.0, 40.0, 3.25), 2.0)]
    # a short hop stays at the capture speed; climbing first when the next pose is higher
    assert transit_legs((0.0, 0.0, 3.0), (1.0, 1.0, 4.0), 2.0, 5.0) == [
        ((0.0, 0.0, 4.0), 2.0), ((1.0, 1.0, 4.0), 2.0)]
    # the cost is the model's two legs, each stopped: 50 m at 5 m/s, then 0.75 m down
    want = MODEL.move(50.0, 0.0, 5.0) + MODEL.move(0.0, -0.75, 2.0)
    got = travel_cost(MODEL, 2.0, a, b, cruise_m_s=5.0)
    assert got.time_s == pytest.approx(want.time_s) and got.frac == pytest.approx(want.frac)
    assert got.time_s < travel_cost(MODEL, 2.0, a, b).time_s - 10.0  # 25 s at 2 m/s vs 10


def test_a_nadir_frame_shows_the_positives_under_it_and_none_beyond_its_footprint():
    """Independent: at 4 m, 60 deg hfov, 16:9, a 1.5 m top is 2.5 m away: the image spans
    +-2.5 tan 30 = 1.44 m across (east at yaw 0) and +-0.81 m along (north), 5 % inset."""
    det = DetectionMap()
    half_w, half_h = 2.5 * math.tan(math.radians(30)), 2.5 * math.tan(math.radians(30)) * 9 / 16
    spots = {"under": (10, 20), "east_in": (10 + 0.85 * half_w, 20),
             "east_out": (10 + 0.95 * half_w, 20), "north_in": (10, 20 + 0.85 * half_h),
             "north_out": (10, 20 + 0.95 * half_h), "far": (14, 20)}
    ids = {name: det.add(e, n, 1, 0.9, 0.1, 0.0).id for name, (e, n) in spots.items()}
    pose = FramePose(10.0, 20.0, 4.0, 0.0, -90.0)
    got = {p.id for p in shown(Camera(), pose, det.positives())}
    assert got == {ids["under"], ids["east_in"], ids["north_in"]}
    # yawed a quarter turn, the long side of the image lies north-south
    turned = {p.id for p in shown(Camera(), FramePose(10.0, 20.0, 4.0, 90.0, -90.0),
                                  det.positives())}
    assert ids["north_out"] in turned and ids["east_out"] not in turned


def test_the_framing_record_counts_every_pose_and_follows_a_moved_plant():
    det = DetectionMap()
    a = det.add(10.0, 20.0, 1, 0.9, 0.1, 0.0)
    b = det.add(30.0, 20.0, 2, 0.9, 0.1, 0.0)
    rec = FramingRecord(Camera())
    assert not rec.framed(det.positives()).any()
    rec.add(FramePose(10.0, 20.0, 4.0, 0.0, -90.0))
    assert rec.framed(det.positives()).tolist() == [True, False]
    rec.add(FramePose(30.0, 20.0, 4.0, 0.0, -90.0))  # a later frame over b
    assert rec.framed(det.positives()).tolist() == [True, True]
    a.east = 50.0  # a's position moved (more views merged): judged again at the new one
    assert rec.framed(det.positives()).tolist() == [False, True]
    assert b.id == 1


def test_two_capture_drones_never_get_the_same_plant():
    det = DetectionMap()
    rng = np.random.default_rng(0)
    for e, n in rng.uniform(0, 60, (40, 2)):
        det.add(float(e), float(n), 1, 0.9, 0.1, 0.0)
    coord = Coordinator(ScoutQTable(np.zeros((4, 5)), 2, 2), 1, None, WallClock(), detections=det)
    seen: dict[int, str] = {}
    for turn in range(40):
        drone = ("a", "b")[turn % 2]
        open_ = coord.open_plants(drone)
        if not open_:
            break
        coord.claim(drone, [p.id for p in open_[:5]])
        other = coord.targets.get("b" if drone == "a" else "a")
        plant = open_[0]
        if other is not None:
            o = det.plants[other]
            assert math.hypot(plant.east - o.east, plant.north - o.north) >= SEPARATION_M
        coord.start_visit(drone, plant.id)
        assert plant.id not in seen
        seen[plant.id] = drone
        if turn % 3 == 0:
            coord.end_visit(drone)
    with pytest.raises(RuntimeError):
        coord.start_visit("a", next(iter(seen)))


def _positive_cluster(fleet, mission):
    """A diseased patch in the small field's middle, so the planner has a cluster."""
    grid = mission.grid_map()
    e, n = (float(v) for v in grid.cell_center_enu(2, 2))
    plants = fleet.world.plants
    d = np.hypot(np.asarray(plants.x_m) - e, np.asarray(plants.y_m) - n)
    plants.stage[d < 6.0] = 5


def test_two_capture_drones_fly_disjoint_plants_and_land(tmp_path):
    vehicles = PAIR + "\n  - {name: capture2, role: capture, backend: sim}"
    path = write_small_mission(tmp_path, vehicles=vehicles, policy="planner", capacity_min=6)
    summary, fleet, _ = fly(path, tmp_path / "run", setup=_positive_cluster)
    events = read_journal(tmp_path / "run" / "journal.jsonl")
    by_drone: dict[str, set[int]] = {}
    for e in events:
        if e["ev"] == "visit_start":
            by_drone.setdefault(e["vehicle"], set()).add(e["plant"])
    assert set(by_drone) == {"capture", "capture2"}
    assert not by_drone["capture"] & by_drone["capture2"]
    visits = [e["plant"] for e in events if e["ev"] == "visit_start"]
    assert len(visits) == len(set(visits))
    assert all(v["landed"] and v["inside_fence"] for v in summary["vehicles"].values())
    assert summary["positives_orbited"] >= 2 and summary["positives_framed"] >= 2
    # no visit flies to a plant an earlier capture frame (either drone's) already showed
    poses = [e["pose"] for e in events if e["ev"] == "visit_start"]
    for k, p in enumerate(poses):
        assert all(math.hypot(p[0] - q[0], p[1] - q[1]) > 0.5 for q in poses[:k])


def test_flying_the_planner_the_truth_never_comes_near_a_canopy(tmp_path):
    path = write_small_mission(tmp_path, policy="planner", capacity_min=5)
    track: list[tuple[float, float, float]] = []

    def setup(fleet, mission):
        _positive_cluster(fleet, mission)
        world, drone = fleet.world, fleet.world.vehicles["capture"]
        step = world.step

        def stepped(dt_s=None):  # the truth after every simulation step
            t = step(dt_s)
            if drone.armed:
                track.append(drone.true_enu())
            return t

        world.step = stepped

    summary, fleet, _ = fly(path, tmp_path / "run", setup=setup)
    assert summary["orbits"] >= 1 and track
    can = Canopies.of(fleet.world.plants)
    truth = np.asarray(track)
    low = truth[truth[:, 2] > 0.05]  # airborne (take-off and landing spots are off the field)
    clear = np.maximum(
        low[:, None, 2] - can.top,
        np.hypot(low[:, None, 0] - can.stems[:, 0], low[:, None, 1] - can.stems[:, 1]) - can.radius,
    ).min(axis=1)
    assert clear.min() >= 0.3  # the small mission's min_clearance_m


def test_a_tour_that_ends_with_no_clear_capture_pose_says_so_not_battery(tmp_path):
    # the one positive stands 5 m tall: no capture pose under the 4 m cruise clears it, so
    # there is nothing to plan, with the battery nearly full
    def tall_positive(fleet, mission):
        e, n = (float(v) for v in mission.grid_map().cell_center_enu(2, 2))
        plants = fleet.world.plants
        k = int(np.argmin(np.hypot(np.asarray(plants.x_m) - e, np.asarray(plants.y_m) - n)))
        plants.stage[:] = 2
        plants.stage[k], plants.height_m[k] = 5, 5.0

    path = write_small_mission(tmp_path, policy="planner", scout_steps=25)
    summary, fleet, _ = fly(path, tmp_path / "run", setup=tall_positive)
    events = read_journal(tmp_path / "run" / "journal.jsonl")
    (end,) = [e for e in events if e["ev"] == "tour_end"]
    assert end["reason"] == "no clear capture pose" and end["battery_left"] > 0.5
    assert not [e for e in events if e["ev"] == "visit_start"]
    assert all(v["landed"] and v["inside_fence"] for v in summary["vehicles"].values())

"""The scout phase: fly the Q-table's route at scout altitude and map the positives it sees.

The route comes from ``policy.routes.plan_route`` (``value-coverage`` by default,
``greedy`` or ``lawnmower`` on request). Moves pass through cell centres without
stopping; INSPECT hovers. How the moves are flown (``scout.flight``): ``trajectory``
(default) flies the whole route (the rest, on resume) as one timed path of position +
velocity + acceleration setpoints, each INSPECT a stop in it with its hover built into
the time profile (a dwell), so the vehicle stays in OFFBOARD through it (a path per stop
lost PX4 SITL 0.66 s a stop beyond its plan: the arrival, the hold, the restart);
``velocity`` flies each run of cells up to the next stop as velocity setpoints along
them, hovering between
(``FlightAgent.follow_path``: PX4 OFFBOARD), so the autopilot keeps its speed;
``mission`` uploads the whole route as the autopilot's mission and follows its progress
(``FlightAgent.fly_mission``: PX4 AUTO.MISSION), what it does not fly (refused, or left
unfinished) flown on as ``trajectory``; a backend without offboard control, or
``reposition``, commands each cell as a reposition aimed beyond it. Either way each
step is journalled as the vehicle passes its cell. What the
scout senses with (``scout.detector``):

- ``model``: the package's ONNX detector on the scout camera's frames (one every
  ``scout.camera.period_s``), each box georeferenced from the pose at exposure into
  ``ctx.detections``, each new positive journalled (``mapped``). A camera that cannot
  open or stops delivering is journalled once (``camera_lost``) and the scout flies its
  route on; the coordinator then falls back to the prior region as with no detections.
  A camera loop that fails (the detector's output unusable, any error) is the same
  for the flight, and an error for the operator: journalled (``camera_failed``), shown,
  in the summary's ``errors``, and the run's exit status is not 0.
  Each merged frame's ground points are journalled (``map_frame``); when the camera
  loop ends the map is re-solved from all its frames (``DetectionMap.refine``) and its
  positives journalled as they now stand (``map_refined``). A resumed run replays the
  frames and the refinement in journal order: the same map, healthy plants included.
- ``oracle``: the paper's proximity sensor (8 m moving, 14 m on INSPECT, horizontal
  distance), which only a simulator has (``detect_positives``); the plants it finds
  go into the same ``ctx.detections`` at their true positions.
"""

from __future__ import annotations

import asyncio
import contextlib
import math

import numpy as np

from aqr_field.errors import AqrError, CameraError
from aqr_field.field.camera import class_of_stage
from aqr_field.flight.context import RunContext
from aqr_field.flight.flight_agent import FlightAgent, MissionRefused
from aqr_field.perception.detection_map import MappedPlant
from aqr_field.perception.frames import describe_source
from aqr_field.perception.scout_perception import FrameMapper
from aqr_field.policy.routes import Step, plan_route

__all__ = [
    "INSPECT_RADIUS_M",
    "MOVING_RADIUS_M",
    "ORACLE_SIGMA_M",
    "SENSE_PERIOD_S",
    "run_scout",
    "set_camera_map_model",
]

MOVING_RADIUS_M = 8.0
INSPECT_RADIUS_M = 14.0
SENSE_PERIOD_S = 0.5
INSPECT_HOVER_S = 2.0
ORACLE_SIGMA_M = 0.01  # the oracle knows where a plant is
CAMERA_STALL_S = 3.0  # no new frame for this long (or 5 periods) = the camera stopped
FRAME_MIN_MOVE_M = 1.0  # hovering (INSPECT, turns) shows no new ground: no frame until moved
# PX4's defaults, MPC_ACC_HOR 3 m/s^2 and MPC_JERK_AUTO 4 m/s^3: the deceleration takes
# about 0.75 s to build up, flown at nearly full speed
BRAKE_M_S2 = 3.0
BRAKE_BUILD_UP_S = 0.4
# the filtered position RMS error under the mission GPS (bench_estimation: 2.03 m): a cell
# passed within less is passed by luck
PASS_TOLERANCE_FLOOR_M = 2.0


def braking_distance_m(speed_m_s: float) -> float:
    """How far before a reposition target a multirotor at ``speed_m_s`` starts to slow."""
    return speed_m_s**2 / (2.0 * BRAKE_M_S2) + speed_m_s * BRAKE_BUILD_UP_S


def _start_cell(agent: FlightAgent) -> tuple[int, int]:
    """The grid cell nearest the scout's position (the route starts there)."""
    g = agent.grid
    u, v = g.enu_to_field(*agent.position)
    col = min(max(int(math.floor(float(u) / g.cell_width_m)), 0), g.cols - 1)
    row = min(max(int(math.floor(float(v) / g.cell_length_m)), 0), g.rows - 1)
    return col, row


def _is_inspect(step: Step) -> bool:
    return step.action == "INSPECT" or step.action == 4


async def run_scout(agent: FlightAgent, ctx: RunContext) -> None:
    """Fly the route, journal each step and each detection, tell the coordinator."""

    mission, journal, coord = ctx.mission, ctx.journal, ctx.coordinator
    agent.phase = "scout"
    journal.write("phase", vehicle=agent.name, phase="scout", time_s=agent.clock.now())
    g = agent.grid
    route_kind = ctx.route or mission.scout.route
    start = _start_cell(agent) if ctx.resume.route_start is None else ctx.resume.route_start
    route = plan_route(
        route_kind,
        ctx.package.qtable,
        g.cols,
        g.rows,
        start=start,
        steps=mission.scout.steps,
        rng=np.random.default_rng(mission.sim.seed),
    )
    if ctx.resume.route_start is None:
        journal.write(
            "route",
            vehicle=agent.name,
            kind=route_kind,
            start=list(start),
            steps=len(route),
            time_s=agent.clock.now(),
        )
    oracle = mission.scout.detector == "oracle"
    sensor = getattr(agent.vehicle, "detect_positives", None) if oracle else None
    if oracle and sensor is None:
        journal.write(
            "no_detector",
            vehicle=agent.name,
            detail="scout.detector: oracle, but only a simulator has that sensor; "
            "the scout records no detections",
        )
    alt = mission.altitudes.scout_m
    # passing through: accept a cell well before its centre, so the scout keeps its speed,
    # and never closer than the filtered position's own error; aim past it by the braking
    # distance, but not past the next cell. Cells under ~4 m (a 40 m x 30 m field cut
    # 10 x 10) flew 2.3x their route (1.8 m cells: 5.4x), overshooting every cell centre
    # and circling back to come within a tolerance smaller than the GPS's error
    cell = min(g.cell_width_m, g.cell_length_m)
    tol = max(0.45 * cell, PASS_TOLERANCE_FLOOR_M)
    lead = min(braking_distance_m(mission.speeds.cruise_m_s), cell)

    def sense(radius: float) -> None:
        if sensor is None:
            return
        new = [int(p) for p in sensor(radius) if int(p) not in coord.detected]
        if new:
            coord.add_detections(new, agent.cell, _oracle_positions(ctx, new, agent))
            journal.write(
                "detection",
                vehicle=agent.name,
                plants=new,
                radius_m=radius,
                cell=agent.cell,
                enu=list(agent.position),
                time_s=agent.clock.now(),
            )

    async def sensing() -> None:
        while True:
            sense(MOVING_RADIUS_M)
            await agent.clock.sleep(SENSE_PERIOD_S)

    if oracle:
        # a resumed scout senses from where its route resumes, not on its way there (what
        # it would see in transit would credit other cells and change the region)
        sensing_task = (
            None
            if ctx.resume.scout_steps_done
            else asyncio.create_task(sensing(), name=f"{agent.name}-sensor")
        )
    else:
        cam = mission.scout.camera
        await agent.command("gimbal", lambda: agent.vehicle.set_gimbal_pitch(cam.pitch_deg))
        sensing_task = asyncio.create_task(_looking(agent, ctx), name=f"{agent.name}-camera")
    as_mission = mission.scout.flight == "mission" and agent.vehicle.has_mission
    # a mission the autopilot refuses, or leaves unfinished, is flown on as a trajectory
    trajectory = (
        mission.scout.flight in ("trajectory", "mission") and agent.vehicle.has_trajectory_control
    )
    velocity = trajectory or (
        mission.scout.flight == "velocity" and agent.vehicle.has_velocity_control
    )
    if mission.scout.flight != "reposition" and not velocity and not as_mission:
        journal.write("scout_flight", vehicle=agent.name, flight="reposition",
                      detail="this backend takes no offboard setpoints: each cell a reposition")
    speed = mission.speeds.cruise_m_s

    def stops(i: int) -> bool:
        # the scout stops where it inspects next; elsewhere it passes through at speed
        return _is_inspect(route[i]) or (i + 1 < len(route) and _is_inspect(route[i + 1]))

    def path_ends(i: int) -> bool:
        # a trajectory dwells at its stops: one path to the route's end
        return i + 1 == len(route) or (not trajectory and stops(i))

    def record(i: int) -> None:
        step = route[i]
        cell = (int(step.col), int(step.row))
        coord.scout_visited(cell)
        journal.write(
            "scout_step",
            vehicle=agent.name,
            index=i,
            planned=list(cell),
            action=step.action,
            cell=agent.cell,
            enu=list(agent.position),
            time_s=agent.clock.now(),
        )

    async def reposition(cell: tuple[int, int], stop: bool) -> None:
        e, n = g.cell_center_enu(*cell)
        await agent.fly_to(float(e), float(n), alt, tol_m=tol, stop=False, speed_m_s=speed,
                           aim_beyond_m=0.0 if stop else lead)

    def cell_of(k: int) -> tuple[int, int]:
        return int(route[k].col), int(route[k].row)

    def inspected(k: int) -> None:
        # an INSPECT step: sensed at its radius where the scout holds (its hover done)
        if _is_inspect(route[k]):
            sense(INSPECT_RADIUS_M)
        record(k)

    try:
        prev = None
        i = ctx.resume.scout_steps_done
        if as_mission and i < len(route):
            # the rest of the route as one autopilot mission: a waypoint per cell entered
            # (fly-through) and per INSPECT (holding the hover where the scout stopped)
            points, holds, vertex_steps = [agent.position], [], []
            for k in range(i, len(route)):
                if k == i or _is_inspect(route[k]) or cell_of(k) != cell_of(k - 1):
                    e, n = g.cell_center_enu(*cell_of(k))
                    points.append((float(e), float(n)))
                    holds.append(INSPECT_HOVER_S if _is_inspect(route[k]) else 0.0)
                    vertex_steps.append([])
                vertex_steps[-1].append(k)
            flight = agent.fly_mission(points, holds, alt, speed, tol)
            try:
                async with contextlib.aclosing(flight) as legs:
                    async for vertex in legs:
                        for k in vertex_steps[vertex - 1]:
                            inspected(k)  # an INSPECT held there INSPECT_HOVER_S
                            i, prev = k + 1, cell_of(k)
                        if sensing_task is None:
                            sensing_task = asyncio.create_task(sensing(),
                                                               name=f"{agent.name}-sensor")
            except MissionRefused as err:
                journal.write("scout_flight", vehicle=agent.name, flight="trajectory",
                              detail=f"the autopilot took no mission: {err}",
                              time_s=agent.clock.now())
                agent.notify(f"{agent.name}: the autopilot took no mission ({err}); "
                             "the scout flies its route as a trajectory")
        while i < len(route):
            step = route[i]
            cell = (int(step.col), int(step.row))
            if velocity and cell != prev:
                # the moves up to the path's end, flown as one path through the cell
                # centres; a trajectory holds each INSPECT's hover at its cell (a dwell)
                j = i
                while not path_ends(j):
                    j += 1
                points = [agent.position]
                dwells = [0.0]
                vertex_steps: list[list[int]] = []
                for k in range(i, j + 1):
                    if k == i or cell_of(k) != cell_of(k - 1):
                        e, n = g.cell_center_enu(*cell_of(k))
                        points.append((float(e), float(n)))
                        dwells.append(0.0)
                        vertex_steps.append([])
                    vertex_steps[-1].append(k)
                    if trajectory and _is_inspect(route[k]):
                        dwells[-1] += INSPECT_HOVER_S
                flown = 0
                flight = agent.follow_path(points, alt, speed, trajectory,
                                           dwell_s=dwells if trajectory else None)
                async with contextlib.aclosing(flight) as path:
                    async for vertex in path:
                        for k in vertex_steps[vertex - 1]:
                            inspected(k)
                        flown = vertex
                        if sensing_task is None:
                            sensing_task = asyncio.create_task(sensing(),
                                                               name=f"{agent.name}-sensor")
                for steps in vertex_steps[flown:]:  # the path ended early: the rest, reposition
                    await reposition(cell_of(steps[0]), stops(steps[-1]))
                    for k in steps:
                        if _is_inspect(route[k]):
                            await agent.clock.sleep(INSPECT_HOVER_S)
                        inspected(k)
                prev = (int(route[j].col), int(route[j].row))
                i = j + 1
                continue
            if cell != prev:
                await reposition(cell, stops(i))
            if sensing_task is None:
                sensing_task = asyncio.create_task(sensing(), name=f"{agent.name}-sensor")
            prev = cell
            if _is_inspect(step):
                await agent.clock.sleep(INSPECT_HOVER_S)
            inspected(i)
            i += 1
    finally:
        if sensing_task is not None:
            sensing_task.cancel()
            (outcome,) = await asyncio.gather(sensing_task, return_exceptions=True)
            if isinstance(outcome, Exception):  # the camera's own errors are reported in it
                _sensor_failed(agent, ctx, outcome)
    journal.write(
        "phase_done",
        vehicle=agent.name,
        phase="scout",
        time_s=agent.clock.now(),
        detections=len(ctx.detections.positives()),
    )
    coord.scout_done()


def _sensor_failed(agent: FlightAgent, ctx: RunContext, err: Exception) -> None:
    """The scout's sensor task died: journalled, shown, an error of the run (not exit 0)."""
    reason = f"{type(err).__name__}: {err}"
    ctx.perception["sensor_error"] = reason
    ctx.journal.write("sensor_failed", vehicle=agent.name, error=reason,
                      time_s=agent.clock.now())
    agent.notify(f"{agent.name}: the scout's sensor failed ({reason}); it sensed nothing after")


def _oracle_positions(ctx: RunContext, plants: list[int], agent: FlightAgent):
    """The oracle's plants into the detection map at their true positions; their ENU."""
    truth = ctx.plants
    if truth is None:
        return []
    classes = class_of_stage(np.asarray(truth.stage)[plants])
    now = agent.clock.now()
    out = []
    for p, c in zip(plants, classes, strict=True):
        e, n = float(truth.x_m[p]), float(truth.y_m[p])
        ctx.detections.add(e, n, int(c), 1.0, ORACLE_SIGMA_M, now)
        out.append((e, n))
    return out


def set_camera_map_model(ctx: RunContext) -> None:
    """The map registers frames at the rate the GPS bias wanders (the filter's model too):
    set before the camera's first frame, and before a resumed run replays its frames. The
    mission's receiver (``gps:``), never ``sim:``: a real flight has no simulator."""
    gps = ctx.mission.gps
    ctx.detections.bias_sigma_m, ctx.detections.bias_tau_s = gps.bias_sigma_m, gps.bias_tau_s


async def _looking(agent: FlightAgent, ctx: RunContext) -> None:
    """The camera loop of a ``model`` scout: a frame each period, detected and mapped.

    Reading and detecting run in a worker thread with a simulated clock standing still
    (``pause_while``), so a sim flight does not depend on the machine's speed and a real
    one keeps its telemetry flowing while the detector works.
    """
    mission, journal, clock = ctx.mission, ctx.journal, agent.clock
    cam = mission.scout.camera
    source = ctx.scout_frames
    stats = ctx.perception
    stats.update(detector="model", camera=describe_source(cam.source), frames=0,
                 undecodable=0, no_pose=0, boxes=0, camera_lost=None,
                 gps_model=mission.gps.kind, fix_types={})
    if source is None or ctx.detector is None:
        stats["camera_lost"] = "no frame source"
        journal.write("camera_lost", vehicle=agent.name, reason="no frame source",
                      time_s=clock.now())
        return
    set_camera_map_model(ctx)
    mapper = FrameMapper(ctx.detector, source.camera, ctx.detections)
    # a resumed run's positives were journalled (``mapped``): not news again
    mapper.reported.update(ctx.plant_ids.map_id(r) for r in ctx.resume.mapped)
    mapper.reported.discard(None)
    try:
        await clock.pause_while(asyncio.to_thread(source.open))
    except CameraError as err:
        stats["camera_lost"] = str(err)
        journal.write("camera_lost", vehicle=agent.name, reason=str(err), time_s=clock.now())
        return
    stall_s = max(5 * cam.period_s, CAMERA_STALL_S)
    last = clock.now()
    last_at: tuple[float, float] | None = None
    try:
        while True:
            here = agent.position
            if last_at is not None and math.dist(here, last_at) < FRAME_MIN_MOVE_M:
                last = clock.now()  # not stalled: not asked
                await clock.sleep(cam.period_s)
                continue
            last_at = here
            frame = await clock.pause_while(asyncio.to_thread(source.read))
            now = clock.now()
            stats["undecodable"] = source.undecodable
            if frame is None:
                ended = getattr(source, "ended", False)
                if ended or now - last > stall_s:
                    reason = "the source ended" if ended else f"no frame for {now - last:.1f} s"
                    stats["camera_lost"] = reason
                    journal.write("camera_lost", vehicle=agent.name, reason=reason,
                                  frames=source.delivered, undecodable=source.undecodable,
                                  time_s=now)
                    return
            else:
                last = now
                frame_time = clock.at_monotonic(frame.received_mono)
                pose = agent.poses.at(frame_time - cam.latency_s, cam.pitch_deg)
                if pose is None:
                    stats["no_pose"] += 1
                else:
                    dets, markers = await clock.pause_while(
                        asyncio.to_thread(mapper.look, frame.image))
                    new = mapper.merge(dets, pose, frame_time + ctx.map_time_offset, markers)
                    stats["frames"], stats["boxes"] = mapper.frames, mapper.boxes
                    if mapper.last_frame is not None:  # what a resume replays the map from
                        journal.write("map_frame", vehicle=agent.name, points=mapper.last_frame,
                                      time_s=frame_time)
                    fix = None if agent.gps_info is None else int(agent.gps_info.fix_type)
                    fixes = stats.setdefault("fix_types", {})
                    fixes[str(fix)] = fixes.get(str(fix), 0) + 1
                    journal.write("scout_frame", vehicle=agent.name, fix_type=fix,
                                  boxes=len(dets), time_s=frame_time,
                                  markers=[] if markers is None else markers[0].tolist())
                    stats["markers_seen"] = mapper.markers_seen
                    if new:
                        ctx.coordinator.add_positions([(p.east, p.north) for p in new], agent.grid)
                        journal.write(
                            "mapped",
                            vehicle=agent.name,
                            plants=[_mapped_record(ctx, p) for p in new],
                            cell=agent.cell,
                            enu=list(agent.position),
                            time_s=frame_time,
                        )
            await clock.sleep(cam.period_s)
    except Exception as err:  # noqa: BLE001 - a dead camera task is reported, the scout flies on
        reason = str(err) if isinstance(err, AqrError) else f"{type(err).__name__}: {err}"
        stats["camera_lost"] = stats["camera_error"] = reason
        journal.write("camera_failed", vehicle=agent.name, error=reason, frames=mapper.frames,
                      time_s=clock.now())
        agent.notify(f"{agent.name}: the scout camera failed ({reason}); the scout flies its "
                     "route on without it, the capture side plans from what was mapped")
    finally:
        source.close()
        # the route is flown (or the camera gone): the map re-solved from all its frames,
        # journalled whole, so a resume plans from these positions too
        stats["duplicates_folded"] = folded = mapper.finish()
        journal.write("map_refined", vehicle=agent.name, folded=folded,
                      plants=[_mapped_record(ctx, p, exact=True)
                              for p in ctx.detections.positives()],
                      time_s=clock.now())


def _mapped_record(ctx: RunContext, plant: MappedPlant, exact: bool = False) -> dict:
    """A mapped positive as the journal holds it: its run id (``flight.plant_ids``), ENU,
    class, confidence, sigma; rounded, or ``exact`` (a resumed run plans from them)."""
    def r(value: float, digits: int) -> float:
        return float(value) if exact else round(value, digits)

    return {"id": ctx.plant_ids.run_id(plant.id), "enu": [r(plant.east, 2), r(plant.north, 2)],
            "class": plant.class_name, "confidence": r(plant.confidence, 3),
            "sigma_m": r(plant.sigma_m, 3)}

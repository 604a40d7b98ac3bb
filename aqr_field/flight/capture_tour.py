"""The capture phase of ``capture.policy: planner``: tours of the detection map within the battery.

The capture drone waits on the ground (disarmed, so its battery waits too) until the
coordinator has work: the first cluster on the detection map the scout is filling.
Then, until the battery says stop: plan a tour (``planning.tour``) from here over the
positives this drone may take (``Coordinator.open_plants``) within the battery left
minus the reserve and a planning margin (the return home is the tour's last leg),
claim its plants, fly its first visit (``planning.visit``: the Eq. 4 capture frame,
the orbit, clear legs between), and plan again, so detections that arrived meanwhile
and the battery actually used count at once. When no orbit fits any more, visits
without an orbit (one capture frame) use what is left; when nothing fits, the phase
ends and the drone returns. A plant is visited once across all capture drones.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from aqr_field.field.camera import CLASS_NAMES, Camera
from aqr_field.flight.capture_phase import FrameCommits, _settle_yaw, point_camera, take_frame
from aqr_field.flight.context import RunContext
from aqr_field.flight.flight_agent import FlightAgent
from aqr_field.perception.detection_map import MappedPlant
from aqr_field.planning.coverage import FramePose, FramingRecord, shown
from aqr_field.planning.energy import RETURN_MARGIN, Cost, FlightModel
from aqr_field.planning.legs import Canopies, clear_path
from aqr_field.planning.tour import MAX_CANDIDATES, cluster_counts, plan_tour, prizes
from aqr_field.planning.visit import (
    Stop,
    VisitPlan,
    VisitSettings,
    plan_visit,
    transit_legs,
    travel_cost,
)

__all__ = ["PLAN_MARGIN_FRAC", "TRACK_MARGIN_M", "run_tour_capture", "transit_up_m"]

# added to min_clearance_m: the drone is released 0.3 m before a waypoint and overshoots,
# plus tracking error in gusts (the DQN capture phase's orbits keep the same 0.6 m)
TRACK_MARGIN_M = 0.6
PLAN_MARGIN_FRAC = 0.02  # battery held back from each plan for the model's error
NEWS_WAIT_S = 20.0  # nothing fits now but the scout still flies: wait this long for news
LAYER_M = 1.5  # a second capture drone cruises this much higher than the first
RANK_DISTANCE_M = 30.0  # a candidate this far away ranks as half its prize


def transit_up_m(mission, layer: int) -> float:
    """The cruising height of the ``layer``-th capture drone (0: the mission's capture_m)."""
    return min(mission.altitudes.capture_m + LAYER_M * layer, mission.altitudes.scout_m - 2.0)


class _Planner:
    """One drone's visits, planned from the detection map and cached per mapped position."""

    def __init__(self, agent: FlightAgent, ctx: RunContext, layer: int, solver: str):
        m = ctx.mission
        self.agent, self.ctx, self.solver = agent, ctx, solver
        self.model = FlightModel.for_mission(m)
        self.canopies = Canopies.of(ctx.plants)
        self.settings = VisitSettings(
            camera=ctx.camera or Camera(),
            model=self.model,
            speed_m_s=m.speeds.capture_m_s,
            transit_up_m=transit_up_m(m, layer),
            cruise_m_s=m.speeds.cruise_m_s,
            clearance_m=m.safety.min_clearance_m,
            margin_m=TRACK_MARGIN_M,
            orbit_radius_m=m.orbit.radius_m,
            orbit_azimuths=m.orbit.azimuths,
            orbit_passes_m=tuple(m.orbit_pass_heights(agent.vehicle.altitude_drift_m)),
            yaw_deg=agent.grid.heading_deg,
            grid=agent.grid,
            fixed_pitch_deg=agent.fixed_pitch_deg,
        )
        self._plans: dict[tuple, VisitPlan | None] = {}
        if ctx.framing is None:  # the first capture drone's: every drone's frames count
            # what the frames so far show, from their poses (a resumed run's journalled too)
            ctx.framing = FramingRecord(self.settings.camera)
            for f in ctx.frames.values():
                if f.get("pose") and len(f["pose"]) == 5:
                    ctx.framing.add(FramePose(*map(float, f["pose"])))
        self.record = ctx.framing

    def home_cost(self, p) -> Cost:
        a = self.agent
        d = math.hypot(p[0] - a.home_enu[0], p[1] - a.home_enu[1])
        return self.model.return_home(d, p[2], self.ctx.mission.altitudes.scout_m) * RETURN_MARGIN

    def travel(self, a, b) -> Cost:
        return travel_cost(self.model, self.settings.speed_m_s, a, b, self.settings.cruise_m_s)

    def visit_plan(self, p: MappedPlant, prize: float, orbit: bool) -> VisitPlan | None:
        key = (p.id, round(p.east, 2), round(p.north, 2), p.class_id, orbit)
        if key not in self._plans:
            self._plans[key] = plan_visit(
                p.id, p.east, p.north, p.class_id, p.sigma_m, prize, self.settings,
                self.canopies, self.ctx.plants, orbit=orbit,
            )
        return self._plans[key]

    def plan(self, here, budget: float, orbit: bool):
        coord = self.ctx.coordinator
        everyone = self.ctx.detections.positives()
        unframed = [p for p, f in zip(everyone, self.record.framed(everyone), strict=True)
                    if not f]
        new = {p.id for p in unframed}
        open_ = [p for p in coord.open_plants(self.agent.name) if p.id in new]
        if not open_:
            return None, {}
        xy = np.array([(p.east, p.north) for p in unframed])
        counts = dict(zip((p.id for p in unframed), cluster_counts(xy), strict=True))
        value = prizes([p.confidence for p in open_], [counts[p.id] for p in open_])
        # offered to the solver: the best by prize, nearer ones first among equals
        far = np.hypot([p.east - here[0] for p in open_], [p.north - here[1] for p in open_])
        best = np.argsort(-value / (1.0 + far / RANK_DISTANCE_M), kind="stable")[:MAX_CANDIDATES]
        plans = {}
        for i in best:
            vp = self.visit_plan(open_[i], float(value[i]), orbit)
            if vp is None:
                continue
            # worth what its capture frame frames that no frame has yet (itself at least)
            pose = FramePose(vp.pose.east, vp.pose.north, vp.pose.up, vp.pose.yaw_deg,
                             vp.pose.pitch_deg)
            gain = sum(q.confidence for q in shown(self.settings.camera, pose, unframed)
                       if q.id != vp.plant)
            prize = float(value[i]) + gain
            plans[vp.plant] = dataclasses.replace(
                vp, visit=dataclasses.replace(vp.visit, prize=prize))
        tour = plan_tour(
            here, [vp.visit for vp in plans.values()], self.travel, self.home_cost, budget,
            solver=self.solver,
        )
        return tour, plans


def _frame_id(plant: int, st: Stop) -> str:
    """The dataset's id of the frame a stop of the visit of ``plant`` (its run id,
    ``flight.plant_ids``) takes: a resumed run knows its frames by it."""
    if st.frame == "capture":
        return f"visit-m{plant:05d}"
    return f"orbit-m{plant:05d}-w{st.waypoint:02d}"


async def fly_visit(
    agent: FlightAgent, ctx: RunContext, commits: FrameCommits, plan: VisitPlan, planner: _Planner,
    first: int = 0,
) -> bool:
    """Fly one visit's stops from ``first`` on and take their frames; False if no clear way
    there was found. The journal and the frame ids name the plant by its run id."""
    m, s = ctx.mission, planner.settings
    name = ctx.plant_ids.run_id(plan.plant)
    need = s.clearance_m + s.margin_m
    here = (*agent.position, agent.alt_rel_m)
    legs, cruise = [], s.cruise_m_s or s.speed_m_s
    way = plan.stops[first].point if first < len(plan.stops) else None  # None: all were flown
    for target, v in transit_legs(here, way, s.speed_m_s, cruise) if way else []:
        path = clear_path(here, target, planner.canopies, need, s.transit_up_m)
        if path is None:
            commits.journal("visit_skipped", vehicle=agent.name, plant=name,
                            reason="no clear leg to its capture pose", time_s=agent.clock.now())
            return False
        legs += [(p, v) for p in path]
        here = target
    speed = m.speeds.capture_m_s
    for k, (p, v) in enumerate(legs):
        if k < len(legs) - 1 or v != speed:  # the capture pose itself is flown below
            await agent.fly_to(p[0], p[1], agent.rel_alt_for_agl(p[2]), tol_m=0.5, speed_m_s=v)
    east, north, class_id, sigma_m = plan.planned_from
    commits.journal("visit_start", vehicle=agent.name, plant=name,
                    mapped={"enu": [east, north], "class": CLASS_NAMES[class_id],
                            "sigma_m": sigma_m},
                    pose=[plan.pose.east, plan.pose.north, plan.pose.up],
                    expected_aqr=round(plan.pose.expected_aqr, 3),
                    orbit_waypoints=sum(st.frame == "orbit" for st in plan.stops),
                    notes=plan.orbit.summary() if plan.orbit else [], time_s=agent.clock.now())
    pitch = None
    for st in plan.stops[first:]:
        if st.frame is not None and st.pitch_deg != pitch:
            await point_camera(agent, st.pitch_deg)  # a fixed camera stays as mounted
            pitch = st.pitch_deg
        # stops are heights above the ground (home can sit below the resting vehicle)
        await agent.fly_to(st.east, st.north, agent.rel_alt_for_agl(st.up), yaw_deg=st.yaw_deg,
                           tol_m=0.3 if st.frame else 0.5, speed_m_s=speed)
        if st.frame is None:
            continue
        await _settle_yaw(agent, st.yaw_deg)
        seen = st.pitch_deg if agent.fixed_pitch_deg is None else agent.fixed_pitch_deg
        planner.record.add(FramePose(st.east, st.north, st.up, st.yaw_deg, seen))
        if st.frame == "capture":
            agent.phase = "capture"
            await take_frame(agent, ctx, commits, _frame_id(name, st), "capture",
                             subject=(east, north), plant=name, planned=list(st.point))
        else:
            agent.phase = "orbit"
            await take_frame(agent, ctx, commits, _frame_id(name, st), "orbit",
                             subject=(east, north), plant=name, waypoint=st.waypoint,
                             planned=list(st.point))
    agent.phase = "capture"
    if any(st.frame == "orbit" for st in plan.stops):
        ctx.orbited.add(name)
        commits.journal("orbit_done", vehicle=agent.name, plant=name, time_s=agent.clock.now())
    commits.journal("visit_done", vehicle=agent.name, plant=name, time_s=agent.clock.now())
    return True


async def _finish_open_visit(
    agent: FlightAgent, ctx: RunContext, commits: FrameCommits, planner: _Planner, budget: float
) -> None:
    """A resumed run: the rest of the visit this drone was flying when the run stopped (the
    frames it had not taken yet), before any new tour, as the uninterrupted run would have
    gone on: planned again from where the plant was mapped when the visit was planned,
    so its stops and frame ids are the killed run's; left alone if it no longer fits the
    battery, or its plant is no longer on the map."""
    started = ctx.resume.open_visits.get(agent.name)
    coord = ctx.coordinator
    if started is None:
        return
    name = started["plant"]
    at = ctx.plant_ids.map_id(name)
    if at is None or not 0 <= at < len(ctx.detections.plants):
        return
    p = ctx.detections.plants[at]
    if p.id in coord.visited or coord.claims.get(p.id, agent.name) != agent.name:
        return
    mapped = started.get("mapped")  # absent in journals written before it was journalled
    if mapped is not None:
        (east, north), cls = mapped["enu"], CLASS_NAMES.index(mapped["class"])
        p = dataclasses.replace(p, east=float(east), north=float(north), class_id=cls,
                                sigma_m=float(mapped["sigma_m"]))
    plan = planner.visit_plan(p, p.confidence, orbit=started.get("orbit_waypoints", 0) > 0)
    if plan is None:
        return
    left = [k for k, st in enumerate(plan.stops)
            if st.frame is not None and _frame_id(name, st) not in ctx.frames]
    here = (*agent.position, max(agent.alt_rel_m, 0.0))
    tour = plan_tour(here, [plan.visit], planner.travel, planner.home_cost, budget,
                     solver=planner.solver)
    commits.journal("visit_resumed", vehicle=agent.name, plant=name, frames_left=len(left),
                    fits=bool(tour.visits), time_s=agent.clock.now())
    if not tour.visits:
        return
    coord.claim(agent.name, [p.id])
    coord.start_visit(agent.name, p.id)
    try:
        await fly_visit(agent, ctx, commits, plan, planner,
                        first=left[0] if left else len(plan.stops))
    finally:
        coord.end_visit(agent.name)


async def run_tour_capture(
    agent: FlightAgent, ctx: RunContext, layer: int = 0, solver: str = "ortools"
) -> None:
    """Wait for the first cluster, then visit what the battery allows; ``layer`` is this
    drone's index among the capture drones (its cruising height)."""
    m, coord = ctx.mission, ctx.coordinator
    agent.phase = "handover"
    ctx.journal.write("phase", vehicle=agent.name, phase="handover", time_s=agent.clock.now())
    ready = await coord.wait_for(coord.work_ready, agent.clock, m.battery.capacity_min * 60.0)
    if not ready:
        ctx.journal.write("nothing_to_capture", vehicle=agent.name, time_s=agent.clock.now(),
                          detail="the scout mapped no positive")
        return
    planner = _Planner(agent, ctx, layer, solver)
    up = planner.settings.transit_up_m
    if not agent.in_air:
        await agent.takeoff(up)
    commits = FrameCommits(agent, ctx)
    phase = "capture" if sum(v.flies_capture for v in m.vehicles) == 1 else f"capture:{agent.name}"
    try:
        commits.journal("phase", vehicle=agent.name, phase="capture", policy="planner",
                        solver=solver, time_s=agent.clock.now())
        await point_camera(agent, -90.0)
        left = agent.battery.remaining_frac if agent.battery else 0.0
        await _finish_open_visit(agent, ctx, commits, planner,
                                 left - m.battery.reserve_frac - PLAN_MARGIN_FRAC)
        orbit = True
        while True:
            here = (*agent.position, max(agent.alt_rel_m, 0.0))
            left = agent.battery.remaining_frac if agent.battery else 0.0
            budget = left - m.battery.reserve_frac - PLAN_MARGIN_FRAC
            version = ctx.detections.version
            tour, plans = planner.plan(here, budget, orbit)
            chosen = [] if tour is None else [v.plant for v in tour.visits]
            coord.claim(agent.name, chosen)
            commits.journal(
                "tour", vehicle=agent.name, plants=[ctx.plant_ids.run_id(p) for p in chosen],
                orbits=orbit,
                points=[list(map(lambda x: round(x, 2), v.start)) for v in tour.visits]
                if tour else [],
                battery_frac=round(tour.cost.frac, 4) if tour else 0.0,
                time_s_planned=round(tour.cost.time_s, 1) if tour else 0.0,
                budget_frac=round(budget, 4), battery_left=round(left, 4),
                map_version=version, time_s=agent.clock.now(),
            )
            if not chosen:
                if tour is not None and orbit:
                    orbit = False  # no orbit fits: single capture frames use what is left
                    continue
                if coord.scout_finished or tour is not None:
                    # battery: visits were planned, none fits; else no positive is left
                    # to visit, or none left has a clear capture pose
                    reason = ("battery" if plans else "no positive left" if tour is None
                              else "no clear capture pose")
                    commits.journal("tour_end", vehicle=agent.name, reason=reason,
                                    battery_left=round(left, 4), time_s=agent.clock.now())
                    break
                await coord.wait_for(
                    lambda v=version: ctx.detections.version != v or coord.scout_finished,
                    agent.clock, NEWS_WAIT_S,
                )
                continue
            plan = plans[chosen[0]]
            coord.start_visit(agent.name, plan.plant)
            try:
                await fly_visit(agent, ctx, commits, plan, planner)
            finally:
                coord.end_visit(agent.name)
        commits.journal("phase_done", vehicle=agent.name, phase=phase, time_s=agent.clock.now())
    finally:
        coord.release(agent.name)
        await commits.close()

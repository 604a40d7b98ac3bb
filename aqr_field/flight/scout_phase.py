"""The scout phase: fly the Q-table's route at scout altitude and sense positives.

The route comes from ``policy.routes.plan_route`` (``value-coverage`` by default,
``greedy`` or ``lawnmower`` on request). Moves pass through cell centres without
stopping; INSPECT hovers and senses with the wider radius (SPEC: 8 m moving, 14 m on
INSPECT, horizontal distance). Detections come from the vehicle's sensor: the
simulator has one (``detect_positives``); a real vehicle has no on-board detector
yet, so a real scout flies its route and records no detections (the capture drone
then works on the prior table's region).
"""

from __future__ import annotations

import asyncio
import math

import numpy as np

from aqr_field.flight.context import RunContext
from aqr_field.flight.flight_agent import FlightAgent
from aqr_field.policy.routes import Step, plan_route

__all__ = ["MOVING_RADIUS_M", "INSPECT_RADIUS_M", "SENSE_PERIOD_S", "run_scout"]

MOVING_RADIUS_M = 8.0
INSPECT_RADIUS_M = 14.0
SENSE_PERIOD_S = 0.5
INSPECT_HOVER_S = 2.0
# PX4's defaults, MPC_ACC_HOR 3 m/s^2 and MPC_JERK_AUTO 4 m/s^3: the deceleration takes
# about 0.75 s to build up, flown at nearly full speed
BRAKE_M_S2 = 3.0
BRAKE_BUILD_UP_S = 0.4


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
    sensor = getattr(agent.vehicle, "detect_positives", None)
    if sensor is None:
        journal.write(
            "no_detector",
            vehicle=agent.name,
            detail="this vehicle has no disease detector; the scout records none",
        )
    alt = mission.altitudes.scout_m
    # passing through: accept a cell well before its centre, so the scout keeps its speed
    tol = 0.45 * min(g.cell_width_m, g.cell_length_m)
    lead = braking_distance_m(mission.speeds.cruise_m_s)

    def sense(radius: float) -> None:
        if sensor is None:
            return
        new = [int(p) for p in sensor(radius) if int(p) not in coord.detected]
        if new:
            coord.add_detections(new, agent.cell)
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

    sensing_task = asyncio.create_task(sensing(), name=f"{agent.name}-sensor")
    try:
        prev = None
        for i, step in enumerate(route):
            if i < ctx.resume.scout_steps_done:
                continue
            cell = (int(step.col), int(step.row))
            inspect = _is_inspect(step)
            # the scout stops where it inspects next; elsewhere it passes through at speed
            stops = inspect or (i + 1 < len(route) and _is_inspect(route[i + 1]))
            if cell != prev:
                e, n = g.cell_center_enu(*cell)
                await agent.fly_to(
                    float(e),
                    float(n),
                    alt,
                    tol_m=tol,
                    stop=False,
                    speed_m_s=mission.speeds.cruise_m_s,
                    aim_beyond_m=0.0 if stops else lead,
                )
            prev = cell
            if inspect:
                await agent.clock.sleep(INSPECT_HOVER_S)
                sense(INSPECT_RADIUS_M)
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
    finally:
        sensing_task.cancel()
    journal.write(
        "phase_done",
        vehicle=agent.name,
        phase="scout",
        time_s=agent.clock.now(),
        detections=len(coord.detected),
    )
    coord.scout_done()

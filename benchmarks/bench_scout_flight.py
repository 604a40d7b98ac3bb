"""The scout's route flown three ways on the sim multirotor, side by side, in simulated time.

- ``trajectory``: each run of cells up to the next stop as position + velocity +
  acceleration setpoints along the timed path of ``planning.trajectory``
  (``scout.flight: trajectory``), ten a second;
- ``velocity``: each run of cells up to the next stop as velocity setpoints from
  ``planning.path_follow`` (``scout.flight: velocity``), ten a second;
- ``reposition`` (baseline): each cell a reposition aimed the braking distance beyond it,
  the next one commanded on passing it (``scout.flight: reposition``, as
  ``FlightAgent.fly_to`` passes a cell: past it along the leg, within the tolerance).

Both stop where the route inspects (2 s hover) and at its end. The routes are the demo
package's value-coverage route on ``missions/px4_sitl.yaml``'s field (200 steps, and the
60-step short variant). Printed: time, the route's length through the cell centres, the
distance flown, the average speed along the route (its length / time) and its share of
the cruise speed, and velocity / reposition time as a ratio. No wind, no GPS noise:
the guidance, not the estimate, is compared. (PX4 SITL's figures, same routes, are in
``docs/vehicles.md``.)

Run: ``python benchmarks/bench_scout_flight.py``
"""

from __future__ import annotations

import math

from aqr_field.flight.scout_phase import INSPECT_HOVER_S, braking_distance_m
from aqr_field.mission import load_mission
from aqr_field.planning.path_follow import PathFollower
from aqr_field.planning.trajectory import ACCEL_M_S2, PathTrajectory, planned_time_s
from aqr_field.policy.package import load_package
from aqr_field.policy.routes import plan_route
from sim_backend.multirotor import Multirotor, OffboardSetpoint

DT = 0.01
PERIOD = 0.1
MISSION = "missions/px4_sitl.yaml"


def _drone(start, alt):
    d = Multirotor("scout")
    d.armed, d.on_ground, d.mode = True, False, "HOLD"
    d.pos = [start[0], start[1], alt]
    d.target = list(d.pos)
    return d


def _run(d, seconds, t):
    for _ in range(round(seconds / DT)):
        d.step(t, DT, (0.0, 0.0))
        t += DT
    return t


def _legs(route, grid):
    """[(cell centres of a run of moves, whether an INSPECT follows)] up to each stop."""
    out, cur = [], []
    for i, s in enumerate(route):
        c = tuple(float(x) for x in grid.cell_center_enu(s.col, s.row))
        if s.action != "INSPECT" and (not cur or c != cur[-1]):
            cur.append(c)
        last = i == len(route) - 1
        if s.action == "INSPECT" or last or route[i + 1].action == "INSPECT":
            if cur:
                out.append((cur, s.action == "INSPECT" or not last))
            cur = []
    return out


def fly_velocity(start, legs, speed, alt):
    d, t = _drone(start, alt), 0.0
    for cells, inspect in legs:
        follower = PathFollower([tuple(d.pos[:2]), *cells], speed, alt)
        while True:
            c = follower.command(*d.pos)
            if c.done:
                break
            d.offboard(OffboardSetpoint((c.east_m_s, c.north_m_s, c.up_m_s)))
            t = _run(d, PERIOD, t)
        d.hold()
        t = _run(d, INSPECT_HOVER_S if inspect else 0.0, t)
    return t, d


def fly_trajectory(start, legs, speed, alt):
    d, t = _drone(start, alt), 0.0
    for cells, inspect in legs:
        path = PathTrajectory([tuple(d.pos[:2]), *cells], speed, alt)
        while True:
            c = path.command(d.pos[0], d.pos[1], PERIOD)
            if c.done:
                break
            d.offboard(OffboardSetpoint((c.east_m_s, c.north_m_s, 0.0), None,
                                        (c.east_m, c.north_m, alt),
                                        (c.east_m_s2, c.north_m_s2, 0.0)))
            t = _run(d, PERIOD, t)
        d.hold()
        t = _run(d, INSPECT_HOVER_S if inspect else 0.0, t)
    return t, d


def bounds(start, legs, speed):
    """(planned, no corners) moving times, s, and the hovers' total."""
    planned = corners_free = 0.0
    here = start
    for cells, _ in legs:
        pts = [here, *cells]
        planned += planned_time_s(pts, speed)
        length = sum(math.dist(a, b) for a, b in zip(pts, pts[1:], strict=False))
        ramp = speed * speed / ACCEL_M_S2  # to cruise and back down
        corners_free += (length / speed + speed / ACCEL_M_S2 if length >= ramp
                         else 2.0 * math.sqrt(length / ACCEL_M_S2))
        here = cells[-1]
    hover = INSPECT_HOVER_S * sum(1 for _, inspect in legs if inspect)
    return planned, corners_free, hover


def fly_reposition(start, legs, speed, alt, tol):
    d, t, lead = _drone(start, alt), 0.0, braking_distance_m(speed)
    for cells, inspect in legs:
        for k, (e, n) in enumerate(cells):
            stop = k == len(cells) - 1
            pe, pn = d.pos[0], d.pos[1]
            dist = math.hypot(e - pe, n - pn)
            ue, un = ((e - pe) / dist, (n - pn) / dist) if dist > 1e-6 else (0.0, 0.0)
            aim = 0.0 if stop else lead
            d.goto(e + ue * aim, n + un * aim, alt, None, speed_m_s=speed)
            while True:
                t = _run(d, PERIOD, t)
                de, dn = d.pos[0] - e, d.pos[1] - n
                if stop:
                    if math.hypot(de, dn) < tol and math.hypot(*d.vel[:2]) < 0.5:
                        break
                elif (math.hypot(de, dn) < tol
                      or (de * ue + dn * un >= 0 and abs(de * un - dn * ue) < tol)):
                    break
        t = _run(d, INSPECT_HOVER_S if inspect else 0.0, t)
    return t, d


def main() -> None:
    mission = load_mission(MISSION)
    grid, speed, alt = mission.grid_map(), mission.speeds.cruise_m_s, mission.altitudes.scout_m
    qtable = load_package(mission.policy_path).qtable
    tol = 0.45 * min(grid.cell_width_m, grid.cell_length_m)
    print(f"{'route':<22}{'flight':<12}{'time s':>8}{'route m':>9}{'flown m':>9}{'m/s':>7}"
          f"{'of cruise':>11}")
    for steps in (200, 60):
        route = plan_route("value-coverage", qtable, grid.cols, grid.rows, (0, 0), steps)
        legs = _legs(route, grid)
        start = tuple(float(x) for x in grid.cell_center_enu(0, 0))
        length = sum(math.dist(a, b) for cells, _ in legs
                     for a, b in zip(cells, cells[1:], strict=False))
        length += sum(math.dist(a[0][-1], b[0][0]) for a, b in zip(legs, legs[1:], strict=False))
        times = {}
        label = f"{steps} steps, {sum(len(c) for c, _ in legs)} cells"
        for name in ("trajectory", "velocity", "reposition"):
            if name == "trajectory":
                t, d = fly_trajectory(start, legs, speed, alt)
            elif name == "velocity":
                t, d = fly_velocity(start, legs, speed, alt)
            else:
                t, d = fly_reposition(start, legs, speed, alt, tol)
            times[name] = t
            print(f"{label:<22}{name:<12}{t:8.0f}{length:9.0f}{d.distance_m:9.0f}"
                  f"{length / t:7.2f}{length / t / speed:11.0%}")
        print(f"{'':<22}time / reposition's: trajectory "
              f"{times['trajectory'] / times['reposition']:.2f}, velocity "
              f"{times['velocity'] / times['reposition']:.2f}")
        planned, free, hover = bounds(start, legs, speed)
        for name, moving in (("planned", planned), ("no corners", free)):
            print(f"{label:<22}{name:<12}{moving + hover:8.0f}{length:9.0f}{'':>9}"
                  f"{length / (moving + hover):7.2f}{length / (moving + hover) / speed:11.0%}"
                  f"   moving legs only: {length / moving:.2f} m/s, "
                  f"{length / moving / speed:.0%} ({hover:.0f} s of hovers left out)")


if __name__ == "__main__":
    main()

"""The capture tour: which detected positives to visit, in what order, within the battery.

Each candidate visit (``Visit``) has a prize, where it starts and ends, and its own cost
(the frame at its Eq. 4 pose and its orbit, from ``planning.energy``). The prize ranks
what to visit first: dead and diseased plants by the detector's confidence, times
``1 + CLUSTER_WEIGHT * (positives within CLUSTER_RADIUS_M)`` so clusters come first (an
outbreak's core, and an orbit there frames its neighbours too). Only the
``MAX_CANDIDATES`` best are offered to the solver (the rest wait for a replan).

``plan_tour`` is a prize-collecting route with a battery budget, solved with OR-Tools
routing: start at the drone, end at home (the return leg is the last arc, so the tour
always leaves the return), one ``battery`` dimension (fractions of a charge, integer
micro-units) capped at the budget and one ``time`` dimension; a visit left out costs
its prize (a disjunction), so the solver takes the most prize the battery allows,
then the least battery for it. ``solver="nearest"`` is the baseline it is measured
against (``benchmarks/bench_capture_yield.py``): the nearest visit that still fits,
repeatedly. Both are deterministic (no wall-clock limit in the search).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from ortools.constraint_solver import pywrapcp, routing_enums_pb2

from aqr_field.planning.energy import Cost

__all__ = [
    "CLUSTER_RADIUS_M",
    "MAX_CANDIDATES",
    "Tour",
    "Visit",
    "cluster_counts",
    "plan_tour",
    "prizes",
]

CLUSTER_RADIUS_M = 5.0
CLUSTER_WEIGHT = 0.25
MAX_CANDIDATES = 16
_UNITS = 1_000_000  # battery micro-fractions per full charge (the solver's integers)
_PRIZE_UNITS = 100 * _UNITS  # a prize of 1 outweighs any battery the tour can spend
_SOLUTIONS = 60  # local-search solutions per solve: bounded work, deterministic

Point = tuple[float, float, float]


@dataclass(frozen=True)
class Visit:
    """One plant's visit: enter at ``start``, leave at ``end``, costing ``cost``."""

    plant: int
    prize: float
    start: Point
    end: Point
    cost: Cost


@dataclass(frozen=True)
class Tour:
    """Visits in order, what the whole flight to home costs and the budget it fits."""

    visits: list[Visit]
    cost: Cost
    budget_frac: float
    solver: str

    @property
    def prize(self) -> float:
        return float(sum(v.prize for v in self.visits))


def cluster_counts(points: np.ndarray, radius_m: float = CLUSTER_RADIUS_M) -> np.ndarray:
    """For each point ``(n, 2)``, how many *other* points lie within ``radius_m``."""
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    d = np.hypot(*(points[:, None, :] - points[None, :, :]).transpose(2, 0, 1))
    return (d <= radius_m).sum(axis=1) - 1


def prizes(confidence: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """A visit's value: confidence, times more for each positive neighbour (clusters first)."""
    return np.asarray(confidence, float) * (1.0 + CLUSTER_WEIGHT * np.asarray(neighbours, float))


def plan_tour(
    start: Point,
    visits: Sequence[Visit],
    travel: Callable[[Point, Point], Cost],
    home_cost: Callable[[Point], Cost],
    budget_frac: float,
    solver: str = "ortools",
) -> Tour:
    """The tour from ``start`` through some of ``visits`` and home within ``budget_frac``.

    ``travel(a, b)`` is the cost of the clear flight from point a to point b;
    ``home_cost(p)`` the return from p (landing included).
    """
    visits = list(visits)
    if solver == "nearest":
        order = _nearest(start, visits, travel, home_cost, budget_frac)
    elif solver == "ortools":
        order = _routing(start, visits, travel, home_cost, budget_frac)
    else:
        raise ValueError(f"tour solver: {solver!r} is not ortools or nearest")
    chosen = [visits[i] for i in order]
    return Tour(chosen, _tour_cost(start, chosen, travel, home_cost), budget_frac, solver)


def _tour_cost(start, chosen, travel, home_cost) -> Cost:
    total, here = Cost(), start
    for v in chosen:
        total += travel(here, v.start) + v.cost
        here = v.end
    return total + home_cost(here)


def _nearest(start, visits, travel, home_cost, budget) -> list[int]:
    order, used, here = [], 0.0, start
    left = set(range(len(visits)))
    while left:
        fits = []
        for i in sorted(left):
            step = travel(here, visits[i].start) + visits[i].cost
            if used + step.frac + home_cost(visits[i].end).frac <= budget:
                fits.append((step.frac, i, step))
        if not fits:
            break
        _, i, step = min(fits, key=lambda f: (f[0], f[1]))
        order.append(i)
        used += step.frac
        here = visits[i].end
        left.discard(i)
    return order


def _routing(start, visits, travel, home_cost, budget) -> list[int]:
    n = len(visits)
    if n == 0 or budget <= 0:
        return []
    home = n + 1
    # node 0: the drone, 1..n: visits, n + 1: home
    ends = [start] + [v.end for v in visits]
    frac = np.zeros((n + 2, n + 2), dtype=np.int64)
    secs = np.zeros((n + 2, n + 2), dtype=np.int64)
    for a in range(n + 1):
        back = home_cost(ends[a])
        frac[a, home], secs[a, home] = _units(back.frac), math.ceil(back.time_s)
        for b in range(1, n + 1):
            if a == b:
                continue
            c = travel(ends[a], visits[b - 1].start) + visits[b - 1].cost
            frac[a, b], secs[a, b] = _units(c.frac), math.ceil(c.time_s)
    manager = pywrapcp.RoutingIndexManager(n + 2, 1, [0], [home])
    routing = pywrapcp.RoutingModel(manager)

    battery = routing.RegisterTransitMatrix(frac.tolist())
    routing.SetArcCostEvaluatorOfAllVehicles(battery)
    routing.AddDimension(battery, 0, _units(budget), True, "battery")
    routing.AddDimension(routing.RegisterTransitMatrix(secs.tolist()), 0, 10**9, True, "time")
    prize_units = [max(1, int(v.prize * _PRIZE_UNITS)) for v in visits]
    for k in range(n):
        routing.AddDisjunction([manager.NodeToIndex(k + 1)], prize_units[k])
    params = pywrapcp.DefaultRoutingSearchParameters()
    params.first_solution_strategy = routing_enums_pb2.FirstSolutionStrategy.PATH_CHEAPEST_ARC
    params.local_search_metaheuristic = (
        routing_enums_pb2.LocalSearchMetaheuristic.GUIDED_LOCAL_SEARCH
    )
    params.solution_limit = _SOLUTIONS
    solution = routing.SolveWithParameters(params)
    if solution is None:
        return []
    order, index = [], routing.Start(0)
    while not routing.IsEnd(index):
        node = manager.IndexToNode(index)
        if 1 <= node <= n:
            order.append(node - 1)
        index = solution.Value(routing.NextVar(index))
    return order


def _units(frac: float) -> int:
    return int(math.ceil(frac * _UNITS))

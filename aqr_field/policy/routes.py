"""Scout routes over the grid: the paper's greedy rollout and the routes we fly by default.

A cell-only Q-table cannot know which cells were already seen, so its literal greedy
rollout (``greedy``, kept for reproducing the paper) settles into a loop. The default
``value-coverage`` route visits every cell within the step budget whenever that is
possible, in an order set by the table's value and the travel distance, so nothing is
skipped and the most valuable cells come first (SPEC, "Scout route at deployment"):

1. Coverage tour, greedy nearest-best: from the current cell go to the unvisited cell
   maximising ``value_n - distance_penalty * manhattan_distance`` (``value_n`` is
   ``max_a Q`` normalised to [0, 1] over the table), by N/S/E/W steps that prefer
   unvisited and more valuable cells on the way. Every cell passed is covered. If the
   tour would not fit the budget, the penalty is raised (down to nearest-unvisited) and,
   last, a lawnmower from the nearest corner is used; with a budget too small for any
   full coverage, the candidate covering most cells within it is flown.
2. Spare steps buy INSPECTs (the wider 14 m sensor): first at the first visit of the
   top-ranked cells, up to a tenth of the grid, then, after coverage, at the next-ranked
   cells reached by the same nearest-best rule until the budget is spent.

``lawnmower`` is the boustrophedon baseline (rows in turn, alternating direction) and
``random`` draws uniform actions. Every route is a list of ``Step(col, row, action)``:
the action taken and the cell it led to (a move off the grid leaves the drone in place).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from aqr_field.errors import ConfigError
from aqr_field.policy.qtable import ACTIONS, ScoutQTable

__all__ = ["DEFAULT_ROUTE", "ROUTE_KINDS", "Step", "plan_route"]

ROUTE_KINDS = ("greedy", "value-coverage", "lawnmower", "random")
DEFAULT_ROUTE = "value-coverage"
DEFAULT_DISTANCE_PENALTY = 0.05  # normalised value per step of travel
_PENALTY_FALLBACKS = (0.1, 0.2, 0.5, 1.0, np.inf)  # np.inf: nearest unvisited cell
_MOVES = {"N": (0, 1), "S": (0, -1), "E": (1, 0), "W": (-1, 0)}


class Step(NamedTuple):
    """One scout step: the action taken and the cell the drone is in afterwards."""

    col: int
    row: int
    action: str


def plan_route(
    kind: str,
    qtable: ScoutQTable | None,
    cols: int,
    rows: int,
    start: tuple[int, int] = (0, 0),
    steps: int = 200,
    rng: np.random.Generator | int | None = None,
    *,
    distance_penalty: float = DEFAULT_DISTANCE_PENALTY,
) -> list[Step]:
    """Plan a scout route of at most ``steps`` steps from ``start``.

    Parameters
    ----------
    kind : str
        ``greedy``, ``value-coverage`` (default route), ``lawnmower`` or ``random``.
    qtable : ScoutQTable or None
        Needed by ``greedy`` and ``value-coverage``; its grid must be ``cols x rows``.
    cols, rows : int
        Grid size.
    start : (col, row)
        The cell the scout starts in.
    steps : int
        Step budget (paper: 200).
    rng : numpy Generator, seed or None
        Randomness for ``random``.
    distance_penalty : float
        ``value-coverage`` trade-off, normalised value per step of travel.
    """
    if kind not in ROUTE_KINDS:
        raise ConfigError(f"scout.route: unknown route {kind!r}, expected one of {ROUTE_KINDS}")
    if not (isinstance(steps, (int, np.integer)) and steps >= 0):
        raise ConfigError(f"scout.steps: must be a non-negative integer, got {steps!r}")
    col, row = start
    if not (0 <= col < cols and 0 <= row < rows):
        raise ConfigError(f"scout start: cell {tuple(start)} is outside the {cols}x{rows} grid")
    if kind in ("greedy", "value-coverage"):
        if qtable is None:
            raise ConfigError(f"scout.route: {kind!r} needs a scout Q-table (policy package)")
        if (qtable.cols, qtable.rows) != (cols, rows):
            raise ConfigError(
                f"policy: the Q-table's {qtable.cols}x{qtable.rows} grid does not match the "
                f"mission grid {cols}x{rows}"
            )
    start = (int(col), int(row))
    if kind == "greedy":
        return _greedy(qtable, start, steps)
    if kind == "lawnmower":
        return _lawnmower(cols, rows, start)[:steps]
    if kind == "random":
        return _random(cols, rows, start, steps, np.random.default_rng(rng))
    return _value_coverage(qtable, start, steps, distance_penalty)


def _move(col: int, row: int, action: str, cols: int, rows: int) -> tuple[int, int]:
    """The cell after ``action``; off the grid (and INSPECT) the drone stays."""
    dc, dr = _MOVES.get(action, (0, 0))
    c, r = col + dc, row + dr
    return (c, r) if 0 <= c < cols and 0 <= r < rows else (col, row)


def _greedy(qtable: ScoutQTable, start: tuple[int, int], steps: int) -> list[Step]:
    """The paper's rollout: argmax Q from the current cell, no memory of what was seen."""
    (col, row), route = start, []
    for _ in range(steps):
        action = ACTIONS[qtable.greedy_action(qtable.state(col, row))]
        col, row = _move(col, row, action, qtable.cols, qtable.rows)
        route.append(Step(col, row, action))
    return route


def _random(
    cols: int, rows: int, start: tuple[int, int], steps: int, rng: np.random.Generator
) -> list[Step]:
    (col, row), route = start, []
    for a in rng.integers(0, len(ACTIONS), size=steps):
        col, row = _move(col, row, ACTIONS[a], cols, rows)
        route.append(Step(col, row, ACTIONS[a]))
    return route


def _walk(
    frm: tuple[int, int],
    to: tuple[int, int],
    value: np.ndarray,
    visited: np.ndarray | None = None,
) -> list[Step]:
    """Shortest N/S/E/W path, each step into the unvisited (then more valuable) cell."""
    (col, row), route = frm, []
    while (col, row) != to:
        options = []
        if to[1] != row:
            options.append("N" if to[1] > row else "S")
        if to[0] != col:
            options.append("E" if to[0] > col else "W")
        ranked = []
        for action in options:
            c, r = col + _MOVES[action][0], row + _MOVES[action][1]
            fresh = visited is not None and not visited[r, c]
            ranked.append((fresh, value[r, c], action, c, r))
        _, _, action, col, row = max(ranked, key=lambda o: o[:2])  # ties keep N/S first
        if visited is not None:
            visited[row, col] = True
        route.append(Step(col, row, action))
    return route


def _nearest_best(
    here: tuple[int, int], candidates: np.ndarray, value: np.ndarray, penalty: float
) -> tuple[int, int]:
    """The candidate cell maximising ``value - penalty * distance`` (ties: nearer, lower s)."""
    rows_idx, cols_idx = np.nonzero(candidates)
    dist = np.abs(cols_idx - here[0]) + np.abs(rows_idx - here[1])
    score = -dist.astype(float) if np.isinf(penalty) else value[rows_idx, cols_idx] - penalty * dist
    best = np.lexsort((rows_idx * value.shape[1] + cols_idx, dist, -score))[0]
    return int(cols_idx[best]), int(rows_idx[best])


def _coverage_tour(value: np.ndarray, start: tuple[int, int], penalty: float) -> list[Step]:
    visited = np.zeros(value.shape, dtype=bool)
    visited[start[1], start[0]] = True
    here, route = start, []
    while not visited.all():
        target = _nearest_best(here, ~visited, value, penalty)
        route += _walk(here, target, value, visited)
        here = target
    return route


def _lawnmower(cols: int, rows: int, start: tuple[int, int]) -> list[Step]:
    """Boustrophedon over rows from the corner nearest ``start`` (travel there first)."""
    corner_col = 0 if start[0] <= (cols - 1) / 2 else cols - 1
    corner_row = 0 if start[1] <= (rows - 1) / 2 else rows - 1
    route = _walk(start, (corner_col, corner_row), np.zeros((rows, cols)))
    col, row = corner_col, corner_row
    east = corner_col == 0
    row_step = "N" if corner_row == 0 else "S"
    for i in range(rows):
        for _ in range(cols - 1):
            col += 1 if east else -1
            route.append(Step(col, row, "E" if east else "W"))
        if i < rows - 1:
            row += 1 if row_step == "N" else -1
            route.append(Step(col, row, row_step))
            east = not east
    return route


def _cells_covered(route: list[Step], start: tuple[int, int], budget: int) -> int:
    return len({start} | {(s.col, s.row) for s in route[:budget]})


def _value_coverage(
    qtable: ScoutQTable, start: tuple[int, int], steps: int, penalty: float
) -> list[Step]:
    cols, rows = qtable.cols, qtable.rows
    value = qtable.normalised_grid

    # 1. the coverage tour: the value-first one that fits, else the most cells within budget
    candidates = [_coverage_tour(value, start, p) for p in (penalty, *_PENALTY_FALLBACKS)]
    candidates.append(_lawnmower(cols, rows, start))
    fitting = [tour for tour in candidates if len(tour) <= steps]
    if not fitting:
        best = max(candidates, key=lambda t: _cells_covered(t, start, steps))
        return best[:steps]
    tour = fitting[0]

    # 2. spare steps: INSPECT the top cells at their first visit, then more after coverage
    spare = steps - len(tour)
    flat_order = np.argsort(-qtable.value_grid.ravel(), kind="stable")
    top = [(int(s % cols), int(s // cols)) for s in flat_order[: max(1, cols * rows // 10)]]
    inspect_now = set(top[: min(spare, len(top))])
    route: list[Step] = []
    inspected: set[tuple[int, int]] = set()
    for step in [Step(*start, "")] + tour:
        if step.action:
            route.append(step)
        cell = (step.col, step.row)
        if cell in inspect_now and cell not in inspected:
            route.append(Step(*cell, "INSPECT"))
            inspected.add(cell)
    here = (route[-1].col, route[-1].row) if route else start
    remaining = np.ones((rows, cols), dtype=bool)
    for c, r in inspected:
        remaining[r, c] = False
    while len(route) < steps and remaining.any():
        target = _nearest_best(here, remaining, value, penalty)
        leg = _walk(here, target, value)
        if len(route) + len(leg) + 1 > steps:
            reachable = remaining & _within(here, steps - len(route) - 1, rows, cols)
            if not reachable.any():
                break
            target = _nearest_best(here, reachable, value, penalty)
            leg = _walk(here, target, value)
        route += leg + [Step(*target, "INSPECT")]
        remaining[target[1], target[0]] = False
        here = target
    return route


def _within(here: tuple[int, int], moves: int, rows: int, cols: int) -> np.ndarray:
    """Cells at most ``moves`` N/S/E/W steps from ``here``."""
    r, c = np.mgrid[0:rows, 0:cols]
    return np.abs(c - here[0]) + np.abs(r - here[1]) <= moves

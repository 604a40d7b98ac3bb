"""Scout routes: coverage within budget, value first, the paper's greedy loop, lawnmower."""

from __future__ import annotations

import numpy as np
import pytest

from aqr_field.errors import ConfigError
from aqr_field.policy.qtable import ACTIONS, ScoutQTable
from aqr_field.policy.routes import ROUTE_KINDS, Step, plan_route

MOVES = {"N": (0, 1), "S": (0, -1), "E": (1, 0), "W": (-1, 0), "INSPECT": (0, 0)}


def replay(route, start, cols, rows):
    """Re-fly a route by its actions alone; check every step's cell; return visit order."""
    col, row = start
    order = {start: 0}
    for t, step in enumerate(route, 1):
        dc, dr = MOVES[step.action]
        if 0 <= col + dc < cols and 0 <= row + dr < rows:
            col, row = col + dc, row + dr
        assert (step.col, step.row) == (col, row), f"step {t} claims {step[:2]}"
        order.setdefault((col, row), t)
    return order


def hot_corner_table(cols=10, rows=10):
    """Value rises towards the far (north-east) corner."""
    r, c = np.mgrid[0:rows, 0:cols]
    grid = np.exp(-((c - (cols - 1)) ** 2 + (r - (rows - 1)) ** 2) / 8.0)
    values = np.full((rows * cols, 5), -1.0)
    values[:, 4] = grid.ravel()
    return ScoutQTable(values, cols=cols, rows=rows)


@pytest.mark.parametrize("seed", range(6))
def test_value_coverage_visits_every_cell_within_200_steps(seed):
    rng = np.random.default_rng(seed)
    table = ScoutQTable(rng.normal(0, 1, (100, 5)))
    for start in [(0, 0), (9, 9), (4, 5), tuple(int(x) for x in rng.integers(0, 10, 2))]:
        route = plan_route("value-coverage", table, 10, 10, start=start, steps=200)
        assert len(route) <= 200
        order = replay(route, start, 10, 10)
        assert len(order) == 100, f"start {start}: {100 - len(order)} cells skipped"
        assert all(isinstance(s, Step) and s.action in ACTIONS for s in route)


def test_value_coverage_spends_spare_steps_on_inspects_of_top_cells():
    table = hot_corner_table()
    route = plan_route("value-coverage", table, 10, 10)
    inspects = [(s.col, s.row) for s in route if s.action == "INSPECT"]
    assert len(route) == 200 and len(inspects) > 10
    assert len(set(inspects)) == len(inspects)  # never the same spot twice
    assert (9, 9) in inspects[:10]  # the hottest cell is inspected during coverage


def test_value_coverage_reaches_the_hot_corner_before_the_lawnmower():
    table = hot_corner_table()
    top10 = [(int(s % 10), int(s // 10)) for s in np.argsort(-table.value_grid.ravel())[:10]]
    vc = replay(plan_route("value-coverage", table, 10, 10), (0, 0), 10, 10)
    lm = replay(plan_route("lawnmower", table, 10, 10), (0, 0), 10, 10)
    assert len(lm) == len(vc) == 100
    mean_vc = np.mean([vc[c] for c in top10])
    mean_lm = np.mean([lm[c] for c in top10])
    assert mean_vc < 0.5 * mean_lm, (mean_vc, mean_lm)


def test_value_coverage_with_a_flat_table_still_covers_like_a_sweep():
    route = plan_route("value-coverage", ScoutQTable(np.zeros((100, 5))), 10, 10, start=(3, 7))
    assert len(replay(route, (3, 7), 10, 10)) == 100


def test_value_coverage_with_too_small_a_budget_covers_most_it_can():
    table = ScoutQTable(np.random.default_rng(1).normal(0, 1, (100, 5)))
    route = plan_route("value-coverage", table, 10, 10, steps=60)
    assert len(route) == 60
    assert len(replay(route, (0, 0), 10, 10)) == 61  # a new cell every step


def test_greedy_reproduces_a_hand_worked_loop():
    # 2x2 grid, s = row * 2 + col: (0,0) -> E, (1,0) -> N, (1,1) -> W, (0,1) -> S: a 4-cycle
    values = np.zeros((4, 5))
    values[0, ACTIONS.index("E")] = 1
    values[1, ACTIONS.index("N")] = 1
    values[3, ACTIONS.index("W")] = 1
    values[2, ACTIONS.index("S")] = 1
    route = plan_route("greedy", ScoutQTable(values, cols=2, rows=2), 2, 2, steps=9)
    assert route == [
        Step(1, 0, "E"), Step(1, 1, "N"), Step(0, 1, "W"), Step(0, 0, "S"),
        Step(1, 0, "E"), Step(1, 1, "N"), Step(0, 1, "W"), Step(0, 0, "S"),
        Step(1, 0, "E"),
    ]  # fmt: skip


def test_greedy_off_grid_and_inspect_keep_the_drone_in_place():
    values = np.zeros((4, 5))
    values[:, ACTIONS.index("W")] = 1  # always west: off the grid from col 0
    values[3, ACTIONS.index("INSPECT")] = 2
    table = ScoutQTable(values, cols=2, rows=2)
    assert plan_route("greedy", table, 2, 2, start=(1, 0), steps=3) == [
        Step(0, 0, "W"), Step(0, 0, "W"), Step(0, 0, "W"),
    ]  # fmt: skip
    assert plan_route("greedy", table, 2, 2, start=(1, 1), steps=2) == [
        Step(1, 1, "INSPECT"), Step(1, 1, "INSPECT"),
    ]  # fmt: skip


@pytest.mark.parametrize(("cols", "rows"), [(10, 10), (7, 4), (1, 5), (5, 1)])
def test_lawnmower_covers_all_cells_in_cols_rows_minus_one_moves(cols, rows):
    route = plan_route("lawnmower", None, cols, rows, steps=500)
    assert len(route) == cols * rows - 1
    order = replay(route, (0, 0), cols, rows)
    assert len(order) == cols * rows  # each move enters a new cell
    assert [s.action for s in route[: cols - 1]] == ["E"] * (cols - 1)


def test_lawnmower_from_a_far_corner_and_the_middle():
    assert len(replay(plan_route("lawnmower", None, 10, 10, start=(9, 9)), (9, 9), 10, 10)) == 100
    route = plan_route("lawnmower", None, 10, 10, start=(4, 6))
    assert len(route) == 99 + 4 + 3  # to the nearest corner (0, 9), then the sweep
    assert len(replay(route, (4, 6), 10, 10)) == 100


def test_random_route_is_reproducible_and_uses_every_action():
    a = plan_route("random", None, 10, 10, steps=200, rng=3)
    b = plan_route("random", None, 10, 10, steps=200, rng=np.random.default_rng(3))
    assert a == b and len(a) == 200
    assert {s.action for s in a} == set(ACTIONS)
    replay(a, (0, 0), 10, 10)


@pytest.mark.parametrize(
    ("kind", "table", "kwargs", "message"),
    [
        ("spiral", None, {}, "unknown route 'spiral'"),
        ("greedy", None, {}, "needs a scout Q-table"),
        ("value-coverage", ScoutQTable(np.zeros((64, 5)), 8, 8), {}, "does not match"),
        ("lawnmower", None, {"start": (10, 0)}, "outside the 10x10 grid"),
        ("lawnmower", None, {"steps": -1}, "scout.steps"),
    ],
)
def test_bad_route_requests_are_config_errors(kind, table, kwargs, message):
    with pytest.raises(ConfigError, match=message):
        plan_route(kind, table, 10, 10, **kwargs)


def test_route_kinds_are_the_documented_four():
    assert ROUTE_KINDS == ("greedy", "value-coverage", "lawnmower", "random")

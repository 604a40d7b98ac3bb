"""Scout routes flown through the same environment: detection-versus-step curves.

The learned table flown ``greedy`` (the paper, literal) and ``value-coverage`` (our
default), beside the ``lawnmower`` and ``random`` baselines, all via
``aqr_field.policy.routes.plan_route`` and scored by ``ScoutEnv`` on the same held-out
plantations. A route shorter than the budget simply stops: its curve stays flat.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from aqr_field.policy.qtable import ScoutQTable
from aqr_field.policy.routes import ROUTE_KINDS, plan_route
from aqr_field.training.capture_env import CAPTURE
from aqr_field.training.scout_env import ACTIONS, ScoutEnv
from sim_backend.plantation import Plantation

__all__ = ["detection_curve", "route_curves", "curve_auc", "capture_spiral"]


def detection_curve(
    env: ScoutEnv, plantation: Plantation, actions: Sequence[int], steps: int
) -> np.ndarray:
    """Fraction of positives found after 0..steps steps, ``(steps + 1,)``."""
    _, info = env.reset(options={"plantation": plantation})
    curve = np.empty(steps + 1)
    curve[0] = info["detection_rate"]
    for t in range(1, steps + 1):
        if t <= len(actions):
            _, _, _, _, info = env.step(actions[t - 1])
        curve[t] = info["detection_rate"]
    return curve


def curve_auc(curves: np.ndarray) -> np.ndarray:
    """Normalised area under detection-vs-step curves: mean over steps 1..T, in [0, 1]."""
    return np.asarray(curves)[..., 1:].mean(axis=-1)


def route_curves(
    qtable: ScoutQTable | None,
    plantations: Sequence[Plantation],
    kinds: Sequence[str] = ROUTE_KINDS,
    steps: int = 200,
    start: tuple[int, int] = (0, 0),
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Per route kind, ``(n_plantations, steps + 1)`` detection curves."""
    cols = qtable.cols if qtable is not None else 10
    rows = qtable.rows if qtable is not None else 10
    env = ScoutEnv(cols=cols, rows=rows, max_steps=steps, start=start)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = {}
    for kind in kinds:
        curves = []
        fixed = None
        if kind != "random":
            fixed = [ACTIONS.index(s.action) for s in
                     plan_route(kind, qtable, cols, rows, start=start, steps=steps)]
        for p in plantations:
            actions = fixed
            if actions is None:
                route = plan_route(kind, None, cols, rows, start=start, steps=steps, rng=rng)
                actions = [ACTIONS.index(s.action) for s in route]
            curves.append(detection_curve(env, p, actions, steps))
        out[kind] = np.array(curves)
    return out


def capture_spiral(grid: int = 5) -> list[int]:
    """CAPTURE, move, CAPTURE, ... along a square spiral out from the centre subcell.

    The blind reference for the capture drone: every subcell photographed once
    (25 captures + 24 moves = 49 steps on the 5x5 grid). Actions N=0, S=1, E=2, W=3.
    """
    out = [CAPTURE]
    direction, length = 0, 1
    order = (2, 0, 3, 1)  # E, N, W, S
    moves = 0
    while moves < grid * grid - 1:
        for _ in range(2):
            for _ in range(length):
                if moves == grid * grid - 1:
                    break
                out += [order[direction % 4], CAPTURE]
                moves += 1
            direction += 1
        length += 1
    return out

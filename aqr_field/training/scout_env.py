"""The scout's environment: a 10x10 grid over a fresh plantation, the paper's rewards.

``ScoutEnv`` is the gymnasium ``Env`` (registered as ``aqr_field/Scout-v0``);
``VecScoutEnv`` steps many plantations at once in numpy, all episodes in lock step.
Both precompute, per plantation, which positives each cell's sensor sees while moving
and on INSPECT, so a step is a boolean row lookup.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from sim_backend.plantation import Plantation, generate_plantation
from sim_backend.sensor import INSPECT_RADIUS_M, MOVING_RADIUS_M, coverage_matrix

__all__ = ["ACTIONS", "MOVES", "ScoutEnv", "VecScoutEnv", "cell_centres", "ScoutRewards"]

ACTIONS = ("N", "S", "E", "W", "INSPECT")
INSPECT = 4
# (d_col, d_row) per action; N increases row, E increases col (SPEC)
MOVES = np.array([[0, 1], [0, -1], [1, 0], [-1, 0], [0, 0]], dtype=np.int64)

PlantationFactory = Callable[[np.random.Generator], Plantation]


class ScoutRewards:
    """The paper's scout rewards (SPEC): +1 per new positive, -0.1 idle step, -1 off-grid."""

    def __init__(self, detect: float = 1.0, step: float = -0.1, offgrid: float = -1.0):
        self.detect, self.step, self.offgrid = float(detect), float(step), float(offgrid)


def cell_centres(width_m: float, length_m: float, cols: int, rows: int) -> np.ndarray:
    """(rows*cols, 2) field-frame centres (u, v) in metres, indexed ``s = row * cols + col``."""
    row, col = np.divmod(np.arange(rows * cols), cols)
    return np.column_stack([(col + 0.5) * width_m / cols, (row + 0.5) * length_m / rows])


def _coverage(
    plantation: Plantation, cols: int, rows: int, moving_r: float, inspect_r: float
) -> np.ndarray:
    """(2, cells, n_positive) bool: positives seen from each cell, moving / on INSPECT."""
    xy = cell_centres(plantation.width_m, plantation.length_m, cols, rows)
    return np.stack(
        [coverage_matrix(plantation, xy, moving_r), coverage_matrix(plantation, xy, inspect_r)]
    )


class _ScoutTask:
    """What the single and the vectorised scout env share: grid, budget, sensor, rewards."""

    def _configure(
        self,
        plantation_factory: PlantationFactory | None,
        cols: int,
        rows: int,
        max_steps: int,
        start: tuple[int, int],
        moving_radius_m: float,
        inspect_radius_m: float,
        rewards: ScoutRewards | None,
    ) -> None:
        self.plantation_factory = plantation_factory or generate_plantation
        self.cols, self.rows, self.max_steps = int(cols), int(rows), int(max_steps)
        if not (0 <= start[0] < cols and 0 <= start[1] < rows):
            raise ValueError(f"start cell {start} is outside the {cols}x{rows} grid")
        self.start = (int(start[0]), int(start[1]))
        self.moving_radius_m, self.inspect_radius_m = moving_radius_m, inspect_radius_m
        self.rewards = rewards or ScoutRewards()
        self._cell_space = spaces.Discrete(self.cols * self.rows)
        self._action_space = spaces.Discrete(len(ACTIONS))

    def _coverage_of(self, plantation: Plantation) -> np.ndarray:
        return _coverage(
            plantation, self.cols, self.rows, self.moving_radius_m, self.inspect_radius_m
        )


class ScoutEnv(_ScoutTask, gym.Env[np.int64, np.int64]):
    """Scout drone over a coffee plantation, looking for diseased and dead plants.

    ## Description
    The drone flies at 15 m over a ``cols x rows`` grid laid on the plantation (the
    paper's 10 x 10). Its sensor counts positives (diseased or dead plants) within a
    horizontal radius of the cell centre: 8 m after a move, 14 m on INSPECT. Each
    positive counts once per episode. ``reset`` draws a fresh plantation (or takes
    ``options={"plantation": p}``) and places the drone at the start cell, which it
    already senses.

    ## Action Space
    ``Discrete(5)``: 0 N (row + 1), 1 S (row - 1), 2 E (col + 1), 3 W (col - 1), 4 INSPECT.

    ## Observation Space
    ``Discrete(cols * rows)``: the cell index ``s = row * cols + col``.

    ## Rewards
    +1 per newly detected positive; -0.1 for a step that detects none; -1 for a move
    off the grid (the drone stays where it is).

    ## Episode End
    Never terminates; truncated after ``max_steps`` (200) steps.
    ``info`` holds ``detected``, ``n_positive`` and ``detection_rate``.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        plantation_factory: PlantationFactory | None = None,
        cols: int = 10,
        rows: int = 10,
        max_steps: int = 200,
        start: tuple[int, int] = (0, 0),
        moving_radius_m: float = MOVING_RADIUS_M,
        inspect_radius_m: float = INSPECT_RADIUS_M,
        rewards: ScoutRewards | None = None,
    ):
        self._configure(plantation_factory, cols, rows, max_steps, start, moving_radius_m,
                        inspect_radius_m, rewards)
        self.observation_space, self.action_space = self._cell_space, self._action_space
        self.plantation: Plantation | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        plantation = (options or {}).get("plantation")
        self.plantation = plantation or self.plantation_factory(self.np_random)
        self._cover = self._coverage_of(self.plantation)
        self.n_positive = self._cover.shape[2]
        self.col, self.row = self.start
        self.steps = 0
        self.detected = self._cover[0, self._state()].copy()
        self.n_detected = int(self.detected.sum())
        return np.int64(self._state()), self._info()

    def _state(self) -> int:
        return self.row * self.cols + self.col

    def _info(self) -> dict:
        rate = self.n_detected / self.n_positive if self.n_positive else 1.0
        return {"detected": self.n_detected, "n_positive": self.n_positive, "detection_rate": rate}

    def step(self, action):
        a = int(action)
        if not 0 <= a < len(ACTIONS):
            raise ValueError(f"action {action!r} is not in Discrete(5)")
        self.steps += 1
        r = self.rewards
        col, row = self.col + int(MOVES[a, 0]), self.row + int(MOVES[a, 1])
        if not (0 <= col < self.cols and 0 <= row < self.rows):
            reward = r.offgrid
        else:
            self.col, self.row = col, row
            seen = self._cover[int(a == INSPECT), self._state()]
            new = seen & ~self.detected
            n_new = int(np.count_nonzero(new))
            if n_new:
                self.detected |= new
                self.n_detected += n_new
                reward = r.detect * n_new
            else:
                reward = r.step
        truncated = self.steps >= self.max_steps
        return np.int64(self._state()), float(reward), False, truncated, self._info()


class VecScoutEnv(_ScoutTask, VectorEnv):
    """``num_envs`` scout episodes over different plantations, stepped as numpy arrays.

    Same dynamics and rewards as :class:`ScoutEnv`. All episodes last ``max_steps`` and
    end together, so autoreset is disabled: call ``reset`` after the truncation.
    ``reset(options={"plantations": [...]})`` evaluates fixed plantations.
    """

    metadata = {"autoreset_mode": AutoresetMode.DISABLED}

    def __init__(
        self,
        num_envs: int,
        plantation_factory: PlantationFactory | None = None,
        cols: int = 10,
        rows: int = 10,
        max_steps: int = 200,
        start: tuple[int, int] = (0, 0),
        moving_radius_m: float = MOVING_RADIUS_M,
        inspect_radius_m: float = INSPECT_RADIUS_M,
        rewards: ScoutRewards | None = None,
    ):
        self.num_envs = int(num_envs)
        self._configure(plantation_factory, cols, rows, max_steps, start, moving_radius_m,
                        inspect_radius_m, rewards)
        self.single_observation_space = self._cell_space
        self.single_action_space = self._action_space
        self.observation_space = spaces.MultiDiscrete(np.full(self.num_envs, cols * rows))
        self.action_space = spaces.MultiDiscrete(np.full(self.num_envs, len(ACTIONS)))
        self._idx = np.arange(self.num_envs)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        plantations = (options or {}).get("plantations")
        if plantations is None:
            plantations = [self.plantation_factory(self.np_random) for _ in range(self.num_envs)]
        if len(plantations) != self.num_envs:
            raise ValueError(f"need {self.num_envs} plantations, got {len(plantations)}")
        self.plantations = list(plantations)
        covers = [self._coverage_of(p) for p in plantations]
        self.n_positive = np.array([c.shape[2] for c in covers])
        width = max(1, int(self.n_positive.max()))
        # (envs, 2, cells, max_positive), padded with False
        self._cover = np.zeros((self.num_envs, 2, self.cols * self.rows, width), dtype=bool)
        for i, c in enumerate(covers):
            self._cover[i, :, :, : c.shape[2]] = c
        self.col = np.full(self.num_envs, self.start[0], dtype=np.int64)
        self.row = np.full(self.num_envs, self.start[1], dtype=np.int64)
        self.steps = 0
        self.detected = self._cover[self._idx, 0, self._state()].copy()
        return self._state(), self._info()

    def _state(self) -> np.ndarray:
        return self.row * self.cols + self.col

    def _info(self) -> dict:
        found = self.detected.sum(axis=1)
        rate = np.where(self.n_positive > 0, found / np.maximum(self.n_positive, 1), 1.0)
        return {"detected": found, "n_positive": self.n_positive, "detection_rate": rate}

    def step(self, actions):
        a = np.asarray(actions, dtype=np.int64)
        if a.shape != (self.num_envs,) or a.min() < 0 or a.max() >= len(ACTIONS):
            raise ValueError(f"actions must be {self.num_envs} integers in [0, 5)")
        if self.steps >= self.max_steps:
            raise RuntimeError("episodes are over (truncated); call reset()")
        self.steps += 1
        col, row = self.col + MOVES[a, 0], self.row + MOVES[a, 1]
        inside = (col >= 0) & (col < self.cols) & (row >= 0) & (row < self.rows)
        self.col = np.where(inside, col, self.col)
        self.row = np.where(inside, row, self.row)
        seen = self._cover[self._idx, (a == INSPECT).astype(np.int64), self._state()]
        new = seen & ~self.detected & inside[:, None]
        n_new = new.sum(axis=1)
        self.detected |= new
        r = self.rewards
        reward = np.where(~inside, r.offgrid, np.where(n_new > 0, r.detect * n_new, r.step))
        done = np.full(self.num_envs, self.steps >= self.max_steps)
        return self._state(), reward, np.zeros(self.num_envs, bool), done, self._info()

"""The capture drone's environment: frame diseased plants well inside the coordinator's region.

The region is the bounding box of the scout table's top-K cells (``ScoutQTable.
top_k_region``); a 5x5 subgrid is laid over it and the drone flies at 4 m between subcell
centres. CAPTURE renders the camera's boxes (``aqr_field.field.camera.project_plants``) and
scores the frame by Eq. 4 (``aqr_field.field.aqr``); a positive plant framed for the first time
triggers the 12-frame orbital inspection (``aqr_field.planning.plan_orbit``), whose frames
add to the dataset yield.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from aqr_field.field.aqr import frame_aqr
from aqr_field.field.camera import Box, Camera, project_plants
from aqr_field.planning.orbit import plan_orbit
from aqr_field.policy.capture_state import (
    capture_state_at,
    capture_state_of,
    state_dim,
    subcell_counts,
)
from aqr_field.policy.qtable import ScoutQTable
from aqr_field.vehicles.base import CameraPoseStamp
from sim_backend.plantation import Plantation, generate_plantation

__all__ = ["ACTIONS", "CAPTURE", "CaptureEnv", "CaptureSettings"]

ACTIONS = ("N", "S", "E", "W", "CAPTURE")
CAPTURE = 4
_MOVES = ((0, 1), (0, -1), (1, 0), (-1, 0))
_CANOPY_MARGIN_M = 1.5  # plants whose centre is this far outside the ground footprint


@dataclass(frozen=True)
class CaptureSettings:
    """Capture task parameters (``TrainConfig`` supplies them in training)."""

    grid: int = 5
    steps: int = 50
    altitude_m: float = 4.0
    pitch_deg: float = -90.0
    top_k: int = 5
    state: str = "paper"  # capture state kind (policy.capture_state.STATE_KINDS)
    aqr: bool = True
    repeat_reward: bool = False
    reward_move: float = -0.05
    reward_offgrid: float = -1.0
    reward_miss: float = -0.1
    orbit: bool = True
    orbit_render: bool = False
    orbit_radius_m: float = 1.2
    orbit_azimuths: int = 6
    orbit_passes_m: tuple[float, ...] = (0.5, 2.0)
    min_clearance_m: float = 0.5
    camera: Camera = field(default_factory=Camera)


def _ground_reach_m(altitude_m: float, pitch_deg: float, camera: Camera) -> float:
    """Horizontal distance beyond which no plant can appear in the frame (metres)."""
    half_diag = np.degrees(
        np.arctan(np.hypot(camera.width_px / 2, camera.height_px / 2) / camera.focal_px)
    )
    off_vertical = min(89.0, 90.0 - abs(pitch_deg) + half_diag)
    return float(altitude_m * np.tan(np.radians(off_vertical)) + _CANOPY_MARGIN_M)


class CaptureEnv(gym.Env[np.ndarray, np.int64]):
    """Capture drone over the scout's most promising region, photographing positives.

    ## Description
    ``reset(options={"plantation": p, "qtable": table, "detected": uv})`` takes the
    scout's Q-table (a fresh plantation and an all-zero table when not given) and the
    field-frame positions of the positives the scout detected (``seen`` state only).
    The region is the bounding box of the table's top-K cells; the drone starts at the
    centre of a ``grid x grid`` subgrid over it, 4 m up, camera pitched ``pitch_deg``
    (-90: nadir), yaw north.
    ``epsilon`` (an attribute the trainer sets) is the last state feature.

    ## Action Space
    ``Discrete(5)``: 0 N, 1 S, 2 E, 3 W (one subcell), 4 CAPTURE.

    ## Observation Space
    ``Box(0, 1, (D,), float32)``: Eq. 2 (D = 10), built by
    ``policy.capture_state.capture_state_at``; ``state="seen"`` appends the framed flags
    and detected positives per subcell (D = 10 + 2 x 25, ``policy.capture_state.seen_state``).

    ## Rewards
    CAPTURE: Eq. 4 AQR of the best-framed positive not captured before this episode
    (``aqr=False``: a plain +1), or ``reward_miss`` when none is in frame.
    ``repeat_reward=True`` pays every positive frame again, the paper's literal reading,
    which rewards photographing the same plant over and over. A move costs
    ``reward_move``; a move off the subgrid ``reward_offgrid`` (the drone stays).

    ## Episode End
    Never terminates; truncated after ``steps`` (50) steps. ``info`` holds the frame
    AQR of each capture (0 when no positive is in frame), frames written, dataset yield
    (frames with a positive box), orbits flown and their frames, and the distinct
    positive plants framed (``positives_framed``).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        settings: CaptureSettings | None = None,
        plantation_factory: Callable[[np.random.Generator], Plantation] | None = None,
    ):
        self.settings = s = settings or CaptureSettings()
        self.plantation_factory = plantation_factory or generate_plantation
        dim = state_dim(s.state, s.grid, s.grid)
        self.observation_space = spaces.Box(0.0, 1.0, (dim,), np.float32)
        self.action_space = spaces.Discrete(len(ACTIONS))
        self.epsilon = 0.0
        self._reach_m = _ground_reach_m(s.altitude_m, s.pitch_deg, s.camera)

    # -- episode -------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        self.plantation = options.get("plantation") or self.plantation_factory(self.np_random)
        self.qtable = options.get("qtable") or ScoutQTable(np.zeros((100, 5)))
        p, q, g = self.plantation, self.qtable, self.settings.grid
        self.region = q.top_k_region(self.settings.top_k)
        u0, u1 = self.region.u0 * p.width_m, self.region.u1 * p.width_m
        v0, v1 = self.region.v0 * p.length_m, self.region.v1 * p.length_m
        self._u = u0 + (np.arange(g) + 0.5) * (u1 - u0) / g
        self._v = v0 + (np.arange(g) + 0.5) * (v1 - v0) / g
        self._scout_col = np.minimum((self._u / p.width_m * q.cols).astype(int), q.cols - 1)
        self._scout_row = np.minimum((self._v / p.length_m * q.rows).astype(int), q.rows - 1)
        detected = np.asarray(options.get("detected", np.zeros((0, 2))), float).reshape(-1, 2)
        self._positives = subcell_counts(detected[:, 0], detected[:, 1], (u0, u1), (v0, v1),
                                         g, g)
        self.sub_col = self.sub_row = g // 2
        self.steps = 0
        self.captured: set[int] = set()
        self._frames: dict[tuple[int, int], tuple[list[Box], np.ndarray]] = {}
        self.info = {
            "capture_aqr": [],
            "frames": 0,
            "dataset_yield": 0,
            "orbits": 0,
            "orbit_frames": 0,
            "orbit_aqr": [],
        }
        return self._obs(), self._info()

    def _obs(self) -> np.ndarray:
        s, q = self.settings, self.qtable
        col, row = int(self._scout_col[self.sub_col]), int(self._scout_row[self.sub_row])
        paper = capture_state_at(
            self.sub_col, self.sub_row, col, row, q.neighbour_max_q(col, row), self.steps,
            sub_cols=s.grid, sub_rows=s.grid, cols=q.cols, rows=q.rows, max_steps=s.steps,
            eps=self.epsilon,
        )
        return capture_state_of(s.state, paper, self._frames, self._positives)

    def _info(self) -> dict:
        return {**self.info, "positives_framed": len(self.captured)}

    def step(self, action):
        a = int(action)
        if not 0 <= a < len(ACTIONS):
            raise ValueError(f"action {action!r} is not in Discrete(5)")
        s = self.settings
        self.steps += 1
        if a == CAPTURE:
            reward = self._capture()
        else:
            col, row = self.sub_col + _MOVES[a][0], self.sub_row + _MOVES[a][1]
            if 0 <= col < s.grid and 0 <= row < s.grid:
                self.sub_col, self.sub_row = col, row
                reward = s.reward_move
            else:
                reward = s.reward_offgrid
        return self._obs(), float(reward), False, self.steps >= s.steps, self._info()

    # -- camera --------------------------------------------------------------------------

    def position_m(self) -> tuple[float, float]:
        """Field-frame (u, v) of the drone, metres."""
        return float(self._u[self.sub_col]), float(self._v[self.sub_row])

    def _frame(self, east: float, north: float, up: float, yaw: float, pitch: float,
               reach_m: float) -> tuple[list[Box], np.ndarray]:
        """Boxes seen from a pose; plant ids mapped back to the plantation's indices."""
        near = self.plantation.query_radius(east, north, reach_m)
        pose = CameraPoseStamp(east, north, up, yaw, pitch)
        boxes = project_plants(self.settings.camera, pose, self.plantation.subset(near))
        return boxes, near

    def _capture(self) -> float:
        s = self.settings
        key = (self.sub_col, self.sub_row)
        if key not in self._frames:  # same pose, same plants: the same frame
            u, v = self.position_m()
            self._frames[key] = self._frame(u, v, s.altitude_m, 0.0, s.pitch_deg, self._reach_m)
        boxes, near = self._frames[key]
        self.info["frames"] += 1
        self.info["capture_aqr"].append(frame_aqr(boxes))
        positives = [b for b in boxes if b.positive]
        if positives:
            self.info["dataset_yield"] += 1
        new = [b for b in positives if int(near[b.plant_id]) not in self.captured]
        for b in new:
            plant = int(near[b.plant_id])
            self.captured.add(plant)
            if s.orbit:
                self._orbit(plant)
        paid = positives if s.repeat_reward else new
        if not paid:
            return s.reward_miss
        return frame_aqr(paid) if s.aqr else 1.0

    def _orbit(self, plant: int) -> None:
        """Plan the 12-frame orbit around ``plant``; render its frames if ``orbit_render``.

        Unrendered, each planned waypoint counts as one frame holding the positive: the
        camera aims at the plant's centroid from 1.2 m, so its box is always in frame
        (``tests/test_capture.py`` renders orbits to check this).
        """

        s, p = self.settings, self.plantation
        centre = (float(p.x_m[plant]), float(p.y_m[plant]))
        nbr = p.query_radius(*centre, s.orbit_radius_m + 3.0)
        nbr = nbr[nbr != plant]
        plan = plan_orbit(
            (centre[0], centre[1], 0.0), float(p.height_m[plant]), p.subset(nbr),
            radius_m=s.orbit_radius_m, n_azimuths=s.orbit_azimuths,
            pass_alts_m=s.orbit_passes_m, min_clearance_m=s.min_clearance_m,
        )
        self.info["orbits"] += 1
        if not s.orbit_render:
            n = len(plan.waypoints)
            self.info["frames"] += n
            self.info["orbit_frames"] += n
            self.info["dataset_yield"] += n
            return
        for wp in plan.waypoints:
            boxes, _ = self._frame(wp.east, wp.north, wp.up, wp.yaw_deg, wp.pitch_deg, 6.0)
            self.info["frames"] += 1
            self.info["orbit_frames"] += 1
            self.info["orbit_aqr"].append(frame_aqr(boxes))
            if any(b.positive for b in boxes):
                self.info["dataset_yield"] += 1

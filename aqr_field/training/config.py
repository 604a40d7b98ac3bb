"""Every training hyperparameter in one typed config, each field documented (CleanRL's Args).

Defaults are the paper's (SPEC) values; ``docs/training.md`` lists where a default is
our choice because the paper is silent. ``load_config(path)`` reads YAML or JSON and
refuses unknown keys and ill-typed values with one line naming the field.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from aqr_field.bounded_read import FileRefused, read_bounded
from aqr_field.errors import ConfigError
from aqr_field.yaml_depth import load_yaml

__all__ = [
    "TrainConfig",
    "load_config",
    "mission_overrides",
    "ABLATIONS",
    "PAPER_LITERAL",
    "SPIRAL_BASELINE",
]

MAX_CONFIG_BYTES = 1 << 20  # a config is a few hundred bytes


class TrainConfig(BaseModel):
    """Hyperparameters of one training run (scout Q-table + capture DQN + ICM + AQR)."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True, frozen=True)

    # --- run ---------------------------------------------------------------------------
    seed: int = 0
    """Master seed: plantations, exploration, network init and replay sampling."""
    episodes: int = Field(3030, ge=1)
    """Training episodes; each is one scout and one capture episode on a fresh plantation."""
    torch_threads: int = Field(1, ge=1)
    """torch intra-op threads (1: the 2-minute target is for one core)."""
    checkpoint_every: int = Field(500, ge=1)
    """Write a checkpoint (Q-table JSON + capture weights) every this many episodes."""

    # --- field and plantation ----------------------------------------------------------
    field_rows: int = Field(30, ge=1)
    """Plant rows when the field size is not given (the paper's 30)."""
    plants_per_row: int = Field(50, ge=1)
    """Plants per row when the field size is not given (the paper's 50)."""
    field_width_m: float | None = Field(None, gt=0)
    """Field extent across the rows, metres (set from --mission); rows = floor(width / 3.5)."""
    field_length_m: float | None = Field(None, gt=0)
    """Field extent along the rows, metres (set from --mission); plants = floor(length / 1.5)."""
    contagion_p: float = Field(0.25, ge=0, le=1)
    """Probability that an initially diseased plant infects each adjacent plant (p_a)."""
    foci: list[tuple[float, float, float]] = []
    """Recurring disease foci (u_m, v_m, radius_m), field frame; empty = Table I everywhere."""
    focus_factor: float = Field(4.0, gt=0)
    """Diseased/dead probability multiplier at a focus centre."""
    background_factor: float = Field(0.25, ge=0)
    """Diseased/dead probability multiplier far from every focus."""
    plant_map: str | None = None
    """GeoJSON plant map (Point features with a status); needs --mission for the origin."""

    # --- scout (tabular Q-learning) ----------------------------------------------------
    grid_cols: int = Field(10, ge=2)
    """Scout grid columns (across the rows)."""
    grid_rows: int = Field(10, ge=2)
    """Scout grid rows (along the rows)."""
    scout_steps: int = Field(200, ge=1)
    """Scout episode length; the cap is a truncation, not a termination."""
    start_col: int = Field(0, ge=0)
    """Scout start cell column (the take-off corner)."""
    start_row: int = Field(0, ge=0)
    """Scout start cell row."""
    sensor_radius_m: float = Field(8.0, gt=0)
    """Horizontal detection radius while moving, metres."""
    inspect_radius_m: float = Field(14.0, gt=0)
    """Horizontal detection radius on INSPECT, metres."""
    reward_detect: float = 1.0
    """Scout reward per newly detected positive."""
    reward_step: float = -0.1
    """Scout reward for a step that detects nothing."""
    reward_offgrid: float = -1.0
    """Scout reward for a move off the grid (the drone stays)."""
    alpha: float = Field(0.1, gt=0, le=1)
    """Q-learning step size (Eq. 1)."""
    gamma: float = Field(0.9, ge=0, lt=1)
    """Scout discount factor (Eq. 1)."""
    replay_capacity: int = Field(2000, ge=1)
    """Scout replay buffer capacity (transitions)."""
    replay_batch: int = Field(32, ge=0)
    """Transitions replayed through Eq. 1 at each episode end."""
    epsilon_start: float = Field(1.0, ge=0, le=1)
    """Scout exploration rate at episode 1."""
    epsilon_decay: float = Field(0.995, gt=0, le=1)
    """Factor applied to the scout epsilon when the gate opens."""
    epsilon_ema_episodes: int = Field(100, ge=1)
    """Span N of the episode-reward EMA (weight 2 / (N + 1))."""
    epsilon_patience: int = Field(15, ge=1)
    """Stagnant episodes (EMA not improving) after which epsilon decays anyway."""
    epsilon_min: float = Field(0.0, ge=0, le=1)
    """Floor of the scout epsilon (the paper has none)."""

    # --- capture (DQN) -----------------------------------------------------------------
    capture_dqn: bool = True
    """Train the capture DQN; false = the capture drone flies ``capture_baseline``."""
    capture_baseline: Literal["random", "spiral"] = "random"
    """Untrained capture policy: uniform random actions (ablation 'scout only'), or a
    scripted spiral from the centre that photographs each of the 25 subcells once."""
    icm: bool = True
    """Add the ICM forward-model curiosity bonus to the capture reward."""
    aqr: bool = True
    """Capture reward = Eq. 4 AQR of the newly framed positive; false = a plain +1 per positive."""
    capture_repeat_reward: bool = False
    """Pay Eq. 4 for every positive frame, also of plants already photographed (the paper's
    literal reading; it rewards re-photographing one plant). Default: once per plant."""
    capture_state: Literal["paper", "seen"] = "paper"
    """Capture DQN input: the paper's 10-d Eq. 2, or ``seen`` (SPEC): Eq. 2 plus, per
    subcell, whether it was already framed and the scout's detected positives in it."""
    double_dqn: bool = True
    """Double DQN targets (online argmax, target evaluation); false = Eq. 3 as printed."""
    top_k: int = Field(5, ge=1)
    """Coordinator: cells by max_a Q whose bounding box is the capture region."""
    capture_grid: int = Field(5, ge=2)
    """Capture subgrid cells per side over the region."""
    capture_steps: int = Field(50, ge=1)
    """Capture episode length (truncation)."""
    capture_altitude_m: float = Field(4.0, gt=0)
    """Capture drone altitude above ground, metres."""
    capture_pitch_deg: float = Field(-90.0, ge=-90, le=0)
    """Capture gimbal pitch, degrees (-90 nadir: the frame centre is the point below)."""
    capture_reward_move: float = -0.05
    """Capture reward for a move inside the subgrid."""
    capture_reward_offgrid: float = -1.0
    """Capture reward for a move off the subgrid (the drone stays)."""
    capture_reward_miss: float = -0.1
    """Capture reward for a CAPTURE framing no positive not yet captured."""
    dqn_gamma: float = Field(0.9, ge=0, lt=1)
    """Capture discount factor (Eq. 3)."""
    dqn_lr: float = Field(1e-3, gt=0)
    """Adam learning rate of the capture Q-network."""
    dqn_batch: int = Field(64, ge=1)
    """DQN minibatch size."""
    dqn_buffer: int = Field(20000, ge=1)
    """DQN replay capacity (transitions)."""
    dqn_learning_starts: int = Field(500, ge=0)
    """Transitions collected before the first gradient step."""
    dqn_updates: int = Field(8, ge=1)
    """Gradient steps per capture episode, taken at its end (8 x 64 samples per 50 steps)."""
    dqn_update: Literal["episode", "transition"] = "episode"
    """When the capture DQN learns: ``dqn_updates`` steps at each episode end, or one step
    after every transition (the paper's online loop; acting uses the updated network)."""
    target_sync_episodes: int = Field(10, ge=1)
    """Copy the online network into the target network every this many episodes."""
    capture_eps_start: float = Field(1.0, ge=0, le=1)
    """Capture exploration rate at episode 1."""
    capture_eps_end: float = Field(0.05, ge=0, le=1)
    """Capture exploration rate after the linear decay (also the deployment epsilon)."""
    capture_eps_fraction: float = Field(0.3, gt=0, le=1)
    """Fraction of the episodes over which the capture epsilon decays linearly."""
    icm_beta: float = Field(0.1, ge=0)
    """Weight of the intrinsic reward: r = r_ex + beta * r_in."""
    icm_lr: float = Field(1e-3, gt=0)
    """Adam learning rate of the ICM forward model (updated online, every transition)."""

    # --- orbital inspection ------------------------------------------------------------
    orbit: bool = True
    """A positive in a capture frame triggers the 12-frame orbit, once per plant."""
    orbit_radius_m: float = Field(1.2, gt=0)
    """Orbit radius around the plant centroid, metres."""
    orbit_azimuths: int = Field(6, ge=1)
    """Orbit waypoints per pass."""
    orbit_passes_m: tuple[float, ...] = (0.5, 2.0)
    """Orbit pass altitudes above ground, metres."""
    min_clearance_m: float = Field(0.5, ge=0)
    """Orbit waypoints closer than this to a neighbouring canopy are moved or dropped."""

    @model_validator(mode="after")
    def _check(self) -> TrainConfig:
        if self.start_col >= self.grid_cols or self.start_row >= self.grid_rows:
            raise ValueError(
                f"start cell ({self.start_col}, {self.start_row}) is outside the "
                f"{self.grid_cols}x{self.grid_rows} grid"
            )
        if self.top_k > self.grid_cols * self.grid_rows:
            n = self.grid_cols * self.grid_rows
            raise ValueError(f"top_k {self.top_k} exceeds the {n} cells")
        if self.capture_eps_end > self.capture_eps_start:
            raise ValueError("capture_eps_end must not exceed capture_eps_start")
        return self

    def with_overrides(self, **changes) -> TrainConfig:
        """A validated copy with some fields changed (ConfigError on a bad value)."""
        return _validated({**self.model_dump(), **changes}, "config")


# the deferred study: what each ablation arm switches on
ABLATIONS = {
    "scout-only": {"capture_dqn": False, "icm": False, "aqr": False},
    "+DQN": {"capture_dqn": True, "icm": False, "aqr": False},
    "+ICM": {"capture_dqn": True, "icm": True, "aqr": False},
    "+AQR": {"capture_dqn": True, "icm": True, "aqr": True},
}
# the paper read literally where our defaults differ (docs/training.md, deviations 6, 11):
# Eq. 4 is the whole capture reward, paid for every positive frame, learning online
PAPER_LITERAL = {
    "capture_repeat_reward": True,
    "capture_reward_miss": 0.0,
    "capture_reward_move": 0.0,
    "capture_reward_offgrid": 0.0,
    "dqn_update": "transition",
}
# a blind scripted reference, not an arm of the paper's study
SPIRAL_BASELINE = {"capture_dqn": False, "capture_baseline": "spiral", "icm": False}


def _validated(data: object, source: str) -> TrainConfig:
    if not isinstance(data, dict):
        kind = type(data).__name__
        raise ConfigError(f"{source}: expected a mapping of hyperparameters, got {kind}")
    try:
        return TrainConfig.model_validate(data)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "config"
        if first["type"] == "extra_forbidden":
            raise ConfigError(f"{source}: unknown key {where!r}") from None
        raise ConfigError(f"{source}: {where}: {first['msg']}") from None


def load_config(path: str | Path) -> TrainConfig:
    """Read a YAML (or JSON) hyperparameter file; missing keys keep their defaults."""
    path = Path(path)
    try:
        text = read_bounded(path, MAX_CONFIG_BYTES).decode("utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except (OSError, UnicodeDecodeError, FileRefused) as err:
        raise ConfigError(f"{path}: cannot read ({err})") from None
    try:
        data = json.loads(text) if path.suffix == ".json" else load_yaml(text)
    except (json.JSONDecodeError, yaml.YAMLError, RecursionError) as err:
        msg = str(err).splitlines()[0] if not isinstance(err, RecursionError) else (
            "nested too deeply")
        kind = "JSON" if path.suffix == ".json" else "YAML"
        raise ConfigError(f"{path}: not valid {kind} ({msg})") from None
    return _validated({} if data is None else data, str(path))


def mission_overrides(mission) -> dict:
    """The training-relevant parts of a mission: field, grids, altitudes, budgets."""
    grid = mission.grid_map()
    if mission.capture_grid.cols != mission.capture_grid.rows:
        raise ConfigError(
            f"capture_grid: training needs a square capture grid, got "
            f"{mission.capture_grid.cols}x{mission.capture_grid.rows}"
        )
    return {
        "field_width_m": float(grid.width_m),
        "field_length_m": float(grid.length_m),
        "grid_cols": grid.cols,
        "grid_rows": grid.rows,
        "capture_grid": mission.capture_grid.cols,
        "capture_altitude_m": mission.altitudes.capture_m,
        "orbit_passes_m": tuple(mission.altitudes.orbit_passes_m),
        "scout_steps": mission.scout.steps,
        "capture_steps": mission.capture.steps,
        "top_k": mission.capture.top_k,
        "orbit_radius_m": mission.orbit.radius_m,
        "orbit_azimuths": mission.orbit.azimuths,
        "min_clearance_m": mission.safety.min_clearance_m,
    }

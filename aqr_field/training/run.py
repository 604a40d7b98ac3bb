"""The paper's training loop, top to bottom: scout episode, coordinator, capture episode.

Each episode draws a fresh plantation; the scout flies 200 steps learning its Q-table
(Eq. 1); the coordinator hands the table's top-K region to the capture drone, which
flies 50 steps learning its DQN (+ ICM, + AQR) over the same plantation. One config
(``TrainConfig``) switches each component for the ablation.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from aqr_field.policy.capture_state import state_dim
from aqr_field.policy.qtable import ScoutQTable
from aqr_field.training.baselines import capture_spiral
from aqr_field.training.capture_env import CAPTURE, CaptureEnv, CaptureSettings
from aqr_field.training.config import TrainConfig
from aqr_field.training.scout_env import ScoutEnv, ScoutRewards
from aqr_field.training.scout_q import EpsilonGate, ScoutQLearner
from sim_backend.plantation import Plantation, generate_plantation

__all__ = [
    "EpisodeRecord",
    "TrainResult",
    "train",
    "train_scout",
    "plantation_factory",
    "capture_settings",
]


@dataclass
class EpisodeRecord:
    """One row of ``episodes.csv`` (its fields are ``CSV_FIELDS``, in order)."""

    episode: int
    detection_rate: float
    positives_found: int
    n_positive: int
    dataset_yield: int
    mean_aqr: float  # over capture actions; a capture with no positive in frame counts 0
    mean_intrinsic: float
    epsilon: float  # the scout's
    capture_epsilon: float
    steps: int  # scout + capture steps
    scout_reward: float
    captures: int
    orbits: int
    frames: int
    positives_framed: int  # distinct positive plants in a capture frame this episode


CSV_FIELDS = tuple(f.name for f in fields(EpisodeRecord))


@dataclass
class TrainResult:
    """What a run produced: the two policies and the per-episode history."""

    qtable: ScoutQTable
    capture_arrays: dict[str, np.ndarray] | None
    capture_epsilon: float
    records: list[EpisodeRecord] = field(default_factory=list)
    seconds: float = 0.0
    interrupted: bool = False


def plantation_factory(config: TrainConfig) -> Callable[[np.random.Generator], Plantation]:
    """Fresh plantations as the config describes them (field size, foci, contagion)."""
    return functools.partial(
        generate_plantation,
        rows=config.field_rows,
        plants_per_row=config.plants_per_row,
        width_m=config.field_width_m,
        length_m=config.field_length_m,
        foci=[tuple(f) for f in config.foci],
        focus_factor=config.focus_factor,
        background_factor=config.background_factor,
        contagion_p=config.contagion_p,
    )


def capture_settings(config: TrainConfig) -> CaptureSettings:
    return CaptureSettings(
        grid=config.capture_grid,
        steps=config.capture_steps,
        altitude_m=config.capture_altitude_m,
        pitch_deg=config.capture_pitch_deg,
        top_k=config.top_k,
        state=config.capture_state,
        aqr=config.aqr,
        repeat_reward=config.capture_repeat_reward,
        reward_move=config.capture_reward_move,
        reward_offgrid=config.capture_reward_offgrid,
        reward_miss=config.capture_reward_miss,
        orbit=config.orbit,
        orbit_radius_m=config.orbit_radius_m,
        orbit_azimuths=config.orbit_azimuths,
        orbit_passes_m=tuple(config.orbit_passes_m),
        min_clearance_m=config.min_clearance_m,
    )


def capture_epsilon(config: TrainConfig, episode: int) -> float:
    """Linear decay from ``capture_eps_start`` to ``capture_eps_end`` (CleanRL's schedule)."""
    span = max(1.0, config.capture_eps_fraction * config.episodes)
    frac = min(1.0, episode / span)
    return config.capture_eps_start + frac * (config.capture_eps_end - config.capture_eps_start)


def _metadata(config: TrainConfig, episode: int) -> dict:
    return {"trainer": "aqr-field watkins-q", "episodes": episode, "seed": config.seed,
            "alpha": config.alpha, "gamma": config.gamma}


def make_scout(
    config: TrainConfig, factory: Callable[[np.random.Generator], Plantation]
) -> tuple[ScoutEnv, ScoutQLearner]:
    """The scout's environment (seeded) and a fresh learner, as the config describes."""
    env = ScoutEnv(
        factory, cols=config.grid_cols, rows=config.grid_rows, max_steps=config.scout_steps,
        start=(config.start_col, config.start_row),
        moving_radius_m=config.sensor_radius_m, inspect_radius_m=config.inspect_radius_m,
        rewards=ScoutRewards(config.reward_detect, config.reward_step, config.reward_offgrid),
    )
    env.reset(seed=config.seed)
    learner = ScoutQLearner(
        config.grid_cols * config.grid_rows, 5, config.alpha, config.gamma,
        config.replay_capacity, config.replay_batch,
        EpsilonGate(config.epsilon_start, config.epsilon_decay, config.epsilon_ema_episodes,
                    config.epsilon_patience, config.epsilon_min),
    )
    return env, learner


def scout_episode(
    env: ScoutEnv, learner: ScoutQLearner, plantation: Plantation, rng: np.random.Generator
) -> tuple[float, dict]:
    """One learning episode (Eq. 1 every step, replay + epsilon gate at the end)."""
    s, info = env.reset(options={"plantation": plantation})
    total = 0.0
    for _ in range(env.max_steps):
        a = learner.act(int(s), rng)
        s2, r, _, _, info = env.step(a)
        learner.observe(int(s), a, r, int(s2))
        total += r
        s = s2
    learner.end_episode(total, rng)
    return total, info


def train_scout(
    config: TrainConfig, factory: Callable[[np.random.Generator], Plantation] | None = None
) -> ScoutQTable:
    """Scout only, no capture drone: the table the route benchmarks fly."""
    factory = factory or plantation_factory(config)
    field_rng, scout_rng, _ = (
        np.random.default_rng(s) for s in np.random.SeedSequence(config.seed).spawn(3)
    )
    env, learner = make_scout(config, factory)
    for _ in range(config.episodes):
        scout_episode(env, learner, factory(field_rng), scout_rng)
    meta = _metadata(config, config.episodes)
    return ScoutQTable(learner.q, config.grid_cols, config.grid_rows, meta)


def scout_detections(env: ScoutEnv, plantation: Plantation) -> np.ndarray:
    """(n, 2) field-frame positions of the positives the scout's episode detected."""
    idx = np.flatnonzero(plantation.positive)[env.detected]
    return np.column_stack([plantation.x_m[idx], plantation.y_m[idx]])


def train(
    config: TrainConfig,
    *,
    factory: Callable[[np.random.Generator], Plantation] | None = None,
    on_episode: Callable[[EpisodeRecord], None] | None = None,
    on_checkpoint: Callable[[int, TrainResult], None] | None = None,
) -> TrainResult:
    """Run ``config.episodes`` episodes; ``KeyboardInterrupt`` stops early, result kept."""
    t0 = time.perf_counter()
    seeds = np.random.SeedSequence(config.seed).spawn(3)
    field_rng, scout_rng, capture_rng = (np.random.default_rng(s) for s in seeds)
    factory = factory or plantation_factory(config)
    cols, rows = config.grid_cols, config.grid_rows

    scout_env, scout = make_scout(config, factory)
    capture_env = CaptureEnv(capture_settings(config), factory)
    capture_env.reset(seed=config.seed)
    dqn = _make_dqn(config) if config.capture_dqn else None
    spiral = capture_spiral(config.capture_grid)
    online = dqn is not None and config.dqn_update == "transition"

    result = TrainResult(ScoutQTable(scout.q, cols, rows), None, 1.0)
    try:
        for episode in range(1, config.episodes + 1):
            plantation = factory(field_rng)
            # -- scout: Watkins Q-learning over the 200-step episode ----------------------
            scout_eps = scout.epsilon
            scout_reward, info = scout_episode(scout_env, scout, plantation, scout_rng)
            table = ScoutQTable(scout.q, cols, rows, _metadata(config, episode))

            # -- coordinator -> capture drone over the top-K region -----------------------
            eps_c = capture_epsilon(config, episode - 1) if dqn else 1.0
            capture_env.epsilon = eps_c
            c, cinfo = capture_env.reset(options={
                "plantation": plantation, "qtable": table,
                "detected": scout_detections(scout_env, plantation),
            })
            states, actions, rewards, nexts, r_in_online = [], [], [], [], []
            for t in range(config.capture_steps):
                if dqn:
                    a = dqn.act(c, eps_c, capture_rng)
                elif config.capture_baseline == "spiral":
                    a = spiral[t] if t < len(spiral) else CAPTURE
                else:
                    a = int(capture_rng.integers(5))
                c2, r, _, _, cinfo = capture_env.step(a)
                if online:
                    r_in_online.append(dqn.observe(c, a, r, c2))
                states.append(c)
                actions.append(a)
                rewards.append(r)
                nexts.append(c2)
                c = c2
            r_in = np.array(r_in_online or [0.0])
            if dqn and not online:
                r_in = dqn.end_episode(np.stack(states), np.array(actions), np.array(rewards),
                                       np.stack(nexts))
            if dqn and episode % config.target_sync_episodes == 0:
                dqn.sync_target()

            aqrs = cinfo["capture_aqr"]
            record = EpisodeRecord(
                episode=episode,
                detection_rate=float(info["detection_rate"]),
                positives_found=int(info["detected"]),
                n_positive=int(info["n_positive"]),
                dataset_yield=int(cinfo["dataset_yield"]),
                mean_aqr=float(np.mean(aqrs)) if aqrs else 0.0,
                mean_intrinsic=float(np.mean(r_in)),
                epsilon=scout_eps,
                capture_epsilon=eps_c,
                steps=config.scout_steps + config.capture_steps,
                scout_reward=scout_reward,
                captures=len(aqrs),
                orbits=int(cinfo["orbits"]),
                frames=int(cinfo["frames"]),
                positives_framed=int(cinfo["positives_framed"]),
            )
            result.records.append(record)
            result.qtable = table
            if dqn:
                result.capture_arrays, result.capture_epsilon = dqn.arrays(), config.capture_eps_end
            if on_episode:
                on_episode(record)
            if on_checkpoint and (episode % config.checkpoint_every == 0):
                result.seconds = time.perf_counter() - t0
                on_checkpoint(episode, result)
    except KeyboardInterrupt:
        result.interrupted = True
    result.seconds = time.perf_counter() - t0
    return result


def _make_dqn(config: TrainConfig):
    """torch enters here, not at import: ``aqr-fly --help`` and flight never load it."""
    import torch

    from aqr_field.training.capture_dqn import CaptureDQN
    from aqr_field.training.icm import Curiosity

    torch.set_num_threads(config.torch_threads)
    torch.manual_seed(config.seed)
    dim = state_dim(config.capture_state, config.capture_grid, config.capture_grid)
    return CaptureDQN(
        state_dim=dim,
        gamma=config.dqn_gamma, lr=config.dqn_lr, batch=config.dqn_batch,
        buffer=config.dqn_buffer, learning_starts=config.dqn_learning_starts,
        updates=config.dqn_updates, double_dqn=config.double_dqn,
        curiosity=Curiosity(config.icm_lr, state_dim=dim) if config.icm else None,
        beta=config.icm_beta,
        seed=config.seed,
    )


def record_dict(record: EpisodeRecord) -> dict:
    return asdict(record)
